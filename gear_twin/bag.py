"""
rosbag2-compatible MCAP bags: a crash-safe recorder and a recovering reader.

The files are what ``ros2 bag record -s mcap`` (Jazzy) writes: MCAP with profile ``ros2``, one
schema per message type (encoding ``ros2msg``, the full concatenated definition built from the
installed ``.msg`` files exactly as rosbag2's ``LocalMessageDefinitionSource`` builds it), one
channel per topic (message encoding ``cdr``, channel metadata ``offered_qos_profiles`` as a YAML
string and ``topic_type_hash``), zstd or lz4 compressed chunks with message indexes, a summary
(schemas, channels, statistics, chunk indexes, summary offsets), a ``rosbag2`` metadata record, and
a ``metadata.yaml`` (version 9) next to the files named ``<bag>_0.mcap``, ``<bag>_1.mcap``...

Records are encoded with the ``mcap`` package's record classes; only the two hot record kinds
(Message and MessageIndex) are packed here directly (struct / numpy, byte-identical to
``mcap.records``) so that a recorder thread and a bulk replay can write millions of messages a
second. Files are read back by ``mcap``'s readers, ``mcap_ros2`` and ``rosbags`` (the tests do).

Crash safety: every chunk is closed and handed to the OS at least every ``flush_period`` seconds,
schemas and channels are written outside chunks as soon as a topic is added, and the reader here
scans records linearly, so after a SIGKILL everything but the last ``flush_period`` is readable.
I/O errors (unwritable directory, full disk) never propagate into the caller: they set ``error``,
messages are dropped and counted, and the recorder retries with a new split file.
"""

import atexit
from collections import defaultdict
from dataclasses import dataclass, field
import functools
import io
import json
import mmap
import os
from pathlib import Path
import re
import struct
import sys
import threading
import time
from typing import Dict, List, Optional
import weakref
import zlib

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)
import numpy as np
import yaml

MAGIC = b'\x89MCAP0\r\n'
PROFILE = 'ros2'
STORAGE_IDENTIFIER = 'mcap'
METADATA_VERSION = 9
ROS_DISTRO = 'jazzy'
DELIMITER = '=' * 80 + '\n'
COMPRESSIONS = ('zstd', 'lz4', 'none')

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX = 0x06, 0x07, 0x08
OP_METADATA, OP_METADATA_INDEX = 0x0C, 0x0D
OP_STATISTICS, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0B, 0x0E, 0x0F

_REC = struct.Struct('<BQ')                 # opcode, record length
_MSG = struct.Struct('<BQHIQQ')             # message record header (31 bytes)
_MSG_DTYPE = np.dtype([('op', 'u1'), ('len', '<u8'), ('channel', '<u2'), ('seq', '<u4'),
                       ('log', '<u8'), ('pub', '<u8')])
_INDEX_HEADER = struct.Struct('<BQHI')      # message index record header (15 bytes)
_CHUNK_HEAD = struct.Struct('<QQQI')        # chunk start, end, uncompressed size, crc
MAX_CHANNELS = 65535

_PRIMITIVES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
               'int32', 'uint32', 'int64', 'uint64', 'string'}
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_TYPE_NAME = re.compile(r'^([a-zA-Z0-9_]+)/(?:msg/)?([a-zA-Z0-9_]+)$')


# --------------------------------------------------------------------------------------------
# message definitions and QoS, as rosbag2 stores them
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MessageDefinition:
    """Schema of one message type as rosbag2 stores it."""

    type_name: str          # 'pkg/msg/Name'
    encoding: str           # 'ros2msg' (or 'unknown' when no definition was found)
    text: str               # full concatenated definition
    type_hash: str          # 'RIHS01_...' or '' when unknown


def normalize_type_name(type_name):
    """Return 'pkg/msg/Name' for 'pkg/msg/Name', 'pkg/Name' or a generated message class."""
    if not isinstance(type_name, str):
        module = type_name.__module__.split('.')
        return f'{module[0]}/msg/{type_name.__name__}'
    match = _TYPE_NAME.match(type_name)
    if not match:
        raise ValueError(f'message type {type_name!r}: expected "package/msg/Name"')
    return f'{match.group(1)}/msg/{match.group(2)}'


def _share_dirs():
    """Candidate install prefixes' share directories, most specific first."""
    dirs = []
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / 'share')
    dirs += [Path(sys.prefix) / 'share', Path(sys.base_prefix) / 'share']
    return [d for d in dict.fromkeys(dirs) if d.is_dir()]


@functools.lru_cache(maxsize=None)
def _interface_file(package, name, ext):
    """Text of share/<package>/msg/<name>.<ext>, or None."""
    for share in _share_dirs():
        path = share / package / 'msg' / f'{name}.{ext}'
        if path.is_file():
            return path.read_text(encoding='utf-8')
    return None


def _msg_dependencies(text, package):
    """Non-primitive field types of a .msg text, sorted (rosbag2 keeps them in a std::set)."""
    deps = set()
    for match in _FIELD_TYPE.finditer(text):
        name = match.group(1)
        if name in _PRIMITIVES:
            continue
        deps.add(name if '/' in name else f'{package}/{name}')
    return sorted(deps)


@functools.lru_cache(maxsize=None)
def message_definition(type_name):
    r"""
    Return the MessageDefinition rosbag2 Jazzy would store for a message type.

    The text is the root type's .msg file followed, depth first, by each not yet seen
    dependency as ``\n`` + 80 ``=`` + ``\nMSG: pkg/Name\n`` + its .msg text, with the
    dependencies of each type in sorted order (rosbag2_cpp LocalMessageDefinitionSource). The
    type hash comes from the installed type description (.json). Where the .msg files are not
    installed, the ``rosbags`` Jazzy type store provides definition and hash.
    """
    type_name = normalize_type_name(type_name)
    seen = set()

    def load(name):
        pkg, msg = _TYPE_NAME.match(name).groups()
        return pkg, _interface_file(pkg, msg, 'msg')

    def append(name, depth):
        if depth <= 0:
            raise RecursionError(f'definition of {type_name} nests too deep')
        pkg, text = load(name)
        if text is None:
            raise LookupError(name)
        out = text
        for dep in _msg_dependencies(text, pkg):
            if dep not in seen:
                seen.add(dep)
                out += '\n' + DELIMITER + f'MSG: {dep}\n' + append(dep, depth - 1)
        return out

    type_hash = _installed_type_hash(type_name)
    try:
        text = append(type_name, 50)
        if not type_hash:
            type_hash = _rosbags_type_hash(type_name)
        return MessageDefinition(type_name, 'ros2msg', text, type_hash)
    except LookupError:
        pass
    try:
        from rosbags.typesys import get_typestore, Stores
        store = get_typestore(Stores.ROS2_JAZZY)
        text, _ = store.generate_msgdef(type_name, ros_version=2)
        return MessageDefinition(type_name, 'ros2msg', text,
                                 type_hash or store.hash_rihs01(type_name))
    except Exception:  # noqa: B902 - unknown to every source: rosbag2 stores 'unknown'
        return MessageDefinition(type_name, 'unknown', '', type_hash)


