"""
Bags after a crash and what the tools say about them: gear_twin_bag info / check / reindex.

A recorder in a child process is SIGKILLed while it writes (split and unsplit); the bag is then
read by gear_twin's recovering reader and by the independent readers rosbags and mcap, before
and after ``gear_twin_bag reindex``. Damaged inputs (truncated, random bytes, empty, magic only,
malformed metadata.yaml) must be named for what they are.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from gear_twin import bag
from gear_twin.bag.info import bag_info, expected_counts
from gear_twin.bag.messages import encode_diagnostic_array
from gear_twin.cli.bagtool import main as bag_main
from geometry_msgs.msg import WrenchStamped
from mcap.reader import make_reader
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from rosbags.typesys import get_typestore, Stores

STORE = get_typestore(Stores.ROS2_JAZZY)
T0 = 1_765_000_000_000_000_000
FLUSH = 0.5
BAG_CLI = Path(sys.executable).parent / 'gear_twin_bag'
RERUN = Path(sys.executable).parent / 'rerun'


def _rerun(command, path):
    return subprocess.run([str(RERUN), 'mcap', command, str(path)], capture_output=True,
                          text=True, timeout=120)


#: Writes message i (torque.z = i) at wall time start + i ms until killed; prints the start.
CHILD = r"""
from gear_twin import bag
from geometry_msgs.msg import WrenchStamped
from rclpy.serialization import serialize_message
import sys, time
split = float(sys.argv[2]) or None
rec = bag.BagRecorder(sys.argv[1], split_seconds=split, flush_period={flush})
rec.add_topic('/torque', 'geometry_msgs/msg/WrenchStamped')
m = WrenchStamped()
serialize_message(m)            # load the type support before the clock starts
start = time.monotonic()
print(time.time_ns(), flush=True)
i = 0
while True:
    delay = start + i * 1e-3 - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    m.wrench.torque.z = float(i)
    rec.write('/torque', serialize_message(m), time.time_ns())
    i += 1
