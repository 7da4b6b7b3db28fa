"""
Launch-free tests of TwinNode: in-process nodes, a fresh Context and executor per test.

A test publisher drives torque and speed; outputs are compared with the twin core run offline on
the same inputs (resampled here by an explicit formula, independent of gear_twin.twin.inputs).
"""

import math
import os
from pathlib import Path
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from gear_twin.bag.messages import ArrayEncoder, decode_stamped_z, WrenchEncoder
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.ros.executor import TwinExecutor
from gear_twin.ros.node import TwinNode
from gear_twin.ros.parameters import PARAMETERS, StartupError
from gear_twin.twin.factory import make_core
from gear_twin.twin.windows import FLAGS, QUANTITIES, STATS, window_values
from geometry_msgs.msg import TwistStamped, WrenchStamped
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger
import yaml

DOMAIN = 173                      # this module's own ROS domain: no cross-talk with other tests
ROOT = Path(__file__).resolve().parents[1]
Q = {q: i for i, (q, _) in enumerate(QUANTITIES)}
NQ, NS = len(QUANTITIES), len(STATS)
MS = 1_000_000


@pytest.fixture(scope='module')
def gearset():
    gs = load_gearset(default_gearset_path())
    make_core(gs).advance(np.full(50, 80.0), np.full(50, 60.0))   # JIT-compile outside timeouts
    return gs


