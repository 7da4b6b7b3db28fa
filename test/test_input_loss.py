"""
Input loss and the start transient of the live twin and the replay.

Holes in the stamps counted and flagged, long gaps restart the twin in equilibrium, and the
first window of a constant load is exact (K = 1).

The expectations are computed here from the dropped indices and from closed forms (the static
mesh force T / r_b1, the eq. 20 roots), not from gear_twin.twin.inputs' own bookkeeping.
"""

import dataclasses
import math
import time

from diagnostic_msgs.msg import DiagnosticArray
from gear_twin.model.dynamics import build_model, characteristic_roots
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.model.settling import decay_rate, settling_steps, settling_time, SETTLING_TOLERANCE
from gear_twin.ros.node import TwinNode
from gear_twin.twin.inputs import InputConfig, InputSync, limits_from_gearset
from gear_twin.twin.twin import Twin
from gear_twin.twin.windows import FLAGS, QUANTITIES, STATS
from geometry_msgs.msg import TwistStamped, WrenchStamped
import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
from test_node import Ros, twist, wrench
import yaml

DOMAIN = 177
MS = 1_000_000
Q = {q: i for i, (q, _) in enumerate(QUANTITIES)}
NQ, NS = len(QUANTITIES), len(STATS)
HOLE, SETTLING = FLAGS['hole_interpolated'], FLAGS['settling']


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


@pytest.fixture(scope='module')
def constant_gearset(tmp_path_factory):
    """Return the built-in gear set with the paper's constant mesh stiffness c0 (eq. 18)."""
    data = yaml.safe_load(default_gearset_path().read_text())
    data['model']['stiffness_model'] = 'constant'
    path = tmp_path_factory.mktemp('gs') / 'constant.yaml'
    path.write_text(yaml.safe_dump(data))
    return path, load_gearset(path)


def rb1(gs):
    return 0.5 * gs.pinion.teeth * gs.pinion.module * math.cos(gs.pinion.pressure_angle)


def sync_for(gs, **kw):
    kw.setdefault('stale_timeout', 3600.0)
    kw.setdefault('max_gap', 0.5)
    return InputSync(InputConfig(rate=gs.model.internal_rate, max_future=0.0, **kw),
                     *limits_from_gearset(gs))


# --- InputSync: holes from the stamps --------------------------------------------------------

def test_dropped_samples_are_counted_and_their_windows_flagged(gearset):
    rng = np.random.default_rng(11)
    n = 3000
    keep = np.ones(n, bool)
    dropped = rng.choice(np.arange(20, n - 1), 60, replace=False)
    keep[dropped] = False
    keep[1500:1507] = False                         # a burst loss of 7 consecutive samples
    stamps = np.arange(n) * MS
    sync = sync_for(gearset)
    for k in np.flatnonzero(keep):
        sync.push_torque(int(stamps[k]), 80.0, 0.0)
        sync.push_speed(int(stamps[k]), 60.0, 0.0)
    missing = int((~keep).sum())
    assert sync.torque.lost_estimated == missing and sync.speed.lost_estimated == missing
    assert sync.torque.period_ns == MS
    # Every 1 ms window whose interval touches a hole is reported, no other.
    win = int(round(gearset.model.internal_rate / 1000.0))
    got = []
    while sync.available(0.0) >= win:
        res = sync.take(win, 0.0)
        a = sync.stamp_of(res.n0)
        got.append(any(h0 < res.stamp_end and h1 > a for h0, h1 in res.holes))
    kept = np.flatnonzero(keep)
    expected = []
    for w in range(len(got)):
        a, b = w * MS, (w + 1) * MS          # the window (a, b]: its inputs lie in a hole
        prev = kept[kept * MS <= a].max()    # when the samples around it are not adjacent
        nxt = kept[kept * MS >= b].min()
        expected.append(bool(nxt - prev > 1))
    assert got == expected and sum(got) > 60


