"""One MCAP file being written: records packed directly (byte-identical to ``mcap.records``)."""

from collections import defaultdict
import os
from pathlib import Path
import struct
import zlib

from gear_twin.bag.format import (_INDEX_HEADER, _MSG, _MSG_DTYPE, MAGIC, OP_CHANNEL,
                                  OP_CHUNK_INDEX, OP_FOOTER, OP_MESSAGE, OP_MESSAGE_INDEX,
                                  OP_METADATA_INDEX, OP_SCHEMA, OP_STATISTICS, PROFILE)
from mcap.data_stream import RecordBuilder
from mcap.records import (Chunk, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex,
                          Statistics, SummaryOffset)
import numpy as np


def _compressor(name, level):
    """Return a function compressing a list of byte pieces into one frame, or None."""
    if name == 'zstd':
        import zstandard
        cctx = zstandard.ZstdCompressor(level=level)

        def compress(pieces):
            obj = cctx.compressobj()
            return b''.join([obj.compress(p) for p in pieces] + [obj.flush()])
        return compress
    if name == 'lz4':
        import lz4.frame
        return lambda pieces: lz4.frame.compress(b''.join(pieces),
                                                 compression_level=max(0, level))
    return None


def _record_bytes(record):
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


def _pack_messages(channel, t_ns, buf, start, size, publish_ns=None):
    """
    Encode many Message records at once (byte-identical to mcap.records.Message.write).

    ``buf`` is a uint8 array holding the payloads at ``start`` with ``size`` bytes each.
    Returns the records (uint8 array) and each record's offset in it.
    """
    m = len(t_ns)
    size = np.asarray(size, np.int64)
    rec_len = size + _MSG.size
    pos = np.zeros(m, np.int64)
    np.cumsum(rec_len[:-1], out=pos[1:])
    header = np.empty(m, _MSG_DTYPE)
    header['op'] = OP_MESSAGE
    header['len'] = size + (_MSG.size - 9)
    header['channel'] = channel
    header['seq'] = 0
    header['log'] = t_ns
    header['pub'] = t_ns if publish_ns is None else publish_ns
    hbytes = header.view(np.uint8).reshape(m, _MSG.size)
    start = np.asarray(start, np.int64)
    if m and np.all(size == size[0]):
        width = _MSG.size + int(size[0])
        out = np.empty((m, width), np.uint8)
        out[:, :_MSG.size] = hbytes
        stride = int(start[1] - start[0]) if m > 1 else 1
        if (m > 1 and stride > 0 and np.all(np.diff(start) == stride)
                and start[-1] + size[0] <= len(buf)):
            # equally spaced payloads (one topic of a chunk): a strided view, no index array
            out[:, _MSG.size:] = np.lib.stride_tricks.as_strided(
                buf[start[0]:], shape=(m, int(size[0])), strides=(stride, 1), writeable=False)
        else:
            out[:, _MSG.size:] = buf[start[:, None] + np.arange(size[0])]
        return out.reshape(-1), pos
    total = int(rec_len.sum())
    out = np.empty(total, np.uint8)
    hpos = (pos[:, None] + np.arange(_MSG.size)).reshape(-1)
    out[hpos] = hbytes.reshape(-1)
    is_data = np.ones(total, bool)
    is_data[hpos] = False
    dest = np.flatnonzero(is_data)
    shift = np.repeat(np.asarray(start, np.int64) - (pos + _MSG.size), size)
    out[dest] = buf[dest + shift]
    return out, pos


