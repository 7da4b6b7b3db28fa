"""
Tests of gear_twin.bag.replay against independent references.

A bag written by ``rosbags`` (independent rosbag2 writer, MCAP and sqlite3) is replayed; its
outputs must equal feeding the same samples through gear_twin.twin.inputs.InputSync (the node's
streaming validator/resampler, sample by sample) into one Twin.advance call. The vectorised
validation is checked against InputSync's per-sample rules on adversarial streams.
"""

import threading
import time

from builtin_interfaces.msg import Time
from gear_twin import bag
from gear_twin.bag import inputs, paced, replay, replay_report
from gear_twin.cli import replay as replay_cli
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.twin.inputs import InputConfig, InputSync, limits_from_gearset, REJECT_REASONS
from gear_twin.twin.windows import QUANTITIES, STATS, window_values
from geometry_msgs.msg import TwistStamped, WrenchStamped
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from std_msgs.msg import String

STORE = get_typestore(Stores.ROS2_JAZZY)
T0 = 1_765_000_000_000_000_000


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


def drive_samples(seconds=0.25, rate=1000.0, seed=3):
    """Irregular torque/speed samples with a few bad ones; (topic, stamp, value, log)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    t = np.arange(n) / rate
    torque = 89.5 * (1.0 + 0.3 * np.sin(2 * np.pi * 7.0 * t)) + rng.normal(0, 0.5, n)
    speed = 83.78 * (1.0 + 0.05 * t)
    out = []
    for i in range(n):
        st = T0 + int(t[i] * 1e9) + int(rng.integers(-100_000, 100_000))
        ss = T0 + int(t[i] * 1e9) + 400_000 + int(rng.integers(-100_000, 100_000))
        out.append(('/rig/torque', st, torque[i], st + 150_000 + int(rng.integers(0, 50_000))))
        out.append(('/rig/speed', ss, speed[i], ss + 120_000 + int(rng.integers(0, 50_000))))
    # bad samples: NaN torque, duplicate speed stamp, torque far above the rating
    out.append(('/rig/torque', T0 + int(0.1e9) + 1, float('nan'), T0 + int(0.1e9) + 200_000))
    dup = next(o for o in out if o[0] == '/rig/speed' and o[1] > T0 + int(0.12e9))
    out.append(('/rig/speed', dup[1], 84.0, dup[3] + 1))
    out.append(('/rig/torque', T0 + int(0.15e9) + 3, 1e7, T0 + int(0.15e9) + 200_000))
    return sorted(out, key=lambda o: o[3])


def encode(topic, stamp, value):
    sec, nsec = divmod(stamp, 1_000_000_000)
    if topic.endswith('torque'):
        m = WrenchStamped()
        m.wrench.torque.z = float(value)
    else:
        m = TwistStamped()
        m.twist.angular.z = float(value)
    m.header.stamp = Time(sec=sec, nanosec=nsec)
    m.header.frame_id = 'input_shaft'
    return serialize_message(m)


def write_rosbags_bag(path, samples, storage=StoragePlugin.MCAP):
    types = {'/rig/torque': 'geometry_msgs/msg/WrenchStamped',
             '/rig/speed': 'geometry_msgs/msg/TwistStamped'}
    with Writer(path, version=9, storage_plugin=storage) as w:
        conns = {t: w.add_connection(t, ty, typestore=STORE) for t, ty in types.items()}
        chatter = w.add_connection('/chatter', 'std_msgs/msg/String', typestore=STORE)
        for i, (topic, stamp, value, log) in enumerate(samples):
            w.write(conns[topic], log, encode(topic, stamp, value))
            if i % 50 == 0:
                w.write(chatter, log + 1, serialize_message(String(data='hello')))


def reference_windows(gearset, samples, output_rate):
    """Push samples one by one into InputSync (the node's path), one Twin.advance, windows."""
    from gear_twin.twin.twin import Twin
    rate = gearset.model.internal_rate
    sync = InputSync(InputConfig(rate=rate, stale_timeout=3600.0, max_future=0.0,
                                 max_samples=10 ** 6), *limits_from_gearset(gearset))
    for topic, stamp, value, log in samples:
        stream = sync.torque if topic.endswith('torque') else sync.speed
        stream.push(stamp, value, log * 1e-9)
    win = int(round(rate / output_rate))
    now = samples[-1][3] * 1e-9
    n = sync.available(now) // win * win
    tq0, sp0 = sync.values_at(0)            # the node's start: equilibrium at the origin
    res = sync.take(n, now)
    twin = Twin(gearset)
    twin.state.reset(torque=tq0, speed=sp0)
    block = twin.advance(res.torque, res.speed)
    stamps = [sync.stamp_of((w + 1) * win) for w in range(n // win)]
    return window_values(block, n // win), stamps, sync, block


def read_windows(out_dir, topic='/rig/window'):
    rows, stamps, forces = [], [], []
    with AnyReader([out_dir], default_typestore=STORE) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for c, t, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, c.msgtype)
            rows.append(np.asarray(m.data[4:]).reshape(len(QUANTITIES), len(STATS)))
            stamps.append(int(m.data[0]) * 1_000_000_000 + int(m.data[1]))
        conns = [c for c in reader.connections if c.topic == '/rig/mesh_force']
        for c, t, raw in reader.messages(connections=conns):
            forces.append(reader.deserialize(raw, c.msgtype).wrench.force.x)
    return np.array(rows), stamps, np.array(forces)


@pytest.mark.parametrize('storage', [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_rosbags_bag_replays_to_the_cores_result(tmp_path, gearset, storage):
    samples = drive_samples()
    write_rosbags_bag(tmp_path / 'in', samples, storage)
    ref, ref_stamps, sync, block = reference_windows(gearset, samples, 200.0)
    s = replay.replay_bag(tmp_path / 'in', gearset, out_dir=tmp_path / 'out', output_rate=200.0,
                          block_seconds=0.03)
    assert s.topics.torque == '/rig/torque' and s.topics.speed == '/rig/speed'
    assert s.topics.skipped == {'/chatter': 'std_msgs/msg/String'}
    assert s.windows == len(ref) > 40
    assert s.accepted == {'torque': sync.torque.accepted, 'speed': sync.speed.accepted}
    expected = {r: sync.torque.counts[r] + sync.speed.counts[r] for r in REJECT_REASONS}
    assert s.rejected == expected
    assert expected['non_finite'] == 1 and expected['stamp_duplicate'] == 1
    assert expected['torque_limit'] == 1
    rows, stamps, forces = read_windows(tmp_path / 'out')
    assert stamps == ref_stamps
    # many small core blocks (0.03 s) vs one: the twin is resumable, fatigue state included
    np.testing.assert_allclose(rows, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
    np.testing.assert_allclose(forces, ref[:, 0, 0], rtol=1e-9)
    assert s.peak_force_dynamic == pytest.approx(np.abs(block.force_dynamic).max(), rel=1e-9)
    assert s.damage_pinion == pytest.approx(block.damage_pinion, rel=1e-6, abs=1e-300)
    # the output bag carries the recorded input bytes unchanged
    with AnyReader([tmp_path / 'in'], default_typestore=STORE) as r:
        src = sorted((c.topic, t, bytes(d)) for c, t, d in r.messages()
                     if c.topic != '/chatter')
    with AnyReader([tmp_path / 'out'], default_typestore=STORE) as r:
        out = sorted((c.topic, t, bytes(d)) for c, t, d in r.messages()
                     if c.topic in ('/rig/torque', '/rig/speed'))
    assert out == src


def test_validation_matches_input_sync_rule_by_rule(gearset):
    rng = np.random.default_rng(7)
    n = 3000
    stamp = T0 + np.cumsum(rng.integers(0, 3, n)) * 1_000_000    # duplicates (0 steps)
    stamp[rng.integers(0, n, 60)] -= rng.integers(1, 2_000_000_000, 60)   # late / backwards
    value = rng.normal(80.0, 400.0, n)
    value[rng.integers(0, n, 30)] = np.nan
    value[rng.integers(0, n, 30)] = np.inf
    t_lim, s_lim = limits_from_gearset(gearset)
    for limits, v in ((t_lim, value * 10), (s_lim, value)):
        mask, counts = inputs.validate(inputs.Samples(stamp, v, stamp), limits)
        sync = InputSync(InputConfig(rate=50000.0, max_future=0.0, max_samples=10 ** 6),
                         t_lim, s_lim)
        stream = sync.torque if limits is t_lim else sync.speed
        accepted = [stream.push(int(a), float(b), 0.0) is None for a, b in zip(stamp, v)]
        assert mask.tolist() == accepted
        assert counts == stream.counts
        assert sum(counts.values()) > 100


def test_choose_topics_by_name_and_type():
    types = {'/a/torque': 'geometry_msgs/msg/WrenchStamped',
             '/a/mesh_force': 'geometry_msgs/msg/WrenchStamped',
             '/a/speed': 'geometry_msgs/msg/TwistStamped', '/a/window': 'std_msgs/msg/Float64'}
    c = inputs.choose_topics(types)
    assert (c.torque, c.speed, c.joint_states) == ('/a/torque', '/a/speed', None)
    assert c.skipped == {'/a/mesh_force': 'geometry_msgs/msg/WrenchStamped',
                         '/a/window': 'std_msgs/msg/Float64'}
    c = inputs.choose_topics({'/x': types['/a/torque'], '/a/mesh_force': types['/a/torque'],
                              '/y': types['/a/speed']})
    assert (c.torque, c.speed) == ('/x', '/y')
    c = inputs.choose_topics(types, torque_topic='/a/window')
    assert c.torque == '/a/window'
    c = inputs.choose_topics({'/joint_states': 'sensor_msgs/msg/JointState', '/o': 'x/msg/Y'})
    assert c.joint_states == '/joint_states' and c.skipped == {'/o': 'x/msg/Y'}
    with pytest.raises(inputs.ReplayError, match='no torque/speed inputs'):
        inputs.choose_topics({'/o': 'std_msgs/msg/String'})
    with pytest.raises(inputs.ReplayError, match='not in the bag'):
        inputs.choose_topics(types, speed_topic='/nope')
    with pytest.raises(inputs.ReplayError, match='expected one of'):
        inputs.choose_topics(types, speed_topic='/a/torque')


def test_cli_on_a_truncated_recording(tmp_path, capsys, gearset):
    samples = drive_samples(0.2)
    rec = bag.BagRecorder(tmp_path / 'rec', background=False, chunk_bytes=4096)
    rec.add_topic('/rig/torque', 'geometry_msgs/msg/WrenchStamped')
    rec.add_topic('/rig/speed', 'geometry_msgs/msg/TwistStamped')
    for topic, stamp, value, log in samples:
        rec.write(topic, encode(topic, stamp, value), log)
    rec.close()
    f = tmp_path / 'rec' / 'rec_0.mcap'
    data = f.read_bytes()
    f.write_bytes(data[:int(len(data) * 0.6)])     # killed recorder: 60 % of the file
    (tmp_path / 'rec' / 'metadata.yaml').unlink()
    code = replay_cli.main(['gear_twin_replay', str(tmp_path / 'rec'), '--out',
                            str(tmp_path / 'out'), '--no-progress', '--output-rate', '500'])
    text = capsys.readouterr().out
    assert code == replay_report.PARTIAL_EXIT
    assert 'recovered' in text and 'incomplete file' in text
    assert 'WARNING        partial input' in text
    s = replay.replay_bag(tmp_path / 'rec', gearset)
    assert not s.read_complete
    assert 0.08 < s.twin_seconds < 0.16             # about 60 % of 0.2 s
    assert 'output bag' in text and 'peak force' in text and 'K_v max' in text
    assert replay_cli.main(['gear_twin_replay', str(tmp_path / 'missing')]) == 1
    assert 'gear_twin_replay:' in capsys.readouterr().err
    assert replay_cli.main(['gear_twin_replay', str(tmp_path / 'rec'), '--out',
                            str(tmp_path / 'out')]) == 1          # never overwrites a bag
    assert 'not empty' in capsys.readouterr().err


def test_paced_publishing_keeps_timing_and_restamps(tmp_path):
    samples = [s for s in drive_samples(0.3) if np.isfinite(s[2]) and abs(s[2]) < 1e4]
    write_rosbags_bag(tmp_path / 'in', samples)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=57)
    try:
        node = rclpy.create_node('paced_test', context=ctx)
        got = []
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(WrenchStamped, '/rig/torque',
                                 lambda m: got.append((time.time_ns(), m)), qos)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        spin = threading.Thread(target=ex.spin, daemon=True)
        spin.start()
        pub_node = rclpy.create_node('paced_pub', context=ctx)
        time.sleep(0.3)                              # discovery
        start = time.time_ns()
        s = paced.paced_replay(tmp_path / 'in', pub_node, ['/rig/torque', '/rig/speed'],
                               rate_factor=2.0, loops=2)
        n_torque = sum(1 for x in samples if x[0] == '/rig/torque')
        end = time.monotonic() + 5.0
        while len(got) < 2 * n_torque and time.monotonic() < end:
            time.sleep(0.01)
        span = (samples[-1][3] - samples[0][3]) * 1e-9
        assert s.published == 2 * len(samples) and s.loops == 2
        assert s.wall_seconds == pytest.approx(2 * span / 2.0, abs=0.08)
        assert len(got) == 2 * n_torque
        stamps = np.array([m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec
                           for _, m in got])
        orig = np.array([x[1] for x in samples if x[0] == '/rig/torque'])
        d_new = np.diff(stamps[:n_torque])
        np.testing.assert_allclose(d_new, np.diff(orig) / 2.0, atol=2)     # ns
        assert np.all(np.diff(stamps) > 0)           # the second loop continues forward
        # on the wall clock: stamped when published, received a few ms later
        assert start < stamps[0] and 0 <= got[0][0] - stamps[0] < 0.03e9
        assert [m.wrench.torque.z for _, m in got[:n_torque]] == \
            [x[2] for x in samples if x[0] == '/rig/torque']
    finally:
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)


def test_output_messages_equal_the_nodes_encoders():
    from gear_twin.bag.messages import ArrayEncoder, WrenchEncoder
    enc = replay._Outputs('gear_mesh')
    stamps = np.array([T0, T0 + 123_456_789])
    fx = np.array([1234.5, -7.25])
    rows = enc.force(stamps, fx)
    node_enc = WrenchEncoder('gear_mesh')
    assert [r.tobytes() for r in rows] == [node_enc.encode(int(t), f) for t, f in zip(stamps, fx)]
    vals = np.random.default_rng(0).normal(size=(2, enc.length))
    assert [r.tobytes() for r in enc.window(vals)] == [ArrayEncoder().encode(v) for v in vals]
    m = deserialize_message(rows[1].tobytes(), WrenchStamped)
    assert m.wrench.force.x == -7.25 and m.header.frame_id == 'gear_mesh'


def test_rerun_recording_keeps_the_peaks(tmp_path, gearset):
    from rerun.chunk import RrdReader
    samples = drive_samples(0.2)
    write_rosbags_bag(tmp_path / 'in', samples)
    s = replay.replay_bag(tmp_path / 'in', gearset, rerun_path=tmp_path / 'r.rrd',
                          block_seconds=0.02, rerun_series_hz=200.0)
    assert s.rerun_path == str(tmp_path / 'r.rrd') and not s.errors
    values = []
    for chunk in RrdReader(str(tmp_path / 'r.rrd')).stream():
        if chunk.entity_path.lstrip('/') == 'series/force/dynamic' and not chunk.is_static:
            batch = chunk.to_record_batch()
            values.append(batch.column('Scalars:scalars').flatten().to_numpy())
    values = np.concatenate(values) * 1e3             # the recording shows kN
    # min/max decimation to 200 Hz keeps every window's extremes: the peak survives exactly
    assert np.abs(values).max() == pytest.approx(s.peak_force_dynamic, rel=1e-12)
    assert 0.15 * 200.0 < len(values) < 0.2 * 50000 / 10     # decimated, not raw


def test_joint_state_bag_gives_the_same_result_as_stamped(tmp_path, gearset):
    from sensor_msgs.msg import JointState
    samples = [s for s in drive_samples(0.2) if np.isfinite(s[2])]
    torque = {s[1]: s for s in samples if s[0] == '/rig/torque'}
    speed = sorted(s for s in samples if s[0] == '/rig/speed')
    joint = []                  # one JointState per torque sample, speed resampled onto it
    for stamp, (_, _, value, log) in sorted(torque.items()):
        sv = float(np.interp(stamp, [s[1] for s in speed], [s[2] for s in speed]))
        joint.append((stamp, value, sv, log))
    with Writer(tmp_path / 'js', version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection('/rig/joint_states', 'sensor_msgs/msg/JointState',
                                typestore=STORE)
        for stamp, eff, vel, log in joint:
            m = JointState(name=['other', 'input_shaft'], velocity=[0.0, vel],
                           effort=[0.0, eff])
            m.header.stamp = Time(sec=stamp // 10 ** 9, nanosec=stamp % 10 ** 9)
            w.write(conn, log, serialize_message(m))
    flat = sorted([('/rig/torque', s, e, lg) for s, e, _, lg in joint]
                  + [('/rig/speed', s, v, lg) for s, _, v, lg in joint], key=lambda o: o[3])
    ref, ref_stamps, _, _ = reference_windows(gearset, flat, 200.0)
    s = replay.replay_bag(tmp_path / 'js', gearset, out_dir=tmp_path / 'out', output_rate=200.0)
    assert s.topics.joint_states == '/rig/joint_states'
    rows, stamps, _ = read_windows(tmp_path / 'out')
    assert stamps == ref_stamps
    np.testing.assert_allclose(rows, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_paced_console_script(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path
    script = Path(sys.executable).parent / 'gear_twin_replay'
    if not script.exists():
        pytest.skip('gear_twin_replay is not installed')
    samples = [s for s in drive_samples(0.2) if np.isfinite(s[2]) and abs(s[2]) < 1e4]
    write_rosbags_bag(tmp_path / 'in', samples)
    env = dict(os.environ, ROS_DOMAIN_ID='58')
    res = subprocess.run([str(script), str(tmp_path / 'in'), '--paced', '--rate-factor', '4'],
                         env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert f'published {len(samples)} messages on /rig/torque, /rig/speed' in res.stdout
