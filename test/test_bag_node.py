"""
Recording in a real gear_twin_node: SIGKILL, SIGTERM and an unwritable bag directory.

The node runs as its own process (the console script, record:=true, a unique ROS_DOMAIN_ID);
this test publishes stamped torque/speed at 1 kHz over reliable QoS and knows exactly what it
sent, and follows the node's /diagnostics to know what the node had received and when. The bag
is read back with gear_twin.bag (recovering scan) and rosbags (independent).
"""

from collections import namedtuple
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from gear_twin import bag
from geometry_msgs.msg import TwistStamped, WrenchStamped
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosbags.typesys import get_typestore, Stores

NODE = Path(sys.executable).parent / 'gear_twin_node'
NS = '/bagtest'
OUTPUT_RATE = 100.0
#: Everything one test publishes fits in the history of both ends (KEEP_LAST, reliable): a
#: busy node only delays messages, DDS drops none, and what the node took is a prefix of what
#: was sent.
MAX_SENT = 9000
DEPTH = 10000
RELIABLE = QoSProfile(depth=DEPTH, reliability=ReliabilityPolicy.RELIABLE)
DOMAIN = 40 + os.getpid() % 50
#: One /diagnostics report of the node, with the wall time (ns) it was received here.
Report = namedtuple('Report', 'wall_ns torque speed rejected windows lag_s')
#: Generous bounds for a loaded 2-core machine; a normal run takes a few seconds.
TIMEOUT = 60.0
#: For waits that include the node compiling its kernels (only if it cannot use the cache that
#: warm_kernels wrote, e.g. after an edit of the core in between: minutes on a loaded machine).
COMPILE_TIMEOUT = 180.0


def _msg(kind, stamp_ns, value):
    m = WrenchStamped() if kind == 'torque' else TwistStamped()
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    m.header.stamp = Time(sec=sec, nanosec=nsec)
    m.header.frame_id = 'input_shaft'
    if kind == 'torque':
        m.wrench.torque.z = value
    else:
        m.twist.angular.z = value
    return m


class Driver:
    """
    Publish torque and speed at 1 kHz; remember every stamp sent and when.

    Also follows the node's /diagnostics: ``seen`` lists a :data:`Report` of each of its
    reports (accepted and rejected inputs, windows published, twin lag).
    """

    def __init__(self, domain):
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('bag_driver', context=self.ctx)
        self.pubs = {k: self.node.create_publisher(WrenchStamped if k == 'torque' else
                                                   TwistStamped, f'{NS}/{k}', RELIABLE)
                     for k in ('torque', 'speed')}
        self.sent = []          # (stamp_ns, wall_ns) per torque message
        self.seen = []
        self.stop = threading.Event()
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                      QoSProfile(depth=100))
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)

    def _on_diagnostics(self, msg):
        now = time.time_ns()
        values = {}
        for s in msg.status:
            if s.name.startswith(f'{NS}/') and s.name.endswith((': inputs', ': twin')):
                values.update({kv.key: kv.value for kv in s.values})
        if 'torque_accepted' in values and 'windows_published' in values:
            rejected = sum(int(v) for k, v in values.items() if k.startswith('rejected_'))
            self.seen.append(Report(now, int(values['torque_accepted']),
                                    int(values['speed_accepted']), rejected,
                                    int(values['windows_published']),
                                    float(values['lag_s'])))

    def spin_until(self, condition, timeout=TIMEOUT):
        """Spin (for /diagnostics) until condition() is true; return whether it became so."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return condition()

    def wait_for_node(self, timeout=TIMEOUT):
        """Wait until the node subscribes to both inputs and its executor reports."""
        return self.spin_until(lambda: self.seen and all(
            p.get_subscription_count() > 0 for p in self.pubs.values()), timeout)

    def accepted(self, before_ns=None):
        """Return the last report (received before before_ns) of the node's accepted inputs."""
        seen = [s for s in self.seen if before_ns is None or s[0] < before_ns]
        return seen[-1] if seen else Report(0, 0, 0, 0, 0, 0.0)

    def run(self, seconds=None, count=None):
        t_start = time.monotonic()
        i = 0
        while not self.stop.is_set() and len(self.sent) < MAX_SENT and (
                seconds is None or time.monotonic() - t_start < seconds) and (
                count is None or i < count):
            due = t_start + i * 1e-3
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            stamp = time.time_ns()
            self.pubs['torque'].publish(serialize_message(_msg('torque', stamp, 89.5)))
            self.pubs['speed'].publish(serialize_message(_msg('speed', stamp + 1, 83.78)))
            self.sent.append((stamp, time.time_ns()))
            i += 1

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


