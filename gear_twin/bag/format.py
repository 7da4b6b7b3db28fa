"""MCAP and rosbag2 format constants shared by the writer, the recorder and the reader."""

import struct

import numpy as np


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