def _installed_type_hash(type_name):
    pkg, name = _TYPE_NAME.match(type_name).groups()
    text = _interface_file(pkg, name, 'json')
    if not text:
        return ''
    try:
        for entry in json.loads(text).get('type_hashes', []):
            if entry.get('type_name') == type_name:
                return str(entry.get('hash_string', ''))
    except (ValueError, AttributeError):
        pass
    return ''


def _rosbags_type_hash(type_name):
    try:
        from rosbags.typesys import get_typestore, Stores
        return get_typestore(Stores.ROS2_JAZZY).hash_rihs01(type_name)
    except Exception:  # noqa: B902 - optional source
        return ''


def _duration_dict(value):
    """{sec, nsec} from an rclpy Duration, a number of nanoseconds or such a dict."""
    if isinstance(value, dict):
        return {'sec': int(value['sec']), 'nsec': int(value['nsec'])}
    ns = int(getattr(value, 'nanoseconds', value))
    return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def _policy_name(value):
    name = getattr(value, 'name', value)
    return str(name).lower()


def qos_dict(qos):
    """
    Return one offered QoS profile in the metadata version 9 form rosbag2 Jazzy writes.

    ``qos`` is an rclpy ``QoSProfile`` (duck-typed, rclpy is not imported here) or a dict
    already in this form. Policies are lower-case names ('keep_last', 'best_effort',
    'volatile', 'automatic'), durations are {sec, nsec}.
    """
    if isinstance(qos, dict):
        out = dict(qos)
        for key in ('deadline', 'lifespan', 'liveliness_lease_duration'):
            out[key] = _duration_dict(out.get(key, 0))
        return out
    return {
        'history': _policy_name(qos.history),
        'depth': int(qos.depth),
        'reliability': _policy_name(qos.reliability),
        'durability': _policy_name(qos.durability),
        'deadline': _duration_dict(qos.deadline),
        'lifespan': _duration_dict(qos.lifespan),
        'liveliness': _policy_name(qos.liveliness),
        'liveliness_lease_duration': _duration_dict(qos.liveliness_lease_duration),
        'avoid_ros_namespace_conventions': bool(qos.avoid_ros_namespace_conventions),
    }


def _qos_yaml(profiles):
    """Channel metadata string: the YAML sequence rosbag2's serialize_rclcpp_qos_vector dumps."""
    return yaml.safe_dump(list(profiles), default_flow_style=False, sort_keys=False)


# --------------------------------------------------------------------------------------------
# one MCAP file being written
# --------------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------------
# the recorder
# --------------------------------------------------------------------------------------------

@dataclass
class _Topic:
    name: str
    definition: MessageDefinition
    qos: list
    count: int = 0


@dataclass
class _FileInfo:
    path: str
    t_start: Optional[int]
    t_end: Optional[int]
    messages: int


def _close_at_exit(ref):
    recorder = ref()
    if recorder is not None:
        recorder.close()