def test_a_long_gap_restarts_after_it_without_interpolating(gearset):
    sync = sync_for(gearset, max_gap=0.2)
    for k in list(range(100)) + list(range(1100, 1200)):     # 1 s without any sample
        sync.push_torque(k * MS, 80.0 + (k >= 1100) * 20.0, 0.0)
        sync.push_speed(k * MS, 60.0, 0.0)
    assert sync.torque.events['gap'] == 1 and sync.torque.lost_estimated == 0
    steps = []
    while sync.available(0.0):
        if sync.restart_pending:
            steps.append(('restart', sync.n_done, sync.values_at(sync.n_done)))
            sync.restarted()
        res = sync.take(sync.available(0.0), 0.0)
        steps.append(('take', res.n0, res.torque.min(), res.torque.max()))
    rate = gearset.model.internal_rate
    assert steps[0] == ('restart', 0, (80.0, 60.0))
    assert steps[1][0] == 'take' and steps[1][3] == 80.0           # up to the gap, no ramp
    assert steps[2] == ('restart', int(1.1 * rate), (100.0, 60.0))
    assert steps[3][2] == 100.0 and sync.events['gap_restart'] == 1
    assert sync.gap_steps == int(1.1 * rate) - int(0.099 * rate)


def test_a_time_reset_asks_for_a_restart_in_equilibrium(gearset):
    sync = sync_for(gearset, stale_timeout=0.1, backward_jump=1.0)
    for k in range(20):
        sync.push_torque(10_000 * MS + k * MS, 80.0, 0.0)
        sync.push_speed(10_000 * MS + k * MS, 60.0, 0.0)
    sync.take(sync.available(0.0), 0.0)
    sync.restarted()
    assert not sync.restart_pending
    for k in range(20):                       # the rig's clock restarted at 0
        sync.push_torque(k * MS, 90.0, 0.5)
        sync.push_speed(k * MS, 60.0, 0.5)
    assert sync.maybe_resync(0.7) and sync.restart_pending
    sync.push_torque(20 * MS, 90.0, 0.7)
    sync.push_speed(20 * MS, 60.0, 0.7)
    sync.push_torque(21 * MS, 90.0, 0.7)
    sync.push_speed(21 * MS, 60.0, 0.7)
    assert sync.available(0.7) > 0 and sync.values_at(sync.n_done) == (90.0, 60.0)


# --- the settling stretch ----------------------------------------------------------------------

def test_settling_rate_is_the_real_part_of_the_eq20_roots(gearset):
    model = build_model(gearset)
    roots = characteristic_roots(model)
    sigma = -max(r.real for r in roots if abs(r) > 1e-6)
    assert decay_rate(model) == pytest.approx(sigma, rel=1e-9)
    assert settling_time(model) == pytest.approx(math.log(1 / SETTLING_TOLERANCE) / sigma)


def test_start_transient_is_below_the_tolerance_after_the_settling_time(gearset):
    """Twin from equilibrium vs a twin that ran 0.3 s before (periodic steady state)."""
    twin = Twin(gearset)
    rate = twin.rate
    n_settle = settling_steps(twin)
    tq, sp = gearset.rating.torque, gearset.rating.speed
    pre = int(0.3 * rate)
    # The long run reaches phase 0 at its sample `pre` exactly: start it at the phase that
    # gets there (dphi/dt = z1 omega / 2 pi), so both runs see the same stiffness sequence.
    dphi = gearset.pinion.teeth * sp / (2 * math.pi) / rate
    ref = Twin(gearset)
    ref.reset(torque=tq, phase=(-pre * dphi) % 1.0)
    ref.advance(np.full(pre, tq), np.full(pre, sp))
    twin.reset(torque=tq, phase=ref.state.mesh_phase)
    n = 3 * n_settle
    a = twin.advance(np.full(n, tq), np.full(n, sp))
    b = ref.advance(np.full(n, tq), np.full(n, sp))
    diff = np.abs(a.force_dynamic - b.force_dynamic)
    assert diff[:n_settle // 4].max() > 1.0                # there is a start transient
    assert diff[n_settle:].max() < SETTLING_TOLERANCE * diff[:n_settle // 4].max()


# --- the node ---------------------------------------------------------------------------------

@pytest.fixture
def ros():
    r = Ros(domain=DOMAIN)            # test_node's helper, on this module's own domain
    try:
        yield r
    finally:
        r.close()


class Outputs:
    def __init__(self, ros, ns):
        self.windows, self.diagnostics = [], []
        ros.helper.create_subscription(Float64MultiArray, f'{ns}/window', self.windows.append,
                                       QoSProfile(depth=10000))
        ros.helper.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append,
                                       100)

    def matrix(self):
        d = np.array([m.data for m in self.windows])
        stamps = d[:, 0].astype(np.int64) * 1_000_000_000 + d[:, 1].astype(np.int64)
        return stamps, d[:, 3].astype(int), d[:, 4:].reshape(-1, NQ, NS)

    def statuses(self, ns):
        return [s for m in self.diagnostics for s in m.status
                if s.name == f'/{ns}/gear_twin: inputs']

    def inputs_status(self, ns):
        found = [s for m in self.diagnostics for s in m.status
                 if s.name == f'/{ns}/gear_twin: inputs']
        return found[-1] if found else None


RELIABLE = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)


