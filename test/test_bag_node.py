"""
Recording in a real gear_twin_node: SIGKILL, SIGTERM and an unwritable bag directory.

The node runs as its own process (the console script, record:=true, a unique ROS_DOMAIN_ID);
this test publishes stamped torque/speed at 1 kHz over reliable QoS and knows exactly what it
sent. The bag is read back with gear_twin.bag (recovering scan) and rosbags (independent).
"""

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
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
DOMAIN = 40 + os.getpid() % 50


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
    """Publish torque and speed at 1 kHz; remember every stamp sent and when."""

    def __init__(self, domain):
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('bag_driver', context=self.ctx)
        self.pubs = {k: self.node.create_publisher(WrenchStamped if k == 'torque' else
                                                   TwistStamped, f'{NS}/{k}', RELIABLE)
                     for k in ('torque', 'speed')}
        self.sent = []          # (stamp_ns, wall_ns) per torque message
        self.stop = threading.Event()

    def wait_for_node(self, timeout=60.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(p.get_subscription_count() > 0 for p in self.pubs.values()):
                return True
            time.sleep(0.05)
        return False

    def run(self, seconds=None):
        t_start = time.monotonic()
        i = 0
        while not self.stop.is_set() and (seconds is None or
                                          time.monotonic() - t_start < seconds):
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
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def start_node(tmp_path, domain):
    if not NODE.exists():
        pytest.skip(f'{NODE} is not installed')
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    # --executor single: with the node's default EventsExecutor (rclpy.experimental) the
    # process handled no message and ignored SIGTERM on this machine (reported to issue 5)
    cmd = [str(NODE), '--executor', 'single', '--ros-args', '-r', f'__ns:={NS}',
           '-p', 'record:=true',
           '-p', f'record_dir:={tmp_path / "bag"}', '-p', 'input_qos:=reliable',
           '-p', 'input_qos_depth:=10000', '-p', 'output_rate:=100.0']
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


@pytest.mark.parametrize('sig', [signal.SIGKILL, signal.SIGTERM])
def test_node_recording_survives_kill_and_term(tmp_path, sig):
    domain = DOMAIN + (0 if sig == signal.SIGKILL else 1)
    proc = start_node(tmp_path, domain)
    driver = Driver(domain)
    try:
        assert driver.wait_for_node(), (tmp_path / 'node.log').read_text()
        time.sleep(0.3)
        if sig == signal.SIGKILL:
            thread = threading.Thread(target=driver.run, daemon=True)
            thread.start()
            time.sleep(2.5)
            kill_ns = time.time_ns()
            proc.send_signal(sig)       # while messages are still arriving
            proc.wait(10)
            driver.stop.set()
            thread.join()
        else:
            driver.run(seconds=2.0)
            time.sleep(0.5)             # every message delivered and recorded
            proc.send_signal(sig)
            assert proc.wait(15) == 0, (tmp_path / 'node.log').read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        driver.close()
    directory = tmp_path / 'bag'
    report = bag.ReadReport()
    got = set(torque_stamps(directory, report))
    sent = driver.sent
    assert len(sent) > 1500
    if sig == signal.SIGKILL:
        # everything that arrived more than a second before the kill is on disk
        old = [s for s, wall in sent if wall < kill_ns - 1.0e9]
        assert len(old) > 1000
        assert set(old) <= got
        assert not report.complete                  # no summary after a SIGKILL
        bag.reindex(directory)                      # repaired: independent readers accept it
    else:
        assert report.complete, report.describe()
        assert {s for s, _ in sent} == got          # nothing lost
        info = bag.read_metadata(directory)
        counts = {t['topic_metadata']['name']: t['message_count']
                  for t in info['topics_with_message_count']}
        assert counts[f'{NS}/torque'] == counts[f'{NS}/speed'] == len(sent)
        assert counts[f'{NS}/mesh_force'] == counts[f'{NS}/window'] > 100
        # replaying the node's own bag reproduces the windows the node published
        from gear_twin import replay
        from gear_twin.params import load_gearset
        from gear_twin.resources import default_gearset_path
        summary = replay.replay_bag(directory, load_gearset(default_gearset_path()),
                                    out_dir=tmp_path / 'replayed', output_rate=100.0)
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
    from gear_twin.node import TwinNode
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