class BagRecorder:
    """
    Record serialized ROS 2 messages into a rosbag2 MCAP bag directory.

    ``BagRecorder(directory, split_bytes=None, split_seconds=None, compression='zstd')``;
    ``add_topic`` then ``write(topic, cdr_bytes, t_ns)`` from any thread. ``write`` only
    queues (a few hundred ns, no I/O); a background thread writes chunks and closes one at
    least every ``flush_period`` seconds. ``close()`` (also run at interpreter exit) writes the
    summary and ``metadata.yaml``. ``error`` is None or a one-line description for
    /diagnostics; ``dropped`` counts messages that could not be recorded. Nothing here raises
    into the caller after construction, except ValueError for programming errors (unknown
    compression, bad split values) at construction.

    With ``background=False`` all I/O happens in the calling thread (offline tools, replay);
    ``write_blocks`` appends many messages at once, vectorised.
    """

    def __init__(self, directory, split_bytes=None, split_seconds=None, compression='zstd',
                 flush_period=0.5, chunk_bytes=1 << 20, compression_level=3,
                 max_queue_bytes=256 << 20, background=True, retry_period=5.0, fsync=False,
                 custom_data=None, chunk_crc=True):
        if compression not in COMPRESSIONS:
            raise ValueError(f'compression {compression!r}: one of {COMPRESSIONS}')
        if split_bytes is not None and split_bytes < 1024:
            raise ValueError(f'split_bytes = {split_bytes}: must be >= 1024 or None')
        if split_seconds is not None and not split_seconds > 0:
            raise ValueError(f'split_seconds = {split_seconds}: must be > 0 or None')
        if not flush_period > 0:
            raise ValueError(f'flush_period = {flush_period}: must be > 0')
        self.directory = Path(directory)
        self.name = self.directory.name or 'bag'
        self.split_bytes = split_bytes
        self.split_ns = None if split_seconds is None else int(split_seconds * 1e9)
        self.compression = compression
        self.compression_level = int(compression_level)
        self.flush_period = float(flush_period)
        self.chunk_bytes = int(chunk_bytes)
        if split_bytes:
            self.chunk_bytes = max(1024, min(self.chunk_bytes, split_bytes // 4))
        self.max_queue_bytes = int(max_queue_bytes)
        self.retry_period = float(retry_period)
        self.fsync = fsync
        self.chunk_crc = bool(chunk_crc)
        self.custom_data = dict(custom_data or {})
        self.error = None
        self.dropped = 0
        self.errors = 0
        self.topics: Dict[str, _Topic] = {}
        self.files: List[_FileInfo] = []
        self._file = None
        self._file_index = 0
        self._channel_ids = {}
        self._pending = []
        self._pending_bytes = 0
        self._lock = threading.Lock()
        self._io_lock = threading.RLock()
        self._wake = threading.Event()
        self._closed = False
        self._last_flush = time.monotonic()
        self._next_retry = 0.0
        try:
            from importlib.metadata import version
            self._library = f'gear_twin-{version("gear_twin")}; mcap-{version("mcap")}'
        except Exception:  # noqa: B902 - not installed as a distribution (source tree)
            self._library = 'gear_twin'
        self._open_directory()
        self._thread = None
        if background:
            self._thread = threading.Thread(target=self._run, name='gear_twin_bag', daemon=True)
            self._thread.start()
        atexit.register(_close_at_exit, weakref.ref(self))

    # ---- public API ---------------------------------------------------------------------

    @property
    def path(self):
        """Return the bag directory."""
        return self.directory

    @property
    def message_count(self):
        """Messages written to files so far (queued ones not included)."""
        return sum(t.count for t in self.topics.values())

    @property
    def recording(self):
        """Return True while messages reach a file (no unrecovered I/O error, not closed)."""
        return self._file is not None and not self._closed

    def add_topic(self, name, type_name, qos_profile=None):
        """
        Declare a topic; ``qos_profile`` is the offered rclpy QoSProfile (or a list of them).

        Returns True on success; a second call for the same topic is ignored (as rosbag2).
        """
        try:
            if name in self.topics:
                return True
            if len(self.topics) >= MAX_CHANNELS:
                raise ValueError('too many topics for one MCAP file')
            profiles = [] if qos_profile is None else (
                list(qos_profile) if isinstance(qos_profile, (list, tuple)) else [qos_profile])
            topic = _Topic(name, message_definition(type_name), [qos_dict(q) for q in profiles])
            with self._io_lock:
                self.topics[name] = topic
                if self._file is not None:
                    self._register(topic)
            return True
        except OSError as exc:
            self._fail(exc)
        except (ValueError, TypeError, AttributeError) as exc:
            self._set_error(f'cannot add topic {name!r}: {exc}')
        return False

    def write(self, topic, cdr_bytes, t_ns, publish_ns=None):
        """
        Record one serialized message received (or published) at ``t_ns`` (ns since epoch).

        Never raises and never blocks on I/O; returns False (and counts it in ``dropped``)
        when the message cannot be recorded.
        """
        try:
            if self._closed or topic not in self.topics:
                if not self._closed:
                    self._set_error(f'write to undeclared topic {topic!r}')
                self.dropped += 1
                return False
            data = cdr_bytes if isinstance(cdr_bytes, bytes) else bytes(cdr_bytes)
            if self._thread is None:
                with self._io_lock:
                    self._write_now(topic, data, int(t_ns), publish_ns)
                    if time.monotonic() - self._last_flush >= self.flush_period:
                        self._flush_file()
                return self._file is not None
            with self._lock:
                if self._pending_bytes + len(data) > self.max_queue_bytes:
                    self.dropped += 1
                    self._set_error('writer is behind (queue full), dropping messages')
                    return False
                self._pending.append((topic, data, int(t_ns), publish_ns))
                self._pending_bytes += len(data)
            return True
        except Exception as exc:  # noqa: B902 - the real-time path must never see an exception
            self.dropped += 1
            self._set_error(f'{type(exc).__name__}: {exc}')
            return False

    def write_message(self, topic, msg, t_ns):
        """Serialize an rclpy message (rclpy.serialization) and record it."""
        try:
            from rclpy.serialization import serialize_message
            data = serialize_message(msg)
        except Exception as exc:  # noqa: B902
            self.dropped += 1
            self._set_error(f'cannot serialize {type(msg).__name__}: {exc}')
            return False
        return self.write(topic, data, t_ns)

    def write_blocks(self, blocks, sort=True):
        """
        Record many messages at once (vectorised; offline use).

        ``blocks``: iterable of objects with ``topic``, ``t_ns`` (int64 array), ``buf``
        (uint8 array), ``start`` and ``size`` (int64 arrays: payload i is
        ``buf[start[i]:start[i] + size[i]]``) — ``MessageBlock`` from the reader fits.
        ``sort``: merge all messages in time order; with False (and no duration split) each
        block is written as it is, which is faster (chunks need not be time ordered: the
        message indexes carry the times). Returns the number of messages recorded.
        """
        try:
            blocks = [b for b in blocks if len(b.t_ns)]
            if not blocks:
                return 0
            for b in blocks:
                if b.topic not in self.topics:
                    raise KeyError(f'undeclared topic {b.topic!r}')
            if not sort and self.split_ns is None:
                with self._io_lock:
                    self._drain()
                    done = 0
                    for b in blocks:
                        n = len(b.t_ns)
                        done += self._write_sorted(
                            [b], np.asarray(b.t_ns, np.int64), np.asarray(b.buf, np.uint8),
                            np.asarray(b.start, np.int64), np.asarray(b.size, np.int64),
                            np.zeros(n, np.int32))
                    return done
            bufs, starts, base = [], [], 0
            for b in blocks:
                bufs.append(np.asarray(b.buf, np.uint8))
                starts.append(np.asarray(b.start, np.int64) + base)
                base += len(bufs[-1])
            buf = bufs[0] if len(bufs) == 1 else np.concatenate(bufs)
            start = np.concatenate(starts)
            size = np.concatenate([np.asarray(b.size, np.int64) for b in blocks])
            t = np.concatenate([np.asarray(b.t_ns, np.int64) for b in blocks])
            which = np.concatenate([np.full(len(b.t_ns), i, np.int32)
                                    for i, b in enumerate(blocks)])
            order = np.argsort(t, kind='stable')
            t, start, size, which = t[order], start[order], size[order], which[order]
            with self._io_lock:
                self._drain()
                return self._write_sorted(blocks, t, buf, start, size, which)
        except OSError as exc:
            self._fail(exc)
        except Exception as exc:  # noqa: B902 - reported, never raised
            self._set_error(f'{type(exc).__name__}: {exc}')
        return 0

    def flush(self, wait=None):
        """
        Write everything queued, close the open chunk and hand the bytes to the OS.

        With the background thread and ``wait`` not True this only wakes the thread and
        returns at once (safe to call from an executor callback); ``wait=True`` blocks until
        the data is written.
        """
        if self._thread is not None and not wait:
            self._wake.set()
            return
        with self._io_lock:
            self._drain()
            self._flush_file()

    def close(self):
        """Write everything queued, finish the file (summary) and write metadata.yaml."""
        if self._closed:
            return
        self._closed = True
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=30.0)
        with self._io_lock:
            self._drain(force=True)
            self._finish_file()
            self._write_metadata()

    def __enter__(self):
        """Use as a context manager: close on exit."""
        return self

    def __exit__(self, *exc):
        """Close the bag."""
        self.close()
        return False

    def metadata(self):
        """Build the rosbag2 metadata dict (under ``rosbag2_bagfile_information``) so far."""
        files = list(self.files)
        if self._file is not None:
            files.append(_FileInfo(self._file.path.name, self._file.t_start, self._file.t_end,
                                   self._file.messages))
        return _bag_metadata(files, self.topics.values(), self.custom_data)

    # ---- internals ------------------------------------------------------------------------

    def _set_error(self, text):
        if self.error != text:
            self.error = text
        self.errors += 1

    def _fail(self, exc):
        """Handle an I/O error: keep what is on disk, drop from now on, retry later."""
        where = getattr(exc, 'filename', None) or self.directory
        self._set_error(f'cannot write {where}: {exc.strerror or exc}')
        if self._file is not None:
            empty = self._file.messages == 0
            self._file.abandon(remove=empty)
            if empty:
                self._file_index -= 1       # the name is free again: no gap in the sequence
            else:
                self.files.append(_FileInfo(self._file.path.name, self._file.t_start,
                                            self._file.t_end, self._file.messages))
            self._file = None
        self._next_retry = time.monotonic() + self.retry_period

    def _open_directory(self):
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            existing = [p.name for p in self.directory.iterdir()
                        if p.suffix in ('.mcap', '.db3') or p.name == 'metadata.yaml']
            if existing:
                self._set_error(f'{self.directory} already holds a bag ({existing[0]}), '
                                'not overwriting')
                self._closed_dir = True
                return
            self._closed_dir = False
            self._open_file()
        except OSError as exc:
            self._closed_dir = False
            self._fail(exc)

    def _open_file(self):
        path = self.directory / f'{self.name}_{self._file_index}.mcap'
        self._file = _McapFile(path, self.compression, self.compression_level, self._library,
                               crc=self.chunk_crc)
        self._file_index += 1
        self._channel_ids = {}
        self._schema_ids = {}
        for topic in self.topics.values():
            self._register(topic)
        self._file.close_chunk()

    def _register(self, topic):
        d = topic.definition
        sid = self._schema_ids.get(d.type_name)
        if sid is None:
            sid = len(self._schema_ids) + 1
            self._schema_ids[d.type_name] = sid
            self._file.add_schema(Schema(id=sid, name=d.type_name, encoding=d.encoding,
                                         data=d.text.encode()))
        cid = len(self._channel_ids) + 1
        self._channel_ids[topic.name] = cid
        self._file.add_channel(Channel(
            id=cid, topic=topic.name, message_encoding='cdr', schema_id=sid,
            metadata={'offered_qos_profiles': _qos_yaml(topic.qos),
                      'topic_type_hash': d.type_hash}))

    def _maybe_reopen(self):
        """After an I/O error, try a new split file once per retry_period."""
        if self._file is not None or self._closed_dir or time.monotonic() < self._next_retry:
            return self._file is not None
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._open_file()
            self.error = None
            return True
        except OSError as exc:
            self._fail(exc)
            return False

    def _split(self):
        self._finish_file()
        self._write_metadata()
        if self._file is None and not self._closed_dir:
            self._open_file()

    def _write_now(self, topic, data, t_ns, publish_ns):
        try:
            if self._file is None and not self._maybe_reopen():
                self.dropped += 1
                return
            f = self._file
            if (self.split_ns is not None and f.t_start is not None
                    and t_ns - f.t_start >= self.split_ns):
                self._split()
                f = self._file
            f.add(self._channel_ids[topic], t_ns, data, publish_ns)
            self.topics[topic].count += 1
            if f.chunk_len >= self.chunk_bytes:
                self._flush_file()
        except OSError as exc:
            self.dropped += 1
            self._fail(exc)

    def _write_sorted(self, blocks, t, buf, start, size, which):
        done = 0
        n = len(t)
        while done < n:
            if self._file is None and not self._maybe_reopen():
                self.dropped += n - done
                return done
            f = self._file
            end = n
            if self.split_ns is not None:
                t0 = f.t_start if f.t_start is not None else int(t[done])
                end = done + int(np.searchsorted(t[done:], t0 + self.split_ns, 'left'))
                if end == done:
                    self._split()
                    continue
            room = max(self.chunk_bytes - f.chunk_len, 1)
            cum = np.cumsum(size[done:end] + _MSG.size)
            end = min(end, done + max(1, int(np.searchsorted(cum, room, 'left')) + 1))
            channel_of_block = np.array([self._channel_ids[b.topic] for b in blocks], np.uint16)
            cids = channel_of_block[which[done:end]]
            records, offsets = _pack_messages(cids, t[done:end], buf, start[done:end],
                                              size[done:end])
            f.add_packed(cids, t[done:end].astype(np.uint64), records, offsets)
            counts = np.bincount(which[done:end], minlength=len(blocks))
            for i in np.flatnonzero(counts):
                self.topics[blocks[i].topic].count += int(counts[i])
            done = end
            if f.chunk_len >= self.chunk_bytes:
                self._flush_file()
        return done

    def _flush_file(self):
        self._last_flush = time.monotonic()
        if self._file is None:
            return
        try:
            self._file.close_chunk()
            if self.split_bytes is not None and self._file.size >= self.split_bytes:
                self._split()
        except OSError as exc:
            self._fail(exc)

    def _drain(self, force=False):
        with self._lock:
            batch, self._pending = self._pending, []
            self._pending_bytes = 0
        for topic, data, t_ns, publish_ns in batch:
            self._write_now(topic, data, t_ns, publish_ns)

    def _finish_file(self):
        f, self._file = self._file, None
        if f is None:
            return
        info = _FileInfo(f.path.name, f.t_start, f.t_end, f.messages)
        try:
            files = self.files + [info]
            text = yaml.safe_dump(_bag_metadata(files, self.topics.values(), self.custom_data),
                                  default_flow_style=False, sort_keys=False)
            f.finish(text, fsync=self.fsync)
        except OSError as exc:
            f.abandon()
            self._set_error(f'cannot finish {f.path}: {exc.strerror or exc}')
        self.files.append(info)

    def _write_metadata(self):
        if self._closed_dir or not self.files:
            return
        try:
            meta = {'rosbag2_bagfile_information':
                    _bag_metadata(self.files, self.topics.values(), self.custom_data)}
            tmp = self.directory / 'metadata.yaml.tmp'
            tmp.write_text(yaml.safe_dump(meta, default_flow_style=False, sort_keys=False),
                           encoding='utf-8')
            os.replace(tmp, self.directory / 'metadata.yaml')
        except OSError as exc:
            self._set_error(f'cannot write metadata.yaml: {exc.strerror or exc}')

    def _run(self):
        while not self._closed:
            self._wake.wait(self.flush_period)
            self._wake.clear()
            if self._closed:
                break
            try:
                with self._io_lock:
                    self._drain()
                    self._flush_file()
            except Exception as exc:  # noqa: B902 - the writer thread must survive anything
                self._set_error(f'writer thread: {type(exc).__name__}: {exc}')


def _bag_metadata(files, topics, custom_data):
    """Build the rosbag2 BagMetadata (version 9) for the given files and topics."""
    starts = [f.t_start for f in files if f.t_start is not None]
    ends = [f.t_end for f in files if f.t_end is not None]
    t0 = min(starts) if starts else 0
    t1 = max(ends) if ends else t0
    return {
        'version': METADATA_VERSION,
        'storage_identifier': STORAGE_IDENTIFIER,
        'duration': {'nanoseconds': int(t1 - t0)},
        'starting_time': {'nanoseconds_since_epoch': int(t0)},
        'message_count': int(sum(f.messages for f in files)),
        'topics_with_message_count': [
            {'topic_metadata': {'name': t.name, 'type': t.definition.type_name,
                                'serialization_format': 'cdr',
                                'offered_qos_profiles': t.qos,
                                'type_description_hash': t.definition.type_hash},
             'message_count': int(t.count)} for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [f.path for f in files],
        'files': [{'path': f.path,
                   'starting_time': {'nanoseconds_since_epoch': int(f.t_start or 0)},
                   'duration': {'nanoseconds': int((f.t_end or 0) - (f.t_start or 0))},
                   'message_count': int(f.messages)} for f in files],
        'custom_data': {str(k): str(v) for k, v in custom_data.items()},
        'ros_distro': ROS_DISTRO,
    }


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------

@dataclass
class ReadReport:
    """What a read recovered: filled in while reading (files, counts, problems)."""

    files: List[str] = field(default_factory=list)
    messages: int = 0
    expected: Optional[int] = None      # from summaries / metadata.yaml where available
    bytes_total: int = 0
    bytes_used: int = 0                 # bytes covered by valid records
    incomplete_files: List[str] = field(default_factory=list)
    skipped_chunks: int = 0
    orphan_messages: int = 0            # messages whose channel definition was lost
    problems: List[str] = field(default_factory=list)
    _expected_files: int = 0
    _expected_sum: int = 0

    def add_expected(self, count):
        """Note one file's message count from its summary (None: the file has none)."""
        self._expected_files += 1
        if count is None:
            self.expected = None
            self._expected_sum = -1
        elif self._expected_sum >= 0:
            self._expected_sum += count
            self.expected = self._expected_sum

    @property
    def complete(self):
        """Return True when every file was intact and nothing was skipped."""
        return not (self.incomplete_files or self.skipped_chunks or self.orphan_messages
                    or self.problems)

    def describe(self):
        """One line for a log or a CLI."""
        text = f'{self.messages} messages from {len(self.files)} file(s)'
        if self.expected is not None:
            text += f' (summary says {self.expected})'
        if not self.complete:
            pct = 100.0 * self.bytes_used / self.bytes_total if self.bytes_total else 0.0
            text += (f'; recovered {pct:.1f} % of {self.bytes_total} bytes, '
                     f'{len(self.incomplete_files)} incomplete file(s), '
                     f'{self.skipped_chunks} unreadable chunk(s)')
            if self.problems:
                text += f'; first problem: {self.problems[0]}'
        return text


@dataclass
class MessageBlock:
    """Messages of one topic from one chunk: payload i is buf[start[i]:start[i] + size[i]]."""

    topic: str
    type_name: str
    t_ns: np.ndarray        # log (receive) time, int64 ns
    buf: np.ndarray         # uint8
    start: np.ndarray       # int64
    size: np.ndarray        # int64

    def payload(self, i):
        """Return the bytes of message i."""
        return self.buf[self.start[i]:self.start[i] + self.size[i]].tobytes()

    @classmethod
    def from_payloads(cls, topic, type_name, t_ns, payloads):
        """Build a block from a sequence of bytes payloads and their times (ns)."""
        return _block_from_list(topic, type_name, list(zip((int(t) for t in t_ns), payloads)))

    @classmethod
    def from_array(cls, topic, type_name, t_ns, rows):
        """Build a block from an (n, L) uint8 array of equal-length payloads."""
        rows = np.ascontiguousarray(rows, np.uint8)
        n, width = rows.shape
        return cls(topic, type_name, np.asarray(t_ns, np.int64), rows.reshape(-1),
                   np.arange(n, dtype=np.int64) * width, np.full(n, width, np.int64))


def _natural_index(path):
    m = re.search(r'_(\d+)\.(mcap|db3)$', path.name)
    return (int(m.group(1)) if m else -1, path.name)


def read_metadata(directory):
    """Return the parsed metadata.yaml of a bag directory (the inner dict), or None."""
    path = Path(directory) / 'metadata.yaml'
    if not path.is_file():
        return None
    data = yaml.safe_load(path.read_text(encoding='utf-8')) or {}
    return data.get('rosbag2_bagfile_information')


def bag_files(path):
    """
    Return the storage files of a bag path: a .mcap/.db3 file or a rosbag2 directory.

    Files listed in metadata.yaml come first in their order, then any other .mcap/.db3 files in
    the directory (a recording killed before it could update metadata.yaml).
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f'no bag at {path}')
    files = []
    meta = None
    try:
        meta = read_metadata(path)
    except (OSError, yaml.YAMLError):
        meta = None
    if meta:
        for rel in meta.get('relative_file_paths') or []:
            candidate = path / rel
            if candidate.is_file() and candidate not in files:
                files.append(candidate)
    extra = sorted((p for p in path.iterdir() if p.suffix in ('.mcap', '.db3')),
                   key=_natural_index)
    files += [p for p in extra if p not in files]
    if not files:
        raise FileNotFoundError(f'{path} holds no .mcap or .db3 file')
    return files


@dataclass
class TopicInfo:
    """A topic of a bag: message type, message count and offered QoS (version 9 dicts)."""

    type_name: str
    count: int
    qos: list


def bag_topics(path):
    """
    Return {topic: TopicInfo} of an MCAP file or rosbag2 directory.

    From metadata.yaml or each file's MCAP summary when present, else by scanning the files
    (a recording killed before it wrote them). Counts are what a reader will recover.
    """
    path = Path(path)
    out = {}
    files = bag_files(path)
    meta = read_metadata(path) if path.is_dir() else None
    listed = set((meta or {}).get('relative_file_paths') or [])
    complete = bool(meta) and all(f.name in listed for f in files) and all(
        f.suffix != '.mcap' or _summary_topics(f) is not None for f in files)
    if complete:
        for entry in meta.get('topics_with_message_count') or []:
            tm = entry.get('topic_metadata', {})
            qos = tm.get('offered_qos_profiles') or []
            if isinstance(qos, str):
                qos = yaml.safe_load(qos) or []
            count = int(entry.get('message_count', 0))
            out[tm.get('name')] = TopicInfo(tm.get('type', ''), count, qos)
        return out
    for f in files:
        found = _summary_topics(f) if f.suffix == '.mcap' else None
        if found is None:
            found = {}
            for block in iter_blocks(f):
                info = found.setdefault(block.topic, TopicInfo(block.type_name, 0, []))
                info.count += len(block.t_ns)
        for name, info in found.items():
            if name in out:
                out[name].count += info.count
            else:
                out[name] = info
    return out


def _summary_topics(path):
    """Topics from an MCAP file's summary, or None when it has no valid summary."""
    try:
        from mcap.reader import make_reader
        with open(path, 'rb') as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # noqa: B902 - any failure means: no usable summary
        return None
    if summary is None or summary.statistics is None:
        return None
    counts = summary.statistics.channel_message_counts
    out = {}
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id)
        try:
            qos = yaml.safe_load(ch.metadata.get('offered_qos_profiles', '')) or []
        except yaml.YAMLError:
            qos = []
        out[ch.topic] = TopicInfo(schema.name if schema else '', int(counts.get(cid, 0)),
                                  qos if isinstance(qos, list) else [])
    return out


def _read_string(view, pos):
    (n,) = struct.unpack_from('<I', view, pos)
    return bytes(view[pos + 4:pos + 4 + n]).decode('utf-8', 'replace'), pos + 4 + n


class _Scan:
    """Linear, recovering scan of one MCAP file (mmap)."""

    def __init__(self, path, report):
        self.path = Path(path)
        self.report = report
        self.schemas = {}
        self.channels = {}
        self._expected_here = None

    def type_of(self, cid):
        ch = self.channels.get(cid)
        if ch is None:
            return None, None
        schema = self.schemas.get(ch.schema_id)
        return ch.topic, (schema.name if schema is not None else '')

    def _parse(self, record_type, body):
        return record_type.read(ReadDataStream(io.BytesIO(bytes(body))))

    def _decompress(self, view, pos, end):
        t0, t1, usize, crc = _CHUNK_HEAD.unpack_from(view, pos)
        comp, p = _read_string(view, pos + _CHUNK_HEAD.size)
        (clen,) = struct.unpack_from('<Q', view, p)
        if p + 8 + clen > end:
            raise ValueError('chunk data longer than its record')
        data = view[p + 8:p + 8 + clen]
        if comp == 'zstd':
            import zstandard
            out = zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=usize)
        elif comp == 'lz4':
            import lz4.frame
            out = lz4.frame.decompress(bytes(data))
        elif comp == '':
            out = bytes(data)
        else:
            raise ValueError(f'unsupported chunk compression {comp!r}')
        if len(out) != usize:
            raise ValueError(f'chunk decompressed to {len(out)} bytes, header says {usize}')
        if crc and zlib.crc32(out) != crc:
            raise ValueError('chunk CRC mismatch')
        return out

    def _inner_records(self, data, base_pos):
        """Schemas/channels inside a chunk; yield (offset, channel, t, payload slice)."""
        view = memoryview(data)
        pos = 0
        n = len(data)
        while pos + 9 <= n:
            op, length = _REC.unpack_from(view, pos)
            end = pos + 9 + length
            if end > n:
                raise ValueError(f'record overruns chunk at +{pos}')
            if op == OP_MESSAGE:
                cid, _, t, _ = struct.unpack_from('<HIQQ', view, pos + 9)
                yield pos, cid, t, pos + _MSG.size, end
            elif op == OP_SCHEMA:
                s = self._parse(Schema, view[pos + 9:end])
                self.schemas[s.id] = s
            elif op == OP_CHANNEL:
                c = self._parse(Channel, view[pos + 9:end])
                self.channels[c.id] = c
            pos = end

    def chunks(self):
        """
        Yield (kind, data, index) per data unit.

        kind 'chunk': data is the decompressed chunk (bytes), index a dict channel ->
        (t, offsets) from the message index records that follow it (None if absent).
        kind 'message': a top-level message record, data its bytes, index None.
        """
        report = self.report
        report.files.append(str(self.path))
        try:
            fh = open(self.path, 'rb')
        except OSError as exc:
            report.problems.append(f'{self.path}: {exc.strerror or exc}')
            report.incomplete_files.append(str(self.path))
            report.add_expected(None)
            return
        with fh:
            size = os.fstat(fh.fileno()).st_size
            report.bytes_total += size
            if size < len(MAGIC) or fh.read(len(MAGIC)) != MAGIC:
                report.problems.append(f'{self.path}: not an MCAP file (bad magic)')
                report.incomplete_files.append(str(self.path))
                report.add_expected(None)
                return
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                yield from self._walk(memoryview(mm), size)
            finally:
                try:
                    mm.close()
                except BufferError:   # a consumer still holds a view; the GC closes it
                    pass

    def _walk(self, view, size):
        report = self.report
        self._read_statistics(view, size)
        pos = len(MAGIC)
        complete = False
        used = len(MAGIC)
        while pos + 9 <= size:
            op, length = _REC.unpack_from(view, pos)
            end = pos + 9 + length
            if op == 0 or (0x10 <= op < 0x80) or end > size:
                what = 'truncated' if end > size else f'invalid opcode 0x{op:02x}'
                report.problems.append(f'{self.path.name}: {what} record at byte {pos}; '
                                       f'stopped ({size - pos} bytes unread)')
                break
            if op == OP_CHUNK:
                p = end
                index = {}
                while p + 9 <= size:
                    op2, len2 = _REC.unpack_from(view, p)
                    if op2 != OP_MESSAGE_INDEX or p + 9 + len2 > size:
                        break
                    cid, nbytes = struct.unpack_from('<HI', view, p + 9)
                    arr = np.frombuffer(view[p + 15:p + 15 + nbytes], '<u8').reshape(-1, 2)
                    index[cid] = (arr[:, 0].astype(np.int64), arr[:, 1].astype(np.int64))
                    p += 9 + len2
                try:
                    data = self._decompress(view, pos + 9, end)
                except Exception as exc:  # noqa: B902 - any decoder failure: skip the chunk
                    report.skipped_chunks += 1
                    report.problems.append(f'{self.path.name}: chunk at byte {pos} unreadable '
                                           f'({exc}); skipped')
                    pos = p
                    continue
                used += p - pos
                pos = p
                yield 'chunk', data, (index or None)
                continue
            if op == OP_SCHEMA:
                s = self._parse(Schema, view[pos + 9:end])
                self.schemas[s.id] = s
            elif op == OP_CHANNEL:
                c = self._parse(Channel, view[pos + 9:end])
                self.channels[c.id] = c
            elif op == OP_MESSAGE:
                yield 'message', bytes(view[pos:end]), None
            elif op in (OP_DATA_END, OP_FOOTER):
                complete = self._footer_ok(view, size)
                used = size if complete else used + (end - pos)
                pos = end
                break
            used += end - pos
            pos = end
        report.bytes_used += used
        if not complete:
            report.incomplete_files.append(str(self.path))
        report.add_expected(self._expected_here)

    def _footer_ok(self, view, size):
        if size < 8 + 29 + 8 or bytes(view[size - 8:size]) != MAGIC:
            return False
        op, length = _REC.unpack_from(view, size - 8 - 29)
        return op == OP_FOOTER and length == 20

    def _read_statistics(self, view, size):
        """Read the message count from the summary's Statistics record, if the file has one."""
        if not self._footer_ok(view, size):
            return
        summary_start, offset_start, _ = struct.unpack_from('<QQI', view, size - 8 - 20)
        if not (0 < summary_start < size):
            return
        pos = summary_start
        stop = offset_start if offset_start else size - 8 - 29
        while pos + 9 <= stop:
            op, length = _REC.unpack_from(view, pos)
            if op == OP_STATISTICS:
                (count,) = struct.unpack_from('<Q', view, pos + 9)
                self._expected_here = int(count)
                return
            pos += 9 + length


