"""
CDR (XCDR1, little endian) of the few message types on the twin's hot path.

Raw subscriptions hand bytes; decoding the stamp and one double directly avoids building a
Python message object per sample, and encoding the outputs from templates avoids it on the way
out. The same bytes go to the bag recorder. No rclpy imports: plain bytes in and out.
"""

import struct

from gear_twin.twin.windows import HEADER, QUANTITIES, STATS

_ENCAPSULATION = b'\x00\x01\x00\x00'   # CDR little endian
_HDR = struct.Struct('<iII')


def _cdr_string(s, offset):
    """Return CDR bytes of a string at offset (relative to the payload start, 4-aligned)."""
    b = s.encode() + b'\x00'
    out = struct.pack('<I', len(b)) + b
    return out + b'\x00' * (-(offset + len(out)) % 4)


def decode_stamped_z(data):
    """
    Return (stamp_ns, frame_id bytes, z) of a WrenchStamped torque.z or TwistStamped angular.z.

    Both messages are a Header followed by two Vector3; the wanted value is the sixth double.
    """
    if data[1] != 1:   # big-endian or XCDR2 payload: let rclpy decode it
        return None
    sec, nsec, n = _HDR.unpack_from(data, 4)
    end = 16 + n
    frame = data[16:end - 1]
    off = 4 + ((end - 4 + 7) & ~7)
    return sec * 1000000000 + nsec, frame, struct.unpack_from('<d', data, off + 40)[0]


class WrenchEncoder:
    """Encode WrenchStamped messages with only force.x set, for one fixed frame_id."""

    def __init__(self, frame_id):
        frame = _cdr_string(frame_id, 8)
        pad = b'\x00' * (-(8 + len(frame)) % 8)
        self._tail = frame + pad
        self._fmt = struct.Struct('<iI')

    def encode(self, stamp_ns, fx):
        """Return the CDR bytes for one message."""
        sec, nsec = divmod(int(stamp_ns), 1000000000)
        return b''.join((_ENCAPSULATION, self._fmt.pack(sec, nsec), self._tail,
                         struct.pack('<6d', fx, 0.0, 0.0, 0.0, 0.0, 0.0)))


class ArrayEncoder:
    """Encode Float64MultiArray messages of a fixed labelled layout."""

    def __init__(self):
        labels = (('quantity=' + ','.join(f'{q}[{u}]' for q, u in QUANTITIES),
                   len(QUANTITIES), len(QUANTITIES) * len(STATS)),
                  ('stat=' + ','.join(STATS), len(STATS), len(STATS)))
        body = struct.pack('<I', len(labels))
        for label, size, stride in labels:
            body += _cdr_string(label, len(body)) + struct.pack('<II', size, stride)
        body += struct.pack('<I', len(HEADER))
        self.length = len(HEADER) + len(QUANTITIES) * len(STATS)
        body += struct.pack('<I', self.length)
        body += b'\x00' * (-len(body) % 8)
        self._prefix = _ENCAPSULATION + body

    def encode(self, values):
        """Return the CDR bytes for one message; values: float64 array of self.length."""
        return self._prefix + values.tobytes()


_U32 = struct.Struct('<I')
_F64 = struct.Struct('<d')


def decode_joint_state(data, joint):
    """
    Return (stamp_ns, frame_id bytes, effort, velocity) of joint in a sensor_msgs/JointState.

    joint: the joint name as bytes. effort / velocity are None when the joint is not named or
    its array is shorter than the name list position. Returns None for a payload this decoder
    does not read (big endian, XCDR2): let rclpy decode it. Raises struct.error or ValueError
    on truncated or inconsistent bytes.
    """
    if data[1] != 1:
        return None
    sec, nsec, n = _HDR.unpack_from(data, 4)
    pos = 16 + n
    frame = data[16:pos - 1]
    pos += -(pos - 4) % 4
    count = _U32.unpack_from(data, pos)[0]
    pos += 4
    index = None
    for i in range(count):
        pos += -(pos - 4) % 4
        n = _U32.unpack_from(data, pos)[0]
        if index is None and data[pos + 4:pos + 3 + n] == joint and n == len(joint) + 1:
            index = i
        pos += 4 + n
        if pos > len(data):
            raise ValueError('JointState: name past the end of the message')
    values = []
    for _ in range(3):                       # position, velocity, effort
        pos += -(pos - 4) % 4
        k = _U32.unpack_from(data, pos)[0]
        pos += 4
        if k:
            pos += -(pos - 4) % 8
        if pos + 8 * k > len(data):
            raise ValueError('JointState: array past the end of the message')
        values.append(_F64.unpack_from(data, pos + 8 * index)[0]
                      if index is not None and index < k else None)
        pos += 8 * k
    return sec * 1000000000 + nsec, frame, values[2], values[1]


def encode_diagnostic_array(stamp_ns, statuses, frame_id=''):
    """
    Return the CDR bytes of a diagnostic_msgs/DiagnosticArray, every padding byte zero.

    statuses: sequence of (level int 0..3, name, message, hardware_id, [(key, value), ...]).
    Byte-deterministic (the same content gives the same bytes), unlike a serialisation through
    the rmw, which leaves the padding after each ``level`` byte as it found it in memory.
    """
    parts = []
    pos = 0             # offset in the payload after the encapsulation header (CDR origin)

    def put(data):
        nonlocal pos
        parts.append(data)
        pos += len(data)

    def u32(v):
        pad = -pos % 4
        if pad:
            put(b'\x00' * pad)
        put(_U32.pack(v))

    def string(s):
        b = str(s).encode() + b'\x00'
        u32(len(b))
        put(b)

    sec, nsec = divmod(int(stamp_ns), 1000000000)
    put(_HDR.pack(sec, nsec, 0)[:8])
    string(frame_id)
    u32(len(statuses))
    for level, name, message, hardware_id, values in statuses:
        if not 0 <= int(level) <= 255:
            raise ValueError(f'DiagnosticStatus level {level}: must be a byte (0..255)')
        put(bytes((int(level),)))
        string(name)
        string(message)
        string(hardware_id)
        u32(len(values))
        for key, value in values:
            string(key)
            string(value)
    return _ENCAPSULATION + b''.join(parts)