""".format(flush=FLUSH)


def _rosbags_values(path):
    with AnyReader([Path(path)], default_typestore=STORE) as r:
        return [(t, STORE.deserialize_cdr(d, c.msgtype).wrench.torque.z)
                for c, t, d in r.messages()]


def _mcap_values(files):
    out = []
    for f in files:
        with open(f, 'rb') as fh:
            for _, _, m in make_reader(fh).iter_messages():
                out.append((m.log_time, deserialize_message(m.data, WrenchStamped)
                            .wrench.torque.z))
    return sorted(out)


def _own_values(path):
    return sorted((t, deserialize_message(d, WrenchStamped).wrench.torque.z)
                  for _, _, d, t in bag.read_messages(path))


def _kill_recording(directory, split, seconds=2.72):
    proc = subprocess.Popen([sys.executable, '-c', CHILD, str(directory), str(split)],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip(), 'the recording child did not start'
        time.sleep(seconds)
        kill_ns = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return kill_ns


def _split_starts(stamps, split):
    """First stamps (ns) of the split files BagRecorder makes of ``stamps`` (no split: one)."""
    starts = stamps[:1]
    for t in stamps:
        if split and t - starts[-1] >= int(split * 1e9):
            starts.append(t)
    return starts


@pytest.mark.parametrize('split', [0.0, 0.6])
def test_sigkill_bag_is_plainly_incomplete_then_reindexed_for_every_reader(tmp_path, split):
    directory = tmp_path / 'rig'
    kill_ns = _kill_recording(directory, split)    # 2.72 s: late in a flush period
    files = sorted(directory.glob('*.mcap'))
    own = _own_values(directory)
    # the split rule applied to the recovered stamps (a file starts at the first message >=
    # split after the previous start); a file opened for a message lost in the last flush
    # period may exist too. Under load the child starts late: count from the stamps, not 2.72 s.
    starts = _split_starts([t for t, _ in own], split)
    assert len(files) in (len(starts), len(starts) + 1), (files, len(starts))
    assert len(starts) >= (2 if split else 1), 'the recording did not span one split'
    # as rosbag2: no metadata.yaml before close, never a stale one listing some of the files
    assert not (directory / 'metadata.yaml').exists()
    with pytest.raises(Exception):
        _rosbags_values(directory)
    values = [v for _, v in own]
    # a gap-free prefix of what was written, and the flush bound: all but the last 0.5 s
    assert values == [float(i) for i in range(len(values))]
    lost_s = (kill_ns - own[-1][0]) * 1e-9
    print(f'SIGKILL split={split}: {len(values)} messages recovered, last {lost_s:.3f} s lost '
          f'(bound {FLUSH} s, load {os.getloadavg()[0]:.1f})')
    assert 0 <= lost_s <= FLUSH, lost_s
    info = bag_info(directory)
    assert info.state == 'incomplete' and info.messages == len(values)
    assert any('metadata.yaml missing' in p for p in info.problems), info.problems
    assert bag_main(['check', str(directory)]) == 1
    if RERUN.exists():          # rerun's checker refuses the file that was being written
        assert _rerun('check', files[-1]).returncode != 0
    # the closed split files are whole MCAP files (mcap's summary reader), the open one not
    if split:
        assert _mcap_values(files[:-1]) == own[:len(_mcap_values(files[:-1]))]
    assert bag_main(['reindex', str(directory)]) == 0
    assert bag_main(['check', str(directory)]) == 0
    assert _rosbags_values(directory) == own
    assert _mcap_values(sorted(directory.glob('*.mcap'))) == own
    meta = bag.read_metadata(directory)
    assert meta['message_count'] == len(own)
    assert sorted(meta['relative_file_paths']) == sorted(f.name for f in files)
    # a third reader: rerun's MCAP checker accepts every repaired file, with our counts
    if RERUN.exists():
        total = 0
        for f in sorted(directory.glob('*.mcap')):
            assert _rerun('check', f).returncode == 0, f
            info = _rerun('info', f).stdout
            total += int(next(x for x in info.splitlines()
                              if x.strip().startswith('Messages')).split()[-1])
        assert total == len(own)


def test_split_recording_writes_metadata_only_at_close(tmp_path):
    rec = bag.BagRecorder(tmp_path / 'b', split_seconds=0.01, background=False)
    rec.add_topic('/torque', 'geometry_msgs/msg/WrenchStamped')
    data = serialize_message(WrenchStamped())
    for i in range(100):
        rec.write('/torque', data, T0 + i * 1_000_000)
    assert len(list((tmp_path / 'b').glob('*.mcap'))) >= 9
    assert not (tmp_path / 'b' / 'metadata.yaml').exists()
    rec.close()
    meta = bag.read_metadata(tmp_path / 'b')
    assert meta['message_count'] == 100 and len(meta['relative_file_paths']) >= 9
    with AnyReader([tmp_path / 'b'], default_typestore=STORE) as r:
        assert sum(1 for _ in r.messages()) == 100


def _complete_bag(directory, n=300):
    rec = bag.BagRecorder(directory, background=False, chunk_bytes=4096)
    rec.add_topic('/torque', 'geometry_msgs/msg/WrenchStamped')
    rec.add_topic('/other', 'geometry_msgs/msg/WrenchStamped')
    m = WrenchStamped()
    for i in range(n):
        m.wrench.torque.z = float(i)
        rec.write('/torque' if i % 3 else '/other', serialize_message(m), T0 + i * 1_000_000)
    rec.close()
    return directory


def test_info_of_a_complete_bag_agrees_with_rosbags_and_mcap(tmp_path, capsys):
    directory = _complete_bag(tmp_path / 'ok')
    info = bag_info(directory)
    assert info.state == 'complete' and not info.problems
    with AnyReader([directory], default_typestore=STORE) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        assert sum(1 for _ in r.messages()) == info.messages == 300
    own = {t: s.messages for t, s in info.topics.items()}
    assert own == counts == {'/torque': 200, '/other': 100}
    with open(directory / 'ok_0.mcap', 'rb') as fh:
        stats = make_reader(fh).get_summary().statistics
    assert info.start_ns == stats.message_start_time == T0
    assert info.end_ns == stats.message_end_time == T0 + 299_000_000
    assert abs(info.duration_s - 0.299) < 1e-12
    assert expected_counts(directory) == ({'/torque': 200, '/other': 100}, 'metadata.yaml')
    assert bag_main(['info', str(directory)]) == 0
    out = capsys.readouterr().out
    assert 'Topic: /torque | Type: geometry_msgs/msg/WrenchStamped | Count: 200' in out
    assert 'State:             complete' in out
    assert bag_main(['check', str(directory)]) == 0
    out = capsys.readouterr().out
    assert 'rosbags:           300 messages' in out and 'mcap:              300 messages' in out


def test_truncated_bag_is_reported_with_what_metadata_promises(tmp_path, capsys):
    directory = _complete_bag(tmp_path / 'cut', n=3000)
    f = directory / 'cut_0.mcap'
    f.write_bytes(f.read_bytes()[:f.stat().st_size // 2])
    info = bag_info(directory)
    assert info.state == 'incomplete'
    assert 0 < info.messages < 3000 and info.metadata_messages == 3000
    assert info.topics['/torque'].expected == 2000
    assert any('metadata.yaml says 2000 messages' in p for p in info.problems), info.problems
    assert bag_main(['check', str(directory)]) == 1
    out = capsys.readouterr().out
    assert '(metadata.yaml says 3000)' in out and 'bag says 2000' in out
    # mcap's own reader: the summary is gone (independent confirmation of the damage)
    with open(f, 'rb') as fh:
        try:
            summary = make_reader(fh).get_summary()
        except Exception:  # noqa: B902 - refused: as good as no summary
            summary = None
    assert summary is None


@pytest.mark.parametrize('content', [b'', bag.MAGIC, bytes(np.random.default_rng(3).integers(
    0, 256, 5000, dtype=np.uint8))], ids=['empty', 'magic_only', 'random'])
def test_not_a_bag_says_so(tmp_path, capsys, content):
    f = tmp_path / 'x.mcap'
    f.write_bytes(content)
    info = bag_info(f)
    if content == bag.MAGIC:
        # the magic alone: an MCAP file that holds nothing (not even a header record)
        assert info.messages == 0 and info.state in ('incomplete', 'unreadable')
    else:
        assert info.state == 'unreadable'
        assert any('not an MCAP file (bad magic)' in p for p in info.problems), info.problems
        assert bag_main(['check', str(f)]) == 2
        assert 'not an MCAP file (bad magic)' in capsys.readouterr().out
    assert bag_main(['info', str(tmp_path / 'nothing_here')]) == 2
    assert 'no bag at' in capsys.readouterr().err


def test_malformed_metadata_named_and_the_mcap_read(tmp_path):
    directory = _complete_bag(tmp_path / 'bad')
    (directory / 'metadata.yaml').write_text('rosbag2_bagfile_information:\n  files: [\n')
    problems = []
    assert bag.read_metadata(directory, problems) is None
    assert 'metadata.yaml line 3' in problems[0] and 'unicode string' not in problems[0]
    assert len(list(bag.read_messages(directory))) == 300
    assert sum(i.count for i in bag.bag_topics(directory).values()) == 300
    info = bag_info(directory)
    assert info.metadata.startswith('malformed: ') and info.messages == 300
    (directory / 'metadata.yaml').write_text('just a string\n')
    assert bag.read_metadata(directory) is None
    assert sum(i.count for i in bag.bag_topics(directory).values()) == 300
    assert 'no rosbag2_bagfile_information' in bag_info(directory).metadata


def test_resonance_cdr_is_byte_deterministic():
    statuses = [(1, '/rig/gear_twin: resonance', 'mode 3 (2597 Hz) at 2x mesh', 'paper', ()),
                (0, 'x', '', 'hw', [('band', '0.1'), ('k', '')])]
    data = encode_diagnostic_array(T0 + 123, statuses)
    # rosbags' serializer (independent, zero padding) gives back exactly these bytes
    typ = 'diagnostic_msgs/msg/DiagnosticArray'
    assert bytes(STORE.serialize_cdr(STORE.deserialize_cdr(data, typ), typ)) == data
    msg = deserialize_message(data, DiagnosticArray)
    assert [(s.level[0], s.name, s.message, s.hardware_id,
             [(kv.key, kv.value) for kv in s.values]) for s in msg.status] == \
        [(a, b, c, d, list(e)) for a, b, c, d, e in statuses]
    assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == T0 + 123
    # rclpy's serialisation has the same length and differs at most in padding bytes
    ref = serialize_message(msg)
    assert len(ref) == len(data)
    with pytest.raises(ValueError):
        encode_diagnostic_array(0, [(256, 'a', 'b', 'c', ())])


def test_bag_cli_is_installed(tmp_path):
    if not BAG_CLI.exists():
        pytest.skip(f'{BAG_CLI} is not installed (make setup)')
    directory = _complete_bag(tmp_path / 'cli')
    out = subprocess.run([str(BAG_CLI), 'info', str(directory)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert 'Messages:          300 readable' in out.stdout


def test_node_resonance_topic_and_recording_errors(tmp_path):
    """The node's /resonance bytes are deterministic; set_recording reports a failure."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from std_srvs.srv import SetBool
    from gear_twin.ros.node import TwinNode
    ctx = Context()
    rclpy.init(context=ctx, domain_id=90 + os.getpid() % 10)
    blocker = tmp_path / 'file'
    blocker.write_text('x')
    node = TwinNode(context=ctx, namespace='/rt', parameter_overrides=[
        Parameter('record_dir', value=str(blocker / 'bag'))])
    helper = rclpy.create_node('helper', context=ctx)
    got = []
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    helper.create_subscription(DiagnosticArray, '/rt/resonance', got.append, QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL), raw=True)
    client = helper.create_client(SetBool, '/rt/set_recording')
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(helper)
    logged = []
    try:
        node._publish_resonance(('mode 3 near 2x mesh', 'contact loss'), T0 + 5)
        end = time.monotonic() + 10.0
        while time.monotonic() < end and not got:
            ex.spin_once(timeout_sec=0.05)
        assert got, 'no /resonance message'
        typ = 'diagnostic_msgs/msg/DiagnosticArray'
        data = bytes(got[-1])
        assert bytes(STORE.serialize_cdr(STORE.deserialize_cdr(data, typ), typ)) == data
        assert [s.message for s in deserialize_message(data, DiagnosticArray).status] == \
            ['mode 3 near 2x mesh', 'contact loss']
        # recording into a directory that cannot be created: success=False, the reason, ERROR
        logger = node.get_logger()
        original = logger.error
        logger.error = lambda text, *a, **k: (logged.append(text), original(text, *a, **k))
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(SetBool.Request(data=True))
        ex.spin_until_future_complete(future, timeout_sec=10.0)
        res = future.result()
        assert res is not None and res.success is False
        assert 'cannot start recording' in res.message and str(blocker) in res.message
        assert logged and 'cannot start recording' in logged[-1]
        assert node.status()['recording'] == ''
        # a writable directory afterwards: success
        assert node.set_parameters([Parameter('record_dir',
                                              value=str(tmp_path / 'ok_bag'))])[0].successful
        future = client.call_async(SetBool.Request(data=True))
        ex.spin_until_future_complete(future, timeout_sec=10.0)
        assert future.result().success, future.result().message
        assert node.status()['recording'] == str(tmp_path / 'ok_bag')
    finally:
        ex.shutdown()
        node.destroy_node()
        helper.destroy_node()
        rclpy.try_shutdown(context=ctx)