def _mcap_messages(path, report, topics):
    scan = _Scan(path, report)
    for kind, data, _ in scan.chunks():
        if kind == 'message':
            cid, _, t, _ = struct.unpack_from('<HIQQ', data, 9)
            records = [(cid, t, data[_MSG.size:])]
        else:
            try:
                records = [(cid, t, data[a:b]) for _, cid, t, a, b in scan._inner_records(data, 0)]
            except (ValueError, struct.error) as exc:
                report.problems.append(f'{path.name}: {exc}')
                records = []
        for cid, t, payload in records:
            topic, type_name = scan.type_of(cid)
            if topic is None:
                report.orphan_messages += 1
                continue
            if topics is not None and topic not in topics:
                continue
            report.messages += 1
            yield topic, type_name, payload, int(t)


def _db3_messages(path, report, topics):
    import sqlite3
    report.files.append(str(path))
    report.bytes_total += path.stat().st_size
    try:
        con = sqlite3.connect(f'file:{path}?mode=ro', uri=True)
    except sqlite3.Error as exc:
        report.problems.append(f'{path.name}: {exc}')
        report.incomplete_files.append(str(path))
        return
    try:
        types = {i: (name, typ) for i, name, typ in
                 con.execute('SELECT id, name, type FROM topics')}
        rows = con.execute('SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp')
        for tid, t, data in rows:
            name, typ = types.get(tid, (None, None))
            if name is None:
                report.orphan_messages += 1
                continue
            if topics is not None and name not in topics:
                continue
            report.messages += 1
            yield name, typ, bytes(data), int(t)
        report.bytes_used += path.stat().st_size
    except sqlite3.DatabaseError as exc:
        report.problems.append(f'{path.name}: {exc}')
        report.incomplete_files.append(str(path))
    finally:
        con.close()


