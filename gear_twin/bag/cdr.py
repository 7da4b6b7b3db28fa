"""Vectorised CDR field access (little-endian XCDR1, as Fast DDS / rclpy serialize)."""


import numpy as np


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