def start_stamp():
    return (time.time_ns() // MS - 3000) * MS


def publish(ros, ns, ks, t0, torque=80.0, speed=60.0, qos=RELIABLE):
    pt = ros.helper.create_publisher(WrenchStamped, f'{ns}/torque', qos)
    ps = ros.helper.create_publisher(TwistStamped, f'{ns}/speed', qos)
    twins = [n for n in ros.nodes if isinstance(n, TwinNode)]
    assert ros.spin_until(lambda: pt.get_subscription_count() and ps.get_subscription_count()
                          and all(n._pub_window.get_subscription_count() for n in twins), 10.0)
    for k in ks:
        pt.publish(wrench(t0 + int(k) * MS, torque))
        ps.publish(twist(t0 + int(k) * MS, speed))
    return pt, ps


def test_node_counts_dropped_samples_flags_their_windows_and_warns(ros, gearset):
    node = ros.twin('drop', input_qos='reliable', diagnostics_period=0.1, stale_timeout=30.0,
                    output_qos_depth=5000,
                    max_lag=30.0)
    out = Outputs(ros, 'drop')
    n = 400
    keep = np.ones(n, bool)
    dropped = [50, 51, 52, 120, 200, 201, 333]
    keep[dropped] = False
    t0 = start_stamp()
    publish(ros, 'drop', np.flatnonzero(keep), t0)
    assert ros.spin_until(lambda: len(out.windows) >= n - 1)
    st = node.status()
    assert st['lost_estimated'] == {'torque': len(dropped), 'speed': len(dropped)}
    assert st['holes'] == {'torque': 4, 'speed': 4}
    stamps, flags, _ = out.matrix()
    hole_windows = {k for d in dropped for k in (d, d + 1)}     # windows (k-1, k] ms, 1-based
    expected = np.array([(s - t0) // MS in hole_windows for s in stamps])
    np.testing.assert_array_equal((flags & HOLE) != 0, expected)

    def warned():
        return [s for s in out.statuses('drop') if s.level == b'\x01' and 'lost' in s.message]
    assert ros.spin_until(warned, 5.0)
    assert 'input samples lost: torque 7, speed 7' in warned()[0].message
    values = {kv.key: kv.value for kv in out.inputs_status('drop').values}
    assert values['lost_estimated_torque'] == str(len(dropped))
    assert float(values['torque_period_s']) == pytest.approx(1e-3)
    assert float(values['input_queue_s']) == pytest.approx(1.0)       # depth 1000 at 1 kHz


BURST_PUBLISHER = """
import sys, time, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from geometry_msgs.msg import WrenchStamped, TwistStamped
ns, t0, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
rclpy.init()
node = rclpy.create_node('burst_pub')
qos = QoSProfile(depth=n + 1, reliability=ReliabilityPolicy.BEST_EFFORT)
pt = node.create_publisher(WrenchStamped, ns + '/torque', qos)
ps = node.create_publisher(TwistStamped, ns + '/speed', qos)
end = time.monotonic() + 20
while not (pt.get_subscription_count() and ps.get_subscription_count()):
    if time.monotonic() > end:
        sys.exit('no subscriber')
    time.sleep(0.05)
time.sleep(0.5)
w, v = WrenchStamped(), TwistStamped()
w.wrench.torque.z, v.twist.angular.z = 80.0, 60.0
def send(k):
    sec, nsec = divmod(t0 + k * 1000000, 1000000000)
    w.header.stamp.sec = v.header.stamp.sec = sec
    w.header.stamp.nanosec = v.header.stamp.nanosec = nsec
    pt.publish(w)
    ps.publish(v)
for k in range(n):
    send(k)          # the burst: n samples as fast as Python publishes them
time.sleep(0.5)
send(n)              # one more after a pause: it closes a hole at the burst's end
time.sleep(0.5)
node.destroy_node()
rclpy.shutdown()
"""


def test_best_effort_burst_overflow_is_never_silent(ros, gearset, tmp_path):
    """
    A burst from another process far beyond a small best-effort queue: DDS drops most of it.

    Every sample from the first one taken on is either accepted or counted lost. (Fast DDS
    reports such history overflows as no message-lost event: transport_lost stays 0.)
    """
    import os
    import subprocess
    import sys
    node = ros.twin('burst', input_qos='sensor_data', input_qos_depth=20, stale_timeout=30.0,
                    max_lag=30.0, diagnostics_period=0.1)
    out = Outputs(ros, 'burst')
    script = tmp_path / 'burst.py'
    script.write_text(BURST_PUBLISHER)
    t0 = start_stamp()
    n = 3000
    proc = subprocess.Popen([sys.executable, str(script), '/burst', str(t0), str(n)],
                            env=dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN)))
    try:
        assert ros.spin_until(lambda: proc.poll() is not None, 120.0)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert ros.spin_until(lambda: node.status()['stamp_ns'] == t0 + n * MS, 10.0)
    st = node.status()
    for s in ('torque', 'speed'):
        first = (getattr(node._sync, s).first_stamp - t0) // MS
        assert st['accepted'][s] + st['lost_estimated'][s] == n + 1 - first
        assert st['lost_estimated'][s] > 0                     # the queue did overflow
    print('accepted', st['accepted'], 'lost_estimated', st['lost_estimated'],
          'transport_lost reported by the RMW', st['transport_lost'])
    assert ros.spin_until(lambda: any(s.level == b'\x01' for s in out.statuses('burst')), 5.0)
    queue = float({kv.key: kv.value for kv in out.inputs_status('burst').values}
                  ['input_queue_s'])
    assert queue == pytest.approx(0.02)
    assert any('raise input_qos_depth to >= 100' in s.message for s in out.statuses('burst'))


def test_long_gap_restarts_in_equilibrium_and_flags_settling(ros, gearset):
    node = ros.twin('gap', input_qos='reliable', stale_timeout=0.3, max_lag=30.0,
                    output_qos_depth=5000)
    out = Outputs(ros, 'gap')
    t0 = start_stamp()
    pt, ps = publish(ros, 'gap', range(101), t0)
    assert ros.spin_until(lambda: len(out.windows) >= 100)
    ros.spin_for(0.4)                                    # both streams stale: the rig paused
    for k in range(2101, 2202):                           # 2 s later in stamps
        pt.publish(wrench(t0 + k * MS, 95.0))
        ps.publish(twist(t0 + k * MS, 60.0))
    assert ros.spin_until(lambda: len(out.windows) >= 200)
    stamps, flags, v = out.matrix()
    assert (stamps[100] - t0) // MS == 2102                 # no window inside the gap
    st = node.status()
    assert st['events']['gap'] == 1 and st['restarts'] == 2
    n_settle = math.ceil(st['settling_s'] * 1000 - 1e-9)
    assert ((flags[100:100 + n_settle] & SETTLING) != 0).all()
    assert not (flags[100 + n_settle:] & SETTLING).any()
    # equilibrium after the gap: the first window's mean static force is T / r_b1 exactly
    np.testing.assert_allclose(v[100, Q['force_static'], 3], 95.0 / rb1(gearset), rtol=1e-12)


def test_node_first_window_is_exact_with_constant_stiffness(ros, constant_gearset):
    path, gs = constant_gearset
    node = ros.twin('k1', gearset_config=str(path), input_qos='reliable')
    out = Outputs(ros, 'k1')
    t0 = start_stamp()
    publish(ros, 'k1', range(41), t0, torque=gs.rating.torque, speed=gs.rating.speed)
    assert ros.spin_until(lambda: len(out.windows) >= 40)
    stamps, flags, v = out.matrix()
    assert stamps[0] == t0 + MS
    k = v[:, Q['dynamic_factor'], :3]           # instant, peak, min of every window
    np.testing.assert_allclose(k, 1.0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(v[:, Q['force_dynamic'], 1], gs.rating.torque / rb1(gs),
                               rtol=1e-6)
    n_settle = -(-settling_steps(node._core) // 50)
    assert ((flags[:n_settle] & SETTLING) != 0).all() and not (flags[n_settle:] & SETTLING).any()


def test_replay_first_window_is_exact_and_summary_leaves_out_settling(
        tmp_path, constant_gearset, gearset):
    from gear_twin.cli import demo
    from gear_twin.bag import replay
    path, gs = constant_gearset
    t = np.arange(0, 0.2, 1e-3)
    demo._write_input_bag(tmp_path / 'in', t, np.full(t.size, gs.rating.torque),
                          np.full(t.size, gs.rating.speed))
    s = replay.replay_bag(tmp_path / 'in', gs, out_dir=tmp_path / 'out', output_rate=1000.0)
    assert abs(s.peak_dynamic_factor - 1.0) < 1e-6
    assert s.peak_force_dynamic == pytest.approx(gs.rating.torque / rb1(gs), rel=1e-6)
    w = demo.read_windows(tmp_path / 'out')
    np.testing.assert_allclose(w['dynamic_factor_peak'], 1.0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(w['dynamic_factor_min'], 1.0, rtol=0, atol=1e-6)
    assert 'settling' in s.text() and s.settling_windows == math.ceil(
        s.settling_seconds * 1000 - 1e-9) > 0
    # square-wave stiffness: the settling windows carry the flag and stay out of the peaks
    s2 = replay.replay_bag(tmp_path / 'in', gearset, out_dir=tmp_path / 'out2',
                           output_rate=1000.0)
    w2 = demo.read_windows(tmp_path / 'out2')
    from gear_twin.bag import read_messages
    flags = np.array([np.frombuffer(bytes(d[-8 * (4 + NQ * NS):]), '<f8')[3]
                      for _, _, d, _ in read_messages(tmp_path / 'out2',
                                                      topics=['/window'])]).astype(int)
    n_set = s2.settling_windows
    assert ((flags[:n_set] & SETTLING) != 0).all() and not (flags[n_set:] & SETTLING).any()
    assert s2.peak_dynamic_factor == pytest.approx(w2['dynamic_factor_peak'][n_set:].max(),
                                                   rel=1e-12)
    assert dataclasses.is_dataclass(s2)


def test_replay_counts_holes_and_flags_their_windows(tmp_path, gearset):
    from gear_twin.cli import demo
    from gear_twin.bag import replay
    from gear_twin.bag import read_messages
    n = 300
    keep = np.ones(n, bool)
    dropped = [40, 41, 100, 222]
    keep[dropped] = False
    t = np.arange(n)[keep] * 1e-3
    demo._write_input_bag(tmp_path / 'in', t, np.full(t.size, 80.0), np.full(t.size, 60.0))
    s = replay.replay_bag(tmp_path / 'in', gearset, out_dir=tmp_path / 'out',
                          output_rate=1000.0)
    assert s.lost_estimated == {'torque': 4, 'speed': 4}
    rows = [np.frombuffer(bytes(d[-8 * (4 + NQ * NS):]), '<f8')
            for _, _, d, _ in read_messages(tmp_path / 'out', topics=['/window'])]
    ends = np.array([int(round((r[0] + 1e-9 * r[1]) * 1000)) for r in rows])   # ms
    flags = np.array([int(r[3]) for r in rows])
    expected = np.isin(ends, [d + j for d in dropped for j in (0, 1)])
    np.testing.assert_array_equal((flags & HOLE) != 0, expected)
    assert s.hole_windows == int(expected.sum()) and 'hole_interpolated' in s.text()