def _rosbags_messages(path, report, topics):
    """Bags this module cannot read directly (file-compressed): through rosbags."""
    from rosbags.rosbag2 import Reader
    with Reader(path) as reader:
        report.files += [str(path / p) for p in reader.metadata['relative_file_paths']]
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, t, data in reader.messages(connections=conns):
            report.messages += 1
            yield conn.topic, conn.msgtype, bytes(data), int(t)


def read_messages(path, report=None, topics=None):
    """
    Yield (topic, type_name, cdr_bytes, t_ns) from an MCAP file or a rosbag2 directory.

    MCAP (this module's recovering scanner) and sqlite3 .db3 are read directly, file-compressed
    bags through ``rosbags``. Messages come in file order (time order for bags recorded
    live). Truncated or corrupt files yield what can be recovered; ``report`` (a ReadReport)
    says how much. ``topics``: optional set of topic names to keep.
    """
    report = ReadReport() if report is None else report
    path = Path(path)
    meta = read_metadata(path) if path.is_dir() else None
    if meta and meta.get('compression_mode') == 'file':
        yield from _rosbags_messages(path, report, topics)
        return
    for f in bag_files(path):
        if f.suffix == '.db3':
            yield from _db3_messages(f, report, topics)
        else:
            yield from _mcap_messages(f, report, topics)