@pytest.fixture(scope='module')
def warm_kernels():
    """
    Compile the twin's numba kernels in this process before a node process needs them.

    They are cache=True: compiled here, they are written to gear_twin's __pycache__ and the
    node process loads them from disk (milliseconds) instead of compiling them at its first
    input, which takes 10-30 s on a fresh clone (or after an edit of the core) under load.
    Same gear set, no basis, same block length and input values as the node below.
    """
    from gear_twin.twin.factory import make_core
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
    gearset = load_gearset(default_gearset_path())
    core = make_core(gearset, None, 0.10)
    n = int(round(gearset.model.internal_rate / OUTPUT_RATE))
    for _ in range(3):
        block = core.advance(np.full(n, 89.5), np.full(n, 83.78))
    assert np.isfinite(block.force_dynamic).all()


def start_node(tmp_path, domain, split_seconds=0.0):
    if not NODE.exists():
        pytest.skip(f'{NODE} is not installed')
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    # --executor single: with the node's default EventsExecutor (rclpy.experimental) the
    # process handled no message and ignored SIGTERM on this machine (reported to issue 5).
    # stale_timeout and max_lag far above any scheduling stall of a loaded machine: the node
    # must process every sample as the offline replay does (which has no wall-clock rules),
    # not hold a stream or skip input while it waits for the CPU.
    cmd = [str(NODE), '--executor', 'single', '--ros-args', '-r', f'__ns:={NS}',
           '-p', 'record:=true',
           '-p', f'record_dir:={tmp_path / "bag"}', '-p', 'input_qos:=reliable',
           '-p', f'input_qos_depth:={DEPTH}', '-p', f'output_rate:={OUTPUT_RATE}',
           '-p', 'diagnostics_period:=0.1', '-p', 'stale_timeout:=10.0',
           '-p', 'max_lag:=600.0', '-p', f'record_split_seconds:={split_seconds}']
    log = open(tmp_path / 'node.log', 'wb')
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)


