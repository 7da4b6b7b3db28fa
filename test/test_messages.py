"""CDR codecs of the hot path against rclpy's own (de)serialisation."""

import struct

from gear_twin.bag.messages import decode_joint_state, decode_stamped_z, WrenchEncoder
from geometry_msgs.msg import TwistStamped, WrenchStamped
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState


def _random_joint_state(rng):
    m = JointState()
    m.header.stamp.sec = int(rng.integers(0, 2 ** 31 - 1))
    m.header.stamp.nanosec = int(rng.integers(0, 10 ** 9))
    m.header.frame_id = 'f' * int(rng.integers(0, 9))
    m.name = ['j' * int(rng.integers(1, 7)) + str(i) for i in range(int(rng.integers(0, 5)))]
    for field in ('position', 'velocity', 'effort'):
        setattr(m, field, list(rng.normal(size=int(rng.integers(0, 6)))))
    return m


def test_joint_state_decoder_equals_rclpy_on_random_messages():
    rng = np.random.default_rng(5)
    for _ in range(500):
        m = _random_joint_state(rng)
        names = list(m.name)
        data = serialize_message(m)
        ref = deserialize_message(data, JointState)       # rclpy's decoding of the same bytes
        picks = ['absent'] + names + [n[:-1] for n in names] + [n + 'x' for n in names]
        for target in picks:       # exact names only: a prefix or extension is another joint
            i = names.index(target) if target in names else None
            want = (ref.header.stamp.sec * 10 ** 9 + ref.header.stamp.nanosec,
                    ref.header.frame_id.encode(),
                    float(ref.effort[i]) if i is not None and i < len(ref.effort) else None,
                    float(ref.velocity[i]) if i is not None and i < len(ref.velocity) else None)
            assert decode_joint_state(data, target.encode()) == want, (names, target)


def test_truncated_joint_state_raises_and_other_encodings_are_left_to_rclpy():
    m = JointState(name=['wheel', 'input_shaft'], position=[0.0, 0.0], velocity=[1.0, 55.0],
                   effort=[9.0, 95.0])
    data = serialize_message(m)
    assert decode_joint_state(data, b'input_shaft')[2:] == (95.0, 55.0)
    for cut in (20, 40, len(data) - 9):
        with pytest.raises((ValueError, struct.error)):
            decode_joint_state(data[:cut], b'input_shaft')
    big_endian = data[:1] + b'\x00' + data[2:]
    assert decode_joint_state(big_endian, b'input_shaft') is None


def test_stamped_decoder_and_wrench_encoder_equal_rclpy():
    w = WrenchStamped()
    w.header.stamp.sec, w.header.stamp.nanosec = 1797190000, 123456789
    w.header.frame_id = 'input_shaft'
    w.wrench.torque.z = -89.5
    assert decode_stamped_z(serialize_message(w)) == (1797190000123456789, b'input_shaft', -89.5)
    t = TwistStamped()
    t.header.frame_id = ''
    t.twist.angular.z = 83.78
    assert decode_stamped_z(serialize_message(t)) == (0, b'', 83.78)
    out = deserialize_message(WrenchEncoder('gear_mesh').encode(1797190000123456789, 1671.4),
                              WrenchStamped)
    assert (out.header.stamp.sec, out.header.stamp.nanosec) == (1797190000, 123456789)
    assert out.header.frame_id == 'gear_mesh' and out.wrench.force.x == 1671.4
    assert out.wrench.torque.z == 0.0