def _chunk_blocks(scan, data, index, topics, report):
    """Return the MessageBlocks of a decompressed chunk, from its message index if any."""
    u8 = np.frombuffer(data, np.uint8)
    blocks = []
    if index:
        total = 0
        for cid, (t, off) in index.items():
            if len(off) == 0:
                continue
            if off.max() + _MSG.size > len(u8):
                index = None
                break
            lens = u8[off[:, None] + np.arange(1, 9)].copy().view('<u8').ravel()
            total += int(lens.sum()) + 9 * len(off)
            blocks.append((cid, t, off + _MSG.size, lens.astype(np.int64) - (_MSG.size - 9)))
        if total != len(u8):
            # schema/channel records in the chunk, or an index cut short: walk the records
            index = None
    if not index:
        rows = list(scan._inner_records(data, 0))
        by_channel = defaultdict(list)
        for _, cid, t, a, b in rows:
            by_channel[cid].append((t, a, b - a))
        blocks = []
        for cid, items in by_channel.items():
            arr = np.array(items, np.int64).reshape(-1, 3)
            blocks.append((cid, arr[:, 0], arr[:, 1], arr[:, 2]))
    out = []
    for cid, t, start, size in blocks:
        topic, type_name = scan.type_of(cid)
        if topic is None:
            report.orphan_messages += len(t)
            continue
        if topics is not None and topic not in topics:
            continue
        report.messages += len(t)
        out.append(MessageBlock(topic, type_name, np.asarray(t, np.int64), u8,
                                np.asarray(start, np.int64), np.asarray(size, np.int64)))
    return out