def windows(directory):
    """{stamp ns: window matrix} of the /window messages of a bag."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray
    out = {}
    for _, _, data, _ in bag.read_messages(directory, topics={f'{NS}/window'}):
        d = deserialize_message(data, Float64MultiArray).data
        out[int(d[0]) * 1_000_000_000 + int(d[1])] = np.asarray(d[4:])
    return out


def torque_stamps(directory, report):
    out = []
    for topic, _, data, _ in bag.read_messages(directory, report, topics={f'{NS}/torque'}):
        block = bag.MessageBlock.from_payloads(topic, '', [0], [data])
        out.append(int(bag.cdr_header(block)[0][0]))
    return out


@pytest.mark.parametrize('sig, split', [(signal.SIGKILL, 0.0), (signal.SIGKILL, 1.0),
                                        (signal.SIGTERM, 0.0)],
                         ids=['sigkill', 'sigkill_split', 'sigterm'])
def test_node_recording_survives_kill_and_term(tmp_path, sig, split, warm_kernels):
    domain = DOMAIN + (0 if sig == signal.SIGKILL else 1) + (4 if split else 0)
    proc = start_node(tmp_path, domain, split)
    driver = Driver(domain)
    log = tmp_path / 'node.log'
    thread = threading.Thread(target=driver.run, daemon=True,
                              kwargs={'seconds': None} if sig == signal.SIGKILL else
                              {'count': 2000})      # a count, not 2 s: a loaded machine
    try:
        assert driver.wait_for_node(), log.read_text()
        if sig == signal.SIGKILL:
            # a first window computed: the kernels are loaded (or compiled) before the stream
            driver.run(count=50)
            assert driver.spin_until(lambda: driver.accepted().windows > 0, COMPILE_TIMEOUT), \
                (driver.seen[-1:], log.read_text())
        t_start = time.time_ns()
        thread.start()
        if sig == signal.SIGKILL:
            # Kill while messages are still arriving, once the node has reported (here, more
            # than 1.1 s ago) that it took over 1500 samples per input, and not before 2.5 s.
            def ready():
                now = time.time_ns()
                old = driver.accepted(now - 1_100_000_000)
                return now - t_start > 2.5e9 and min(old.torque, old.speed) > 1500
            assert driver.spin_until(ready), (driver.seen[-1:], len(driver.sent),
                                              log.read_text())
            assert thread.is_alive()    # still sending
            kill_ns = time.time_ns()
            proc.send_signal(sig)
            proc.wait(TIMEOUT)
            driver.stop.set()
            thread.join()
        else:
            # SIGTERM once the node reports it took every sample sent (all are then queued
            # for the bag) and the twin has caught up with them (a node that was held up,
            # e.g. compiling, advances 50 ms of input per callback): none may be lost.
            def received():
                rep = driver.accepted()
                return (not thread.is_alive() and min(rep.torque, rep.speed) >= len(driver.sent)
                        and rep.lag_s < 2.0 / OUTPUT_RATE)
            assert driver.spin_until(received, COMPILE_TIMEOUT), (
                driver.seen[-1:], len(driver.sent), log.read_text())
            proc.send_signal(sig)
            assert proc.wait(TIMEOUT) == 0, log.read_text()
    finally:
        driver.stop.set()
        if thread.is_alive():
            thread.join()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        driver.close()
    directory = tmp_path / 'bag'
    report = bag.ReadReport()
    got = set(torque_stamps(directory, report))
    sent = driver.sent
    assert len(sent) > 1500
    # stamps only increase: the node rejects none, so what it accepted is what it received
    assert driver.seen and driver.seen[-1].rejected == 0, driver.seen[-1:]
    if sig == signal.SIGKILL:
        # everything the node had received more than a second before the kill is on disk;
        # reliable in-order delivery with nothing dropped: that is the first n sent
        n = driver.accepted(kill_ns - 1_000_000_000).torque
        assert n > 1000
        old = [s for s, _ in sent[:n]]
        assert set(old) <= got
        assert got <= {s for s, _ in sent}
        assert not report.complete                  # no summary after a SIGKILL
        # the flush bound: gap-free up to the last recovered message, and that one was
        # received (its log time) at most flush_period (0.5 s) before the kill
        got_sorted = sorted(got)
        assert got_sorted == [s for s, _ in sent[:len(got_sorted)]]
        last_log = max(t for _, _, _, t in bag.read_messages(directory,
                                                             topics={f'{NS}/torque'}))
        lost_s = (kill_ns - last_log) * 1e-9
        load = os.getloadavg()[0]
        print(f'SIGKILL split={split}: last {lost_s:.3f} s lost (bound 0.5 s, load {load:.1f})')
        # The writer thread closes a chunk every 0.25 s; on an oversubscribed machine it waits
        # for a CPU (and the GIL) first: measured 0.88 s at load 20 on 2 cores.
        assert lost_s <= (0.5 if load < 2.0 * (os.cpu_count() or 1) else 1.5), (lost_s, load)
        files = sorted(directory.glob('*.mcap'))
        assert len(files) >= (3 if split else 1), files
        # plainly incomplete for rosbag2 readers: no metadata.yaml (never a stale one)
        assert not (directory / 'metadata.yaml').exists()
        with pytest.raises(Exception):
            with AnyReader([directory], default_typestore=get_typestore(Stores.ROS2_JAZZY)):
                pass
        from gear_twin.cli.bagtool import main as bag_main
        assert bag_main(['check', str(directory)]) == 1
        assert bag_main(['reindex', str(directory)]) == 0   # repaired: readers accept it
        assert bag_main(['check', str(directory)]) == 0
        from mcap.reader import make_reader
        stamps = set()
        for f in sorted(directory.glob('*.mcap')):
            with open(f, 'rb') as fh:
                for _, ch, m in make_reader(fh).iter_messages(topics=[f'{NS}/torque']):
                    block = bag.MessageBlock.from_payloads(ch.topic, '', [0], [m.data])
                    stamps.add(int(bag.cdr_header(block)[0][0]))
        assert stamps == got                        # mcap, independent of gear_twin.bag
    else:
        assert report.complete, report.describe()
        assert {s for s, _ in sent} == got          # nothing lost
        info = bag.read_metadata(directory)
        counts = {t['topic_metadata']['name']: t['message_count']
                  for t in info['topics_with_message_count']}
        assert counts[f'{NS}/torque'] == counts[f'{NS}/speed'] == len(sent)
        assert counts[f'{NS}/mesh_force'] == counts[f'{NS}/window'] > 100
        # replaying the node's own bag reproduces the windows the node published
        from gear_twin.bag import replay
        from gear_twin.model.params import load_gearset
        from gear_twin.model.resources import default_gearset_path
        summary = replay.replay_bag(directory, load_gearset(default_gearset_path()),
                                    out_dir=tmp_path / 'replayed', output_rate=OUTPUT_RATE)
        assert set(summary.topics.skipped) == {f'{NS}/mesh_force', f'{NS}/window',
                                               f'{NS}/resonance'}
        node_w, replay_w = windows(directory), windows(tmp_path / 'replayed')
        common = sorted(set(node_w) & set(replay_w))
        assert len(common) >= 0.95 * len(node_w) > 100
        np.testing.assert_allclose([node_w[k] for k in common], [replay_w[k] for k in common],
                                   rtol=1e-9, atol=1e-6)
    with AnyReader([directory], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        n = sum(1 for c, _, _ in r.messages() if c.topic == f'{NS}/torque')
    assert n == len(got)


def test_unwritable_bag_is_an_error_in_diagnostics_and_the_twin_runs(tmp_path):
    from gear_twin.ros.node import TwinNode
    blocker = tmp_path / 'file'
    blocker.write_text('x')
    ctx = Context()
    rclpy.init(context=ctx, domain_id=DOMAIN + 2)
    node = TwinNode(context=ctx, namespace=NS, parameter_overrides=[
        Parameter('record', value=True), Parameter('record_dir', value=str(blocker / 'bag')),
        Parameter('diagnostics_period', value=0.2), Parameter('output_rate', value=100.0)])
    helper = rclpy.create_node('helper', context=ctx)
    diags, forces = [], []
    helper.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    helper.create_subscription(WrenchStamped, f'{NS}/mesh_force', forces.append, RELIABLE)
    pubs = {k: helper.create_publisher(WrenchStamped if k == 'torque' else TwistStamped,
                                       f'{NS}/{k}', QoSProfile(depth=100)) for k in
            ('torque', 'speed')}
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(helper)
    try:
        t0 = time.time_ns()
        for i in range(600):
            stamp = t0 + i * 1_000_000
            pubs['torque'].publish(_msg('torque', stamp, 89.5))
            pubs['speed'].publish(_msg('speed', stamp, 83.78))
            ex.spin_once(timeout_sec=0.0)
        end = time.monotonic() + 5.0
        errors = []
        while time.monotonic() < end and not (errors and forces):
            ex.spin_once(timeout_sec=0.05)
            errors = [s for d in diags for s in d.status
                      if s.name.endswith('recording') and s.level == DiagnosticStatus.ERROR]
        assert errors, [s.message for d in diags for s in d.status]
        assert 'cannot write' in errors[-1].message
        assert len(forces) > 10 and all(np.isfinite(f.wrench.force.x) for f in forces)
    finally:
        ex.shutdown()
        node.destroy_node()
        helper.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_drain_records_and_computes_what_is_still_queued_at_shutdown(tmp_path):
    # What gear_twin_node does after SIGTERM: the context is already shut down, the messages
    # DDS delivered but nobody took are still taken, recorded and advanced (none lost).
    from gear_twin.ros.node import TwinNode
    ctx = Context()
    rclpy.init(context=ctx, domain_id=DOMAIN + 3)
    out = tmp_path / 'drained'
    node = TwinNode(context=ctx, namespace=NS, parameter_overrides=[
        Parameter('record', value=True), Parameter('record_dir', value=str(out)),
        Parameter('input_qos', value='reliable'), Parameter('input_qos_depth', value=1000),
        Parameter('max_future', value=0.0)])
    helper = rclpy.create_node('helper', context=ctx)
    pubs = {k: helper.create_publisher(WrenchStamped if k == 'torque' else TwistStamped,
                                       f'{NS}/{k}', RELIABLE) for k in ('torque', 'speed')}
    end = time.monotonic() + 10.0
    while time.monotonic() < end and min(p.get_subscription_count() for p in pubs.values()) < 1:
        time.sleep(0.01)
    n = 300
    t0 = (time.time_ns() // 1_000_000) * 1_000_000
    for i in range(n):            # nobody spins: everything stays queued in DDS
        pubs['torque'].publish(_msg('torque', t0 + i * 1_000_000, 89.5))
        pubs['speed'].publish(_msg('speed', t0 + i * 1_000_000, 83.78))
    time.sleep(0.3)
    rclpy.shutdown(context=ctx)
    try:
        assert node.drain() == 2 * n
        st = node.status()
        assert st['windows_published'] == n - 1      # every whole window was computed
    finally:
        node.destroy_node()
        helper.destroy_node()
    counts = {}
    for topic, _, _, _ in bag.read_messages(out):
        counts[topic] = counts.get(topic, 0) + 1
    assert counts[f'{NS}/torque'] == n and counts[f'{NS}/speed'] == n
    assert counts[f'{NS}/window'] == n - 1 and counts[f'{NS}/mesh_force'] == n - 1