class Ros:
    """One Context + SingleThreadedExecutor, with helpers to spin until something happens."""

    def __init__(self, executor=SingleThreadedExecutor, domain=DOMAIN):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.executor = executor(context=self.context)
        self.nodes = []
        self.helper = self.add(rclpy.create_node('test_helper', context=self.context))

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def twin(self, namespace='', **params):
        overrides = [Parameter(k, value=v) for k, v in params.items()]
        return self.add(TwinNode(context=self.context, namespace=namespace,
                                 parameter_overrides=overrides))

    def spin_until(self, predicate, timeout=30.0):
        """Spin until predicate() is true (checked by a timer completing a future)."""
        future = Future()

        def check():
            if predicate() and not future.done():
                future.set_result(True)
        timer = self.helper.create_timer(0.005, check)
        try:
            self.executor.spin_until_future_complete(future, timeout_sec=timeout)
        finally:
            self.helper.destroy_timer(timer)
        return future.done()

    def spin_for(self, seconds):
        """Spin for a while whatever happens."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def call(self, srv_type, name, request, timeout=5.0):
        client = self.helper.create_client(srv_type, name)
        assert client.wait_for_service(timeout_sec=timeout)
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=timeout)
        self.helper.destroy_client(client)
        return future.result()

    def close(self):
        for n in self.nodes:
            n.destroy_node()
        self.executor.shutdown()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def ros():
    r = Ros()
    try:
        yield r
    finally:
        r.close()


RELIABLE = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE)


class Driver:
    """Publish (stamp, torque, speed) samples from a timer, per_tick samples per stream."""

    def __init__(self, ros, ns, stamps, torque, speed, per_tick=4, qos=RELIABLE,
                 frame='input_shaft'):
        node = ros.helper
        self.pt = node.create_publisher(WrenchStamped, f'{ns}/torque', qos)
        self.ps = node.create_publisher(TwistStamped, f'{ns}/speed', qos)
        self.samples = list(zip(stamps, torque, speed))
        self.k, self.per_tick, self.frame = 0, per_tick, frame
        self.timer = node.create_timer(0.002, self.tick)

    def tick(self):
        for _ in range(self.per_tick):
            if self.k >= len(self.samples):
                self.timer.cancel()
                return
            stamp, tq, sp = self.samples[self.k]
            self.pt.publish(wrench(stamp, tq, self.frame))
            self.ps.publish(twist(stamp, sp, self.frame))
            self.k += 1

    @property
    def done(self):
        return self.k >= len(self.samples)


def wrench(stamp, torque, frame='input_shaft'):
    m = WrenchStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
    m.header.frame_id = frame
    m.wrench.torque.z = float(torque)
    return m


def twist(stamp, speed, frame='input_shaft'):
    m = TwistStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
    m.header.frame_id = frame
    m.twist.angular.z = float(speed)
    return m


class Collector:
    """Collect the window and mesh_force outputs of one twin (and /diagnostics)."""

    def __init__(self, ros, ns):
        node = ros.helper
        self.windows, self.forces, self.diagnostics = [], [], []
        node.create_subscription(Float64MultiArray, f'{ns}/window', self.windows.append, 1000)
        node.create_subscription(WrenchStamped, f'{ns}/mesh_force', self.forces.append, 1000)
        node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 100)

    def matrix(self):
        """Return (stamps ns (W,), flags (W,), values (W, NQ, NS))."""
        d = np.array([m.data for m in self.windows])
        stamps = d[:, 0].astype(np.int64) * 1_000_000_000 + d[:, 1].astype(np.int64)
        return stamps, d[:, 3].astype(int), d[:, 4:].reshape(-1, NQ, NS)


def start_stamp():
    """Return a stamp just before now, on a whole millisecond (so the grid origin is exact)."""
    return (time.time_ns() // MS - 50) * MS


def rb1(gs):
    return 0.5 * gs.pinion.teeth * gs.pinion.module * math.cos(gs.pinion.pressure_angle)


def offline(gs, stamps, torque, speed, steps=50):
    """
    Resample linearly by the explicit formula and run the core window by window.

    The core starts in the static equilibrium of the first sample (the node's start rule).
    """
    j = np.arange(1, steps + 1) / steps
    tq = (torque[:-1, None] + (torque[1:] - torque[:-1])[:, None] * j).ravel()
    sp = (speed[:-1, None] + (speed[1:] - speed[:-1])[:, None] * j).ravel()
    core = make_core(gs)
    core.state.reset(torque=torque[0], speed=speed[0])
    vals = []
    for w in range(len(stamps) - 1):
        block = core.advance(tq[w * steps:(w + 1) * steps], sp[w * steps:(w + 1) * steps])
        vals.append(window_values(block, 1)[0])
    return np.array(vals)


# ---------------------------------------------------------------------------------------------

def test_cdr_encoders_match_rclpy_serialization():
    enc = WrenchEncoder('gear_mesh')
    m = WrenchStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = 1_797_000_000, 123_456_789
    m.header.frame_id = 'gear_mesh'
    m.wrench.force.x = 1671.25
    mine = enc.encode(1_797_000_000_123_456_789, 1671.25)
    # rclpy leaves alignment padding uninitialised: compare lengths and decoded messages.
    assert len(mine) == len(serialize_message(m))
    assert deserialize_message(mine, WrenchStamped) == m
    arr = ArrayEncoder()
    values = np.random.default_rng(0).normal(size=arr.length)
    ref = Float64MultiArray(data=values.tolist())
    ref.layout.dim = [MultiArrayDimension(label='quantity=' + ','.join(
        f'{q}[{u}]' for q, u in QUANTITIES), size=NQ, stride=NQ * NS),
        MultiArrayDimension(label='stat=' + ','.join(STATS), size=NS, stride=NS)]
    ref.layout.data_offset = 4
    mine = arr.encode(values)
    assert len(mine) == len(serialize_message(ref))
    back = deserialize_message(mine, Float64MultiArray)
    assert back.layout == ref.layout
    np.testing.assert_array_equal(np.array(back.data), values)
    for frame in ('', 'a', 'abc', 'abcd', 'shaft_1234567'):   # every alignment of the payload
        w = wrench(1_797_000_000_000_000_007, -12.5, frame)
        w.wrench.force.z = 3.0
        assert decode_stamped_z(serialize_message(w)) == (1_797_000_000_000_000_007,
                                                          frame.encode(), -12.5)
        t = twist(5, 83.75, frame)
        t.twist.linear.z = 1.0
        assert decode_stamped_z(serialize_message(t)) == (5, frame.encode(), 83.75)


@pytest.mark.parametrize('compute_block', [0.0, 0.005])
def test_outputs_equal_the_offline_core(ros, gearset, compute_block):
    n = 41
    rng = np.random.default_rng(3)
    t0 = start_stamp()
    stamps = t0 + MS * np.arange(n)
    torque = 85.0 + rng.uniform(-20.0, 20.0, n)        # piecewise linear after interpolation
    speed = 80.0 + 0.1 * np.arange(n) + rng.uniform(-1.0, 1.0, n)
    twin = ros.twin('t_eq', input_qos='reliable', compute_block=compute_block)
    out = Collector(ros, 't_eq')
    Driver(ros, 't_eq', stamps, torque, speed)
    assert ros.spin_until(lambda: len(out.windows) >= n - 1 and len(out.forces) >= n - 1)
    got_stamps, flags, got = out.matrix()
    ref = offline(gearset, stamps, torque, speed)
    np.testing.assert_array_equal(got_stamps, stamps[1:])
    np.testing.assert_array_equal(flags & (FLAGS['torque_stale'] | FLAGS['speed_stale']), 0)
    scale = np.maximum(np.abs(ref).max(axis=(0, 2)), 1e-30)[None, :, None]
    series = slice(0, Q['damage_pinion'])
    np.testing.assert_allclose(got[:, series] / scale[:, series],
                               ref[:, series] / scale[:, series], rtol=0, atol=1e-9)
    # Block scalars (damage, life) agree at the end (the node may advance several windows at once)
    np.testing.assert_allclose(got[-1, Q['damage_pinion']:], ref[-1, Q['damage_pinion']:],
                               rtol=1e-9, atol=1e-30)
    # Independent physics check: quasi-static force = T1 / r_b1 with r_b1 = r cos(alpha).
    np.testing.assert_allclose(got[:, Q['force_static'], 0], torque[1:] / rb1(gearset),
                               rtol=1e-12)
    np.testing.assert_allclose(got[:, Q['speed'], 0], speed[1:], rtol=1e-12)
    np.testing.assert_allclose(got[:, Q['mesh_frequency'], 0],
                               speed[1:] * gearset.pinion.teeth / (2 * math.pi), rtol=1e-12)
    fx = np.array([f.wrench.force.x for f in out.forces])
    np.testing.assert_allclose(fx, ref[:, Q['force_dynamic'], 0], rtol=1e-9)
    assert all(f.header.frame_id == 'gear_mesh' for f in out.forces)
    assert twin.status()['windows_published'] == n - 1


def test_parameter_file_and_command_line(ros, tmp_path, gearset):
    with open(ROOT / 'config' / 'twin_node.yaml') as f:
        shipped = yaml.safe_load(f)['/**']['ros__parameters']
    declared = {name: default for name, default, *_ in PARAMETERS}
    assert shipped == declared     # the shipped file lists every parameter with its default
    params = tmp_path / 'twin.yaml'
    params.write_text(yaml.safe_dump({'/pf/gear_twin': {'ros__parameters': {
        'output_rate': 500.0, 'stale_timeout': 0.25, 'input_qos': 'reliable'}}}))
    node = ros.add(TwinNode(context=ros.context, namespace='pf', cli_args=[
        '--ros-args', '--params-file', str(params), '-p', 'output_rate:=250']))
    assert node.get_parameter('stale_timeout').value == 0.25
    assert node.get_parameter('output_rate').value == 250.0      # -p wins over the file
    assert node.get_parameter('input_qos').value == 'reliable'
    d = node.describe_parameter('basis_file')
    assert d.read_only and 'gear_twin_precompute' in d.description
    assert node.describe_parameter('output_rate').floating_point_range[0].to_value == 1e5
    out = Collector(ros, 'pf')
    stamps = start_stamp() + MS * np.arange(21)
    Driver(ros, 'pf', stamps, np.full(21, 80.0), np.full(21, 50.0))
    assert ros.spin_until(lambda: len(out.windows) >= 5)
    s, _, v = out.matrix()
    assert out.windows[0].data[2] == pytest.approx(0.004, rel=1e-12)    # 250 Hz windows
    np.testing.assert_array_equal(np.diff(s), 4 * MS)


def test_live_parameter_changes(ros, tmp_path, gearset):
    node = ros.twin('lp', input_qos='reliable')
    ok = node.set_parameters([Parameter('output_rate', value=2000)])[0]      # an integer
    assert ok.successful and node.status()['output_rate_hz'] == 2000.0
    bad = node.set_parameters([Parameter('output_rate', value=3000.0)])[0]
    assert not bad.successful and 'does not divide' in bad.reason
    assert node.get_parameter('output_rate').value == 2000.0
    ro = node.set_parameters([Parameter('basis_file', value='x.npz')])[0]
    assert not ro.successful and 'read-only' in ro.reason
    rng = node.set_parameters([Parameter('stale_timeout', value=-1.0)])[0]
    assert not rng.successful
    assert node.set_parameters([Parameter('warning_band', value=0.1)])[0].successful
    assert not node.set_parameters([Parameter('warning_band', value=0.9)])[0].successful
    # Through the parameter service, as `ros2 param set` would do it.
    from rcl_interfaces.srv import SetParameters
    req = SetParameters.Request(parameters=[Parameter('max_lag', value=0.25).to_parameter_msg()])
    res = ros.call(SetParameters, '/lp/gear_twin/set_parameters', req)
    assert res.results[0].successful and node.get_parameter('max_lag').value == 0.25
    # Recording on and off live; the bag holds inputs and outputs as published.
    bag = tmp_path / 'bag'
    assert node.set_parameters([Parameter('record_dir', value=str(bag)),
                                Parameter('record', value=True)])[0].successful
    out = Collector(ros, 'lp')
    stamps = start_stamp() + MS * np.arange(11)
    drv = Driver(ros, 'lp', stamps, np.full(11, 70.0), np.full(11, 60.0))
    assert ros.spin_until(lambda: drv.done and len(out.windows) >= 20)
    assert node.set_parameters([Parameter('record', value=False)])[0].successful
    from gear_twin.bag import read_messages
    counts = {}
    first = {}
    for topic, type_name, data, t_ns in read_messages(bag):
        counts[topic] = counts.get(topic, 0) + 1
        first.setdefault(topic, data)
    assert counts['/lp/torque'] == 11 and counts['/lp/speed'] == 11
    assert counts['/lp/window'] == 20 and counts['/lp/mesh_force'] == 20
    w0 = deserialize_message(first['/lp/window'], Float64MultiArray)
    np.testing.assert_array_equal(np.array(w0.data), np.array(out.windows[0].data))


def test_every_bad_input_class_is_counted(ros, gearset):
    node = ros.twin('bad', input_qos='reliable', input_qos_depth=2000, input_frame_id='shaft',
                    stale_timeout=30.0, diagnostics_period=0.1)
    out = Collector(ros, 'bad')
    pub_t = ros.helper.create_publisher(WrenchStamped, 'bad/torque', RELIABLE)
    pub_s = ros.helper.create_publisher(TwistStamped, 'bad/speed', RELIABLE)
    r = gearset.rating
    t0 = start_stamp()
    future_stamp = time.time_ns() + 100 * 10**9
    torque_seq = [(t0 + k * MS, 80.0, 'shaft') for k in range(10)] + [
        (t0 + 10 * MS, math.nan, 'shaft'),                         # non_finite
        (t0 + 10 * MS, 1.01 * r.max_torque_factor * r.torque, 'shaft'),   # torque_limit
        (t0 + 9 * MS, 80.0, 'shaft'),                              # stamp_duplicate
        (t0 + 5 * MS, 80.0, 'shaft'),                              # stamp_out_of_order
        (t0 - 10 * 10**9, 80.0, 'shaft'),                          # stamp_backwards
        (future_stamp, 80.0, 'shaft'),                             # stamp_future
        (t0 + 10 * MS, 80.0, 'world'),                             # wrong_frame
    ] + [(t0 + k * MS, -80.0, 'shaft') for k in range(10, 31)]     # coast flank: valid
    speed_seq = [(t0 + k * MS, 70.0, 'shaft') for k in range(10)] + [
        (t0 + 10 * MS, math.inf, 'shaft'),                         # non_finite
        (t0 + 10 * MS, -5.0, 'shaft'),                             # reverse_speed
        (t0 + 10 * MS, 1.01 * r.max_speed_factor * r.speed, 'shaft'),     # speed_limit
        (t0 + 10 * MS, 0.0, 'shaft'),                              # standstill: valid
    ] + [(t0 + k * MS, 0.0, 'shaft') for k in range(11, 31)]
    for stamp, v, frame in torque_seq:
        pub_t.publish(wrench(stamp, v, frame))
    for stamp, v, frame in speed_seq:
        pub_s.publish(twist(stamp, v, frame))
    # A burst: 250 valid messages at once, and a JointState-mode twin fed a message without
    # its joint.
    for k in range(250):
        pub_t.publish(wrench(t0 + 31 * MS + k * 1000, 80.0, 'shaft'))
    js_node = ros.twin('js', input_mode='joint_state', input_qos='reliable')
    pub_j = ros.helper.create_publisher(JointState, 'js/joint_states', RELIABLE)
    js = JointState(name=['other'], velocity=[1.0], effort=[2.0])
    js.header.stamp.sec, js.header.stamp.nanosec = divmod(t0, 10**9)
    ros.spin_until(lambda: pub_j.get_subscription_count() > 0, 5.0)
    pub_j.publish(js)
    expected = {'torque': {'non_finite': 1, 'torque_limit': 1, 'stamp_duplicate': 1,
                           'stamp_out_of_order': 1, 'stamp_backwards': 1, 'stamp_future': 1,
                           'wrong_frame': 1},
                'speed': {'non_finite': 1, 'reverse_speed': 1, 'speed_limit': 1}}
    assert ros.spin_until(lambda: node.status()['rejected'] == expected
                          and node.status()['accepted']['torque'] == 281
                          and len(out.windows) >= 30
                          and js_node.status()['rejected']['speed'] == {'missing_field': 1})
    st = node.status()
    assert st['accepted']['speed'] == 31
    assert st['events']['burst'] == 1
    assert js_node.status()['rejected']['torque'] == {'missing_field': 1}
    _, flags, v = out.matrix()
    assert np.isfinite(v).all()                                   # never a NaN on a topic
    np.testing.assert_allclose(v[10:30, Q['speed'], 0], 0.0, atol=0)   # standstill accepted
    assert (v[10:30, Q['mesh_frequency'], 1] == 0.0).all()
    np.testing.assert_allclose(v[-1, Q['force_static'], 0], -80.0 / rb1(gearset), rtol=1e-12)

    def diag_has_counts():
        for msg in out.diagnostics:
            for s in msg.status:
                kv = {k.key: k.value for k in s.values}
                if s.name == '/bad/gear_twin: inputs' and kv.get('rejected_non_finite') == '2':
                    return kv
        return None
    assert ros.spin_until(lambda: diag_has_counts() is not None, 5.0)
    kv = diag_has_counts()
    assert kv['rejected_stamp_backwards'] == '1' and kv['rejected_reverse_speed'] == '1'
    assert kv['event_burst'] == '1'


def test_stale_input_is_flagged_and_held(ros, gearset):
    node = ros.twin('st', input_qos='reliable', stale_timeout=0.15, diagnostics_period=0.1)
    out = Collector(ros, 'st')
    pub_t = ros.helper.create_publisher(WrenchStamped, 'st/torque', RELIABLE)
    pub_s = ros.helper.create_publisher(TwistStamped, 'st/speed', RELIABLE)
    t0 = start_stamp()
    for k in range(11):
        pub_t.publish(wrench(t0 + k * MS, 60.0))
        pub_s.publish(twist(t0 + k * MS, 42.0))
    assert ros.spin_until(lambda: len(out.windows) >= 10)
    start = time.monotonic()
    state = {'k': 11}

    def torque_only():          # torque keeps coming in real time, speed has stopped
        k_now = 11 + int((time.monotonic() - start) * 1000)
        while state['k'] <= k_now:
            pub_t.publish(wrench(t0 + state['k'] * MS, 60.0))
            state['k'] += 1
    timer = ros.helper.create_timer(0.005, torque_only)
    stale_bit = FLAGS['speed_stale']
    assert ros.spin_until(lambda: any(int(m.data[3]) & stale_bit for m in out.windows), 5.0)
    timer.cancel()
    _, flags, v = out.matrix()
    assert not (flags[:10] & stale_bit).any()
    stale = (flags & stale_bit) != 0
    np.testing.assert_array_equal(v[stale, Q['speed'], 0], 42.0)      # held at the last value
    assert node.status()['stale'] == {'torque': False, 'speed': True}

    def warned():
        return any(s.name == '/st/gear_twin: inputs' and s.level == b'\x01'
                   and 'stale: speed' in s.message for m in out.diagnostics for s in m.status)
    assert ros.spin_until(warned, 5.0)


def test_lag_beyond_max_lag_skips_with_a_count(ros, gearset):
    node = ros.twin('lag', input_qos='reliable', input_qos_depth=2000, max_lag=0.1,
                    stale_timeout=30.0)
    out = Collector(ros, 'lag')
    pub_t = ros.helper.create_publisher(WrenchStamped, 'lag/torque', RELIABLE)
    pub_s = ros.helper.create_publisher(TwistStamped, 'lag/speed', RELIABLE)
    t0 = start_stamp() - 1000 * MS
    for k in range(1001):
        pub_t.publish(wrench(t0 + k * MS, 75.0))
    pub_s.publish(twist(t0, 50.0))
    assert ros.spin_until(lambda: node.status()['accepted']['torque'] == 1001)
    pub_s.publish(twist(t0 + 1000 * MS, 50.0))       # now 1 s of input is due at once
    assert ros.spin_until(lambda: len(out.windows) >= 1)
    st = node.status()
    assert st['events']['skip'] == 1
    assert st['skipped_s'] == pytest.approx(0.999, abs=1e-9)
    s, flags, _ = out.matrix()
    assert len(out.windows) == 1 and s[0] == t0 + 1000 * MS
    assert flags[0] & FLAGS['skipped_before']


def test_reset_service(ros, gearset):
    node = ros.twin('rs', input_qos='reliable')
    out = Collector(ros, 'rs')
    t0 = start_stamp() - 60 * MS
    stamps = t0 + MS * np.arange(61)
    torque = np.linspace(60.0, 90.0, 61)
    speed = np.full(61, 70.0)
    drv = Driver(ros, 'rs', stamps[:31], torque[:31], speed[:31])
    assert ros.spin_until(lambda: drv.done and len(out.windows) >= 30)
    res = ros.call(Trigger, '/rs/reset', Trigger.Request())
    assert res.success and 'reset' in res.message
    assert node.status()['twin_time_s'] == 0.0
    # After the reset the twin starts afresh at the next stamps: equal to a fresh offline core.
    drv = Driver(ros, 'rs', stamps[31:], torque[31:], speed[31:])
    assert ros.spin_until(lambda: drv.done and len(out.windows) >= 59)
    s, _, v = out.matrix()
    np.testing.assert_array_equal(s[30:], stamps[32:])
    ref = offline(gearset, stamps[31:], torque[31:], speed[31:])
    np.testing.assert_allclose(v[30:, Q['force_dynamic']], ref[:, Q['force_dynamic']],
                               rtol=1e-9, atol=1e-6)
    res = ros.call(Trigger, '/rs/get_status', Trigger.Request())
    assert res.success and '"windows_published": 59' in res.message


@pytest.fixture(params=['single', 'twin'])
def any_ros(request):
    r = Ros(TwinExecutor if request.param == 'twin' else SingleThreadedExecutor)
    try:
        yield r
    finally:
        r.close()


def test_several_twins_in_one_process(any_ros, gearset):
    ros = any_ros
    twins = {ns: ros.twin(ns, input_qos='reliable') for ns in ('rig_a', 'rig_b', 'rig_c')}
    outs = {ns: Collector(ros, ns) for ns in twins}
    stamps = start_stamp() + MS * np.arange(21)
    loads = {'rig_a': 40.0, 'rig_b': 80.0, 'rig_c': 120.0}
    for ns, t in loads.items():
        Driver(ros, ns, stamps, np.full(21, t), np.full(21, 60.0 + t / 10))
    assert ros.spin_until(lambda: all(len(o.windows) >= 20 for o in outs.values()))
    for ns, o in outs.items():
        _, _, v = o.matrix()
        assert len(o.windows) == 20
        np.testing.assert_allclose(v[:, Q['force_static'], 0], loads[ns] / rb1(gearset),
                                   rtol=1e-12)
        np.testing.assert_allclose(v[:, Q['speed'], 0], 60.0 + loads[ns] / 10, rtol=1e-12)
        assert twins[ns].get_fully_qualified_name() == f'/{ns}/gear_twin'
    # Services and parameter services still answer (TwinExecutor: through its general path).
    res = ros.call(Trigger, '/rig_b/get_status', Trigger.Request())
    assert res.success and '"windows_published": 20' in res.message
    ok = twins['rig_c'].set_parameters([Parameter('output_rate', value=500.0)])[0]
    assert ok.successful


def test_joint_state_mode(ros, gearset):
    node = ros.twin('jm', input_mode='joint_state', joint_name='input_shaft',
                    input_qos='reliable')
    out = Collector(ros, 'jm')
    pub = ros.helper.create_publisher(JointState, 'jm/joint_states', RELIABLE)
    t0 = start_stamp()
    state = {'k': 0}

    def tick():
        for _ in range(4):
            if state['k'] > 20:
                return
            m = JointState(name=['wheel', 'input_shaft'], position=[0.0, 0.0],
                           velocity=[1.0, 55.0], effort=[9.0, 95.0])
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(t0 + state['k'] * MS, 10**9)
            pub.publish(m)
            state['k'] += 1
    ros.helper.create_timer(0.002, tick)
    assert ros.spin_until(lambda: len(out.windows) >= 20)
    _, _, v = out.matrix()
    np.testing.assert_allclose(v[:, Q['torque'], 0], 95.0, rtol=1e-12)
    np.testing.assert_allclose(v[:, Q['force_static'], 0], 95.0 / rb1(gearset), rtol=1e-12)
    np.testing.assert_allclose(v[:, Q['speed'], 0], 55.0, rtol=1e-12)
    assert node.status()['rejected'] == {'torque': {}, 'speed': {}}


def test_startup_errors_name_the_parameter_or_file(ros, tmp_path):
    def start(**params):
        with pytest.raises(StartupError) as info:
            ros.twin('bad_start', **params)
        return str(info.value)

    missing = tmp_path / 'missing.npz'
    msg = start(basis_file=str(missing))
    assert str(missing) in msg and 'gear_twin_precompute' in msg
    corrupt = tmp_path / 'corrupt.npz'
    corrupt.write_bytes(b'PK\x03\x04 this is not a zip archive')
    msg = start(basis_file=str(corrupt))
    assert str(corrupt) in msg and 'gear_twin_precompute' in msg
    bad_gear = tmp_path / 'gear.yaml'
    bad_gear.write_text(Path(default_gearset_path()).read_text().replace('teeth: 38',
                                                                         'teeth: 3'))
    msg = start(gearset_config=str(bad_gear))
    assert 'gearset_config' in msg and 'pinion.teeth' in msg and str(bad_gear) in msg
    assert 'output_rate' in start(output_rate=-5.0)
    assert 'interpolation' in start(interpolation='cubic')
    assert 'output_rate' in start(output_rate=3000.0)
    assert 'stale_timeout' in start(stale_timeout='soon')
    assert 'stale_timeout' in start(stale_timeout=5000)
    # The console script exits with status 2 and one line naming the file and the fix.
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
    proc = subprocess.run(
        [sys.executable, '-m', 'gear_twin.cli.node', '--ros-args', '-p',
         f'basis_file:={missing}'], capture_output=True, text=True, timeout=60, env=env,
        cwd=ROOT)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and 'gear_twin_precompute' in lines[0] and str(missing) in lines[0]


def test_rerun_recording_matches_the_published_force(ros, tmp_path, gearset):
    from rerun.chunk import RrdReader
    n = 21
    t0 = start_stamp()
    stamps = t0 + MS * np.arange(n)
    torque = 85.0 + 10.0 * np.sin(np.arange(n))
    speed = np.full(n, 80.0)
    rrd = tmp_path / 'twin.rrd'
    twin = ros.twin('t_rr', input_qos='reliable', rerun_path=str(rrd), rerun_mesh_hz=0.0)
    out = Collector(ros, 't_rr')
    Driver(ros, 't_rr', stamps, torque, speed)
    assert ros.spin_until(lambda: len(out.forces) >= n - 1)
    assert twin.status()['viewer_error'] == ''
    twin.destroy_node()                       # closes (flushes) the recording
    ros.nodes.remove(twin)
    t, v = [], []
    for chunk in RrdReader(str(rrd)).stream():
        if chunk.is_static or chunk.entity_path.lstrip('/') != 'series/force/dynamic':
            continue
        batch = chunk.to_record_batch()
        t.append(batch.column('stamp').cast('int64').to_numpy())
        v.append(batch.column('Scalars:scalars').flatten().to_numpy())
    t, v = np.concatenate(t), np.concatenate(v) * 1e3     # the recording shows kN
    order = np.argsort(t, kind='stable')
    t, v = t[order], v[order]
    # Every internal sample (50 kHz, 20 us apart) on the message-stamp timeline ...
    assert t.size == 50 * (n - 1)
    np.testing.assert_array_equal(np.diff(t), 20_000)
    # ... and the sample at each window's end stamp is the published force of that window.
    pub_t = np.array([f.header.stamp.sec * 1_000_000_000 + f.header.stamp.nanosec
                      for f in out.forces])
    pub_f = np.array([f.wrench.force.x for f in out.forces])
    np.testing.assert_array_equal(pub_t, stamps[1:])
    i = np.searchsorted(t, pub_t)
    np.testing.assert_array_equal(t[i], pub_t)
    np.testing.assert_allclose(v[i], pub_f, rtol=1e-12, atol=0.0)
    # An independent level check: the mean dynamic force is near T1 / r_b1 (within 10 %).
    assert abs(v.mean() / (torque.mean() / rb1(gearset)) - 1.0) < 0.1


def test_resonance_topic_reports_the_mesh_mode_and_clears(ros, gearset):
    from diagnostic_msgs.msg import DiagnosticStatus
    from gear_twin.model.resonance import mesh_mode_frequency
    from rclpy.qos import DurabilityPolicy
    # Independent reference: the mesh mode f_m = sqrt(c / m_e) / 2 pi with c the mean mesh
    # stiffness of the configured model (the paper set's default ltca: the mean LTCA tangent
    # stiffness at the rated load, straight from tooth_contact; ISO's c_gamma is the square
    # wave's); harmonic 1 of the mesh frequency z1 n / 2 pi meets it at n = 2 pi f_m / z1 (rad/s).
    # Run 2 % below it.
    from gear_twin.model import tooth_contact
    assert gearset.model.stiffness_model == 'ltca'
    f_m = mesh_mode_frequency(gearset, tooth_contact.equivalent_curve(gearset).mean)
    w_res = 2.0 * math.pi * f_m / gearset.pinion.teeth
    n = 81
    t0 = start_stamp()
    stamps = t0 + MS * np.arange(n)
    speed = np.where(np.arange(n) < 40, 0.98 * w_res, 0.5 * w_res)
    got = []
    latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    sub = ros.helper.create_subscription(DiagnosticArray, 't_res/resonance', got.append, latched)
    ros.twin('t_res', input_qos='reliable', max_future=0.0)
    out = Collector(ros, 't_res')
    # The topic keeps one message (transient_local, depth 1): drive only once the subscription
    # has matched the twin's publisher, or a loaded machine can deliver just the last one.
    assert ros.spin_until(lambda: sub.get_publisher_count() >= 1)
    # Volatile inputs published before the twin's subscriptions match are lost: start the
    # driver only once both of its publishers are matched (else fewer than n - 1 windows).
    drv = Driver(ros, 't_res', stamps, np.full(n, 85.0), speed)
    drv.timer.cancel()
    assert ros.spin_until(lambda: drv.pt.get_subscription_count() >= 1
                          and drv.ps.get_subscription_count() >= 1)
    drv.timer.reset()
    assert ros.spin_until(lambda: len(out.windows) >= n - 1 and len(got) >= 2)
    warn = [m for m in got if m.status and m.status[0].level == DiagnosticStatus.WARN]
    assert warn, [m.status[0].message for m in got if m.status]
    texts = [s.message for s in warn[0].status]
    mesh = [t for t in texts if 'mesh mode' in t and '1 x mesh frequency' in t]
    assert len(mesh) == 1, texts
    # '1 x mesh frequency = F Hz is -2.0 % from mesh mode (f_m Hz) at N rpm'
    f_z = 0.98 * w_res * gearset.pinion.teeth / (2.0 * math.pi)
    assert f'= {f_z:.1f} Hz' in mesh[0] and '-2.0 %' in mesh[0] and f'({f_m:.1f} Hz)' in mesh[0]
    assert f'at {0.98 * w_res * 30.0 / math.pi:.0f} rpm' in mesh[0]
    assert warn[0].status[0].hardware_id == gearset.name
    # At half the speed no harmonic 1..4 is within 10 % of the mesh mode (2 x 0.5 = 1.0 is!):
    # the cleared message follows, or harmonic 2 replaces harmonic 1.
    last = got[-1].status
    assert all('1 x mesh frequency' not in s.message for s in last)
    assert any('2 x mesh frequency' in s.message for s in last) or \
        last[0].level == DiagnosticStatus.OK


def test_basis_of_another_gear_set_is_refused_at_startup(ros, tmp_path):
    from gear_twin.fe.basis import save_basis
    from test_basis import _synthetic
    other_yaml = tmp_path / 'other.yaml'
    text = Path(default_gearset_path()).read_text().replace('n_modes: 20', 'n_modes: 3')
    other_yaml.write_text(text.replace('teeth: 38', 'teeth: 37'))
    own_yaml = tmp_path / 'own.yaml'
    own_yaml.write_text(text)
    other = load_gearset(str(other_yaml))
    path = tmp_path / 'other_basis.npz'
    save_basis(str(path), _synthetic(other))
    with pytest.raises(StartupError) as info:
        ros.twin('bad_basis', basis_file=str(path), gearset_config=str(own_yaml))
    msg = str(info.value)
    assert str(path) in msg and 'gear_twin_precompute' in msg and 'hash' in msg
    # The same file is accepted with the gear set it was built for.
    twin = ros.twin('good_basis', basis_file=str(path), gearset_config=str(other_yaml))
    assert twin.status()['basis_file'] == str(path)


def test_console_script_runs_several_twins_in_one_process(ros, gearset):
    import signal
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
    proc = subprocess.Popen(
        [sys.executable, '-m', 'gear_twin.cli.node', '--namespaces', '/m_a,/m_b', '--threads', '2',
         '--ros-args', '-p', 'input_qos:=reliable', '-p', 'max_future:=0.0', '--log-level',
         'warn'], env=env, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        outs = {ns: Collector(ros, ns) for ns in ('m_a', 'm_b')}
        n = 41
        t0 = start_stamp()
        stamps = t0 + MS * np.arange(n)
        drivers = []
        for ns, tq in (('m_a', 60.0), ('m_b', 120.0)):
            d = Driver(ros, ns, stamps, np.full(n, tq), np.full(n, 70.0))
            d.timer.cancel()
            drivers.append(d)
        # Start driving once both twins subscribed (startup loads the kernels).
        assert ros.spin_until(lambda: all(d.pt.get_subscription_count() and
                                          d.ps.get_subscription_count() for d in drivers),
                              timeout=60.0)
        for d in drivers:
            d.timer.reset()
        assert ros.spin_until(lambda: all(len(o.windows) >= n - 1 for o in outs.values()),
                              timeout=30.0)
        for ns, tq in (('m_a', 60.0), ('m_b', 120.0)):
            _, _, v = outs[ns].matrix()
            np.testing.assert_allclose(v[:, Q['torque'], 0], tq, rtol=1e-12)
            np.testing.assert_allclose(v[:, Q['force_static'], 0], tq / rb1(gearset),
                                       rtol=1e-12)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_console_script_help_and_bad_options():
    run = [sys.executable, '-m', 'gear_twin.cli.node']
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
    h = subprocess.run(run + ['--help'], capture_output=True, text=True, timeout=60, env=env,
                       cwd=ROOT)
    assert h.returncode == 0 and '--namespaces' in h.stdout and '--ros-args' in h.stdout
    bad = subprocess.run(run + ['--executor', 'fast'], capture_output=True, text=True,
                         timeout=60, env=env, cwd=ROOT)
    assert bad.returncode == 2 and 'executor' in bad.stderr