def iter_blocks(path, report=None, topics=None, block_messages=20000):
    """
    Yield MessageBlocks (one topic, many messages) from an MCAP file or rosbag2 directory.

    The bulk counterpart of read_messages: an MCAP chunk's messages are located from its
    message index with numpy, with no per-message Python. Other storages are grouped from
    read_messages into blocks of ``block_messages``. Blocks are in file order.
    """
    report = ReadReport() if report is None else report
    path = Path(path)
    meta = read_metadata(path) if path.is_dir() else None
    files = bag_files(path)
    direct = not (meta and meta.get('compression_mode') == 'file')
    if not direct or any(f.suffix == '.db3' for f in files):
        pending = defaultdict(list)
        for topic, typ, data, t in read_messages(path, report, topics):
            pending[(topic, typ)].append((t, data))
            if len(pending[(topic, typ)]) >= block_messages:
                yield _block_from_list(topic, typ, pending.pop((topic, typ)))
        for (topic, typ), items in pending.items():
            yield _block_from_list(topic, typ, items)
        return
    for f in files:
        yield from _mcap_blocks(_Scan(f, report), topics)


def _mcap_blocks(scan, topics):
    report = scan.report
    for kind, data, index in scan.chunks():
        if kind == 'message':
            cid, _, t, _ = struct.unpack_from('<HIQQ', data, 9)
            topic, typ = scan.type_of(cid)
            if topic is None:
                report.orphan_messages += 1
            elif topics is None or topic in topics:
                report.messages += 1
                yield _block_from_list(topic, typ, [(t, data[_MSG.size:])])
            continue
        try:
            yield from _chunk_blocks(scan, data, index, topics, report)
        except (ValueError, struct.error, IndexError) as exc:
            report.skipped_chunks += 1
            report.problems.append(f'{scan.path.name}: chunk records unreadable ({exc})')


def _block_from_list(topic, type_name, items):
    sizes = np.array([len(d) for _, d in items], np.int64)
    start = np.zeros(len(items), np.int64)
    np.cumsum(sizes[:-1], out=start[1:])
    buf = np.frombuffer(b''.join(d for _, d in items), np.uint8)
    t = np.array([t for t, _ in items], np.int64)
    return MessageBlock(topic, type_name, t, buf, start, sizes)