class _McapFile:
    """A single MCAP file under construction; raises OSError on I/O failure."""

    def __init__(self, path, compression, level, library, crc=True):
        self.path = Path(path)
        self._crc = crc
        self._compress = _compressor(compression, level)
        self._compression = '' if compression == 'none' else compression
        self._f = open(self.path, 'xb')
        try:
            self._f.write(MAGIC + _record_bytes(Header(profile=PROFILE, library=library)))
            self._f.flush()
        except OSError:
            self.abandon(remove=True)
            raise
        self._written = self._f.tell()
        self.schemas = {}
        self.channels = {}
        self.counts = defaultdict(int)
        self.t_start = None
        self.t_end = None
        self.messages = 0
        self._chunk_indexes = []
        self._reset_chunk()

    def _reset_chunk(self):
        self._pieces = []
        self._chunk_len = 0
        self._index_t = defaultdict(list)
        self._index_off = defaultdict(list)
        self._chunk_t0 = None
        self._chunk_t1 = None

    @property
    def size(self):
        """Bytes written to the file plus the uncompressed size of the open chunk."""
        return self._written + self._chunk_len

    @property
    def chunk_len(self):
        """Uncompressed size of the open chunk (bytes)."""
        return self._chunk_len

    def _write(self, data):
        self._f.write(data)
        self._written += len(data)

    def add_schema(self, schema):
        """Write a Schema record outside chunks (durable before any of its messages)."""
        self.schemas[schema.id] = schema
        self._write(_record_bytes(schema))

    def add_channel(self, channel):
        """Write a Channel record outside chunks."""
        self.channels[channel.id] = channel
        self._write(_record_bytes(channel))
        self.counts[channel.id] += 0

    def _note_times(self, t0, t1, n, channel_counts):
        self.t_start = t0 if self.t_start is None else min(self.t_start, t0)
        self.t_end = t1 if self.t_end is None else max(self.t_end, t1)
        self._chunk_t0 = t0 if self._chunk_t0 is None else min(self._chunk_t0, t0)
        self._chunk_t1 = t1 if self._chunk_t1 is None else max(self._chunk_t1, t1)
        self.messages += n
        for cid, k in channel_counts:
            self.counts[cid] += k

    def add(self, channel, t_ns, data, publish_ns=None):
        """Append one message to the open chunk."""
        head = _MSG.pack(OP_MESSAGE, len(data) + _MSG.size - 9, channel, 0, t_ns,
                         t_ns if publish_ns is None else publish_ns)
        self._index_t[channel].append(t_ns)
        self._index_off[channel].append(self._chunk_len)
        self._pieces.append(head)
        self._pieces.append(data)
        self._chunk_len += len(head) + len(data)
        self._note_times(t_ns, t_ns, 1, ((channel, 1),))

    def add_packed(self, channel_ids, t_ns, records, offsets):
        """Append records made by _pack_messages (channel per record) to the open chunk."""
        base = self._chunk_len
        self._pieces.append(records)
        self._chunk_len += len(records)
        counts = []
        for cid in np.unique(channel_ids):
            sel = channel_ids == cid
            self._index_t[int(cid)].append(t_ns[sel])
            self._index_off[int(cid)].append(offsets[sel] + base)
            counts.append((int(cid), int(np.count_nonzero(sel))))
        self._note_times(int(t_ns.min()), int(t_ns.max()), len(t_ns), counts)

    def close_chunk(self):
        """Compress and write the open chunk with its message indexes; flush to the OS."""
        if self._chunk_len:
            pieces = [memoryview(p).cast('B') for p in self._pieces]
            if self._compress:
                packed = self._compress(pieces)
            else:
                packed = b''.join(pieces)
            crc = 0
            if self._crc:
                for p in pieces:
                    crc = zlib.crc32(p, crc)
            size = self._chunk_len
            chunk = Chunk(compression=self._compression, data=packed,
                          message_start_time=self._chunk_t0, message_end_time=self._chunk_t1,
                          uncompressed_crc=crc, uncompressed_size=size)
            record = _record_bytes(chunk)
            start = self._written
            index_parts = []
            index_offsets = {}
            pos = start + len(record)
            for cid in sorted(self._index_t):
                t = np.concatenate([np.atleast_1d(np.asarray(x, np.uint64))
                                    for x in self._index_t[cid]])
                off = np.concatenate([np.atleast_1d(np.asarray(x, np.uint64))
                                      for x in self._index_off[cid]])
                pairs = np.empty(2 * len(t), '<u8')
                pairs[0::2] = t
                pairs[1::2] = off
                body = pairs.tobytes()
                part = _INDEX_HEADER.pack(OP_MESSAGE_INDEX, 6 + len(body), cid, len(body)) + body
                index_offsets[cid] = pos
                pos += len(part)
                index_parts.append(part)
            self._write(record + b''.join(index_parts))
            self._chunk_indexes.append(ChunkIndex(
                message_start_time=self._chunk_t0, message_end_time=self._chunk_t1,
                chunk_start_offset=start, chunk_length=len(record),
                message_index_offsets=index_offsets,
                message_index_length=pos - start - len(record), compression=self._compression,
                compressed_size=len(packed), uncompressed_size=size))
            self._reset_chunk()
        self._f.flush()

    def finish(self, metadata_text=None, fsync=False):
        """Write the last chunk, the rosbag2 metadata record, the summary and the footer."""
        self.close_chunk()
        meta_index = []
        if metadata_text is not None:
            record = _record_bytes(Metadata(name='rosbag2',
                                            metadata={'serialized_metadata': metadata_text}))
            meta_index.append(MetadataIndex(offset=self._written, length=len(record),
                                            name='rosbag2'))
            self._write(record)
        self._write(_record_bytes(DataEnd(data_section_crc=0)))
        summary_start = self._written
        groups = []
        stats = Statistics(
            attachment_count=0, channel_count=len(self.channels),
            channel_message_counts=dict(self.counts), chunk_count=len(self._chunk_indexes),
            message_count=self.messages, metadata_count=len(meta_index),
            message_start_time=self.t_start or 0, message_end_time=self.t_end or 0,
            schema_count=len(self.schemas))
        for opcode, records in ((OP_SCHEMA, list(self.schemas.values())),
                                (OP_CHANNEL, list(self.channels.values())),
                                (OP_STATISTICS, [stats]),
                                (OP_CHUNK_INDEX, self._chunk_indexes),
                                (OP_METADATA_INDEX, meta_index)):
            if records:
                groups.append((opcode, b''.join(_record_bytes(r) for r in records)))
        summary = b''
        offsets = b''
        pos = summary_start
        for opcode, data in groups:
            offsets += _record_bytes(SummaryOffset(group_opcode=opcode, group_start=pos,
                                                   group_length=len(data)))
            summary += data
            pos += len(data)
        offset_start = summary_start + len(summary)
        summary += offsets
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack('<BQQQ', OP_FOOTER, 20, summary_start, offset_start), crc)
        footer = _record_bytes(Footer(summary_start=summary_start,
                                      summary_offset_start=offset_start, summary_crc=crc))
        self._write(summary + footer + MAGIC)
        self._f.flush()
        if fsync:
            os.fsync(self._f.fileno())
        self._f.close()

    def abandon(self, remove=False):
        """Close the handle after an I/O error, keeping what reached the disk (or removing)."""
        try:
            self._f.close()
        except OSError:
            pass
        if remove:
            try:
                self.path.unlink()
            except OSError:
                pass