def concat_blocks(blocks):
    """Join MessageBlocks of one topic into one (payloads copied into one buffer)."""
    blocks = list(blocks)
    if not blocks:
        raise ValueError('no blocks to join')
    if len(blocks) == 1:
        return blocks[0]
    parts, starts, base = [], [], 0
    for b in blocks:
        lo = int(b.start.min()) if len(b.start) else 0
        hi = int((b.start + b.size).max()) if len(b.start) else 0
        parts.append(b.buf[lo:hi])
        starts.append(b.start - lo + base)
        base += hi - lo
    return MessageBlock(blocks[0].topic, blocks[0].type_name,
                        np.concatenate([b.t_ns for b in blocks]), np.concatenate(parts),
                        np.concatenate(starts), np.concatenate([b.size for b in blocks]))


def repair_mcap(path, report=None):
    """
    Rewrite an incomplete MCAP file (no summary or footer) with everything recoverable.

    The recovered schemas, channels and messages are written to a new file with chunk
    indexes, statistics and a footer, which then atomically replaces the damaged one, so that
    readers that need the summary (rosbags, ``ros2 bag play``) accept it. Returns the
    ReadReport of the recovery scan.
    """
    path = Path(path)
    report = ReadReport() if report is None else report
    scan = _Scan(path, report)
    tmp = path.with_name(path.name + '.repair')
    if tmp.exists():
        tmp.unlink()
    out = None
    try:
        for block in _mcap_blocks(scan, None):
            if out is None:
                out = _McapFile(tmp, 'zstd', 3, 'gear_twin repair')
            _repair_register(out, scan)
            cid = next(c for c, ch in scan.channels.items() if ch.topic == block.topic)
            records, offsets = _pack_messages(np.full(len(block.t_ns), cid, np.uint16),
                                              block.t_ns, block.buf, block.start, block.size)
            out.add_packed(np.full(len(block.t_ns), cid, np.uint16),
                           block.t_ns.astype(np.uint64), records, offsets)
            if out.chunk_len >= 1 << 20:
                out.close_chunk()
        if out is None:
            out = _McapFile(tmp, 'zstd', 3, 'gear_twin repair')
        _repair_register(out, scan)
        out.finish(None)
        os.replace(tmp, path)
    except BaseException:
        if out is not None:
            out.abandon()
        if tmp.exists():
            tmp.unlink()
        raise
    return report


def _repair_register(out, scan):
    for sid, schema in scan.schemas.items():
        if sid not in out.schemas:
            out.add_schema(schema)
    for cid, channel in scan.channels.items():
        if cid not in out.channels:
            out.add_channel(channel)


def reindex(directory, repair=True):
    """
    Rebuild metadata.yaml of a bag directory from its MCAP files (like ``ros2 bag reindex``).

    For a recording that was killed: counts every recoverable message and takes topics, QoS
    and type hashes from the channel records; with ``repair`` incomplete files are rewritten
    first (repair_mcap). Returns the ReadReport of the scan.
    """
    directory = Path(directory)
    report = ReadReport()
    files = []
    topics = {}
    for f in bag_files(directory):
        if f.suffix != '.mcap':
            continue
        if repair:
            check = ReadReport()
            for _ in _mcap_blocks(_Scan(f, check), None):
                pass
            if check.incomplete_files:
                repair_mcap(f)
                report.problems += check.problems
        scan = _Scan(f, report)
        t0 = t1 = None
        n = 0
        counts = defaultdict(int)
        for block in _mcap_blocks(scan, None):
            lo, hi = int(block.t_ns.min()), int(block.t_ns.max())
            t0 = lo if t0 is None else min(t0, lo)
            t1 = hi if t1 is None else max(t1, hi)
            n += len(block.t_ns)
            counts[block.topic] += len(block.t_ns)
        for ch in scan.channels.values():
            if ch.topic not in topics:
                schema = scan.schemas.get(ch.schema_id)
                try:
                    qos = yaml.safe_load(ch.metadata.get('offered_qos_profiles', '')) or []
                except yaml.YAMLError:
                    qos = []
                definition = MessageDefinition(schema.name if schema is not None else '',
                                               'ros2msg', '',
                                               ch.metadata.get('topic_type_hash', ''))
                topics[ch.topic] = _Topic(ch.topic, definition,
                                          qos if isinstance(qos, list) else [])
            topics[ch.topic].count += counts.get(ch.topic, 0)
        files.append(_FileInfo(f.name, t0, t1, n))
    meta = {'rosbag2_bagfile_information': _bag_metadata(files, topics.values(), {})}
    tmp = directory / 'metadata.yaml.tmp'
    tmp.write_text(yaml.safe_dump(meta, default_flow_style=False, sort_keys=False),
                   encoding='utf-8')
    os.replace(tmp, directory / 'metadata.yaml')
    return report


# --------------------------------------------------------------------------------------------
# vectorised CDR field access (little-endian XCDR1, as Fast DDS / rclpy serialize)
# --------------------------------------------------------------------------------------------

def _gather(block, offsets, width):
    """Return (n, width) bytes at start + offsets of each message (strided view if regular)."""
    pos = block.start + offsets
    n = len(pos)
    if n > 2:
        step = int(pos[1] - pos[0])
        if step > 0 and pos[-1] + width <= len(block.buf) and np.all(np.diff(pos) == step):
            return np.lib.stride_tricks.as_strided(block.buf[pos[0]:], shape=(n, width),
                                                   strides=(step, 1), writeable=False)
    return block.buf[pos[:, None] + np.arange(width)]


def cdr_little_endian(block):
    """Boolean per message: encapsulation is CDR_LE (the only kind the fast paths decode)."""
    head = _gather(block, np.zeros(len(block.size), np.int64), 2)
    return (head[:, 0] == 0) & (head[:, 1] == 1)


def cdr_header(block):
    """
    Return (stamp_ns int64, body offset after the std_msgs/Header) per message.

    The body offset is relative to the CDR body (after the 4-byte encapsulation) and already
    aligned to 8, i.e. where a following float64 starts.
    """
    stamp = _gather(block, np.full(len(block.size), 4, np.int64), 8).copy()
    sec = stamp[:, :4].copy().view('<i4').ravel().astype(np.int64)
    nsec = stamp[:, 4:].copy().view('<u4').ravel().astype(np.int64)
    slen = _gather(block, np.full(len(block.size), 12, np.int64), 4).copy().view('<u4').ravel()
    after = 12 + slen.astype(np.int64)               # body offset after the frame_id string
    body = (after + 7) // 8 * 8
    return sec * 1_000_000_000 + nsec, body


def cdr_float64(block, body_offset):
    """float64 at CDR body offset(s) ``body_offset`` (scalar or per-message array)."""
    off = np.broadcast_to(np.asarray(body_offset, np.int64), block.size.shape) + 4
    if np.any(off + 8 > block.size):
        raise ValueError(f'{block.topic}: message shorter than the field read')
    return _gather(block, off, 8).copy().view('<f8').ravel()
