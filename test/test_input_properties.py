"""
Property-based tests (hypothesis) of the input path: decoders, the node's ingest, InputSync.

Arbitrary CDR bytes, field values and stamp sequences never raise, never put a non-finite
value into a block, and every sample is accounted for: accepted or rejected by a reason.
"""

import math

from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.ros.node import TwinNode
from gear_twin.twin.inputs import InputConfig, InputSync, limits_from_gearset, REJECT_REASONS
from geometry_msgs.msg import TwistStamped, WrenchStamped
from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState

DOMAIN = 178
GS = load_gearset(default_gearset_path())
SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])
FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                   st.sampled_from([0.0, -0.0, 80.0, 1e308, -1e308, 5e-324]))


@pytest.fixture(scope='module')
def node():
    ctx = Context()
    rclpy.init(context=ctx, domain_id=DOMAIN)
    n = TwinNode(context=ctx, namespace='prop')
    try:
        yield n
    finally:
        n.destroy_node()
        rclpy.shutdown(context=ctx)


def _accounted(stream):
    return stream.accepted + sum(stream.counts.values())


def _stamped_bytes(kind, sec, nsec, frame, value):
    m = WrenchStamped() if kind == 'torque' else TwistStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
    m.header.frame_id = frame
    if kind == 'torque':
        m.wrench.torque.z = value
    else:
        m.twist.angular.z = value
    return serialize_message(m)


@SETTINGS
@given(data=st.binary(max_size=300), flip=st.booleans())
def test_arbitrary_bytes_into_the_stamped_ingest_are_counted(node, data, flip):
    if flip and len(data) > 1:      # little-endian marker: the node's own decoder reads it
        data = data[:1] + b'\x01' + data[2:]
    for stream, msg_type in ((node._sync.torque, WrenchStamped),
                             (node._sync.speed, TwistStamped)):
        before, received = _accounted(stream), stream.received
        node._ingest_stamped(data, stream, msg_type, 0.0, None)
        assert stream.received == received + 1
        assert _accounted(stream) == before + 1
        if stream.last_value is not None:
            assert math.isfinite(stream.last_value)


@SETTINGS
@given(data=st.binary(max_size=300), flip=st.booleans())
def test_arbitrary_bytes_into_the_joint_state_ingest_are_counted(node, data, flip):
    if flip and len(data) > 1:
        data = data[:1] + b'\x01' + data[2:]
    sync = node._sync
    before = [_accounted(s) for s in sync.streams]
    node._ingest_joint_state(data, None, JointState, 0.0, None)
    assert [_accounted(s) for s in sync.streams] == [b + 1 for b in before]


@SETTINGS
@given(kind=st.sampled_from(['torque', 'speed']),
       sec=st.integers(-2 ** 31, 2 ** 31 - 1), nsec=st.integers(0, 2 ** 32 - 1),
       frame=st.text(max_size=12), value=FLOATS)
def test_any_field_values_are_accepted_finite_or_rejected(node, kind, sec, nsec, frame, value):
    stream = getattr(node._sync, kind)
    before = _accounted(stream)
    accepted = stream.accepted
    node._ingest_stamped(_stamped_bytes(kind, sec, nsec, frame, value), stream,
                         WrenchStamped if kind == 'torque' else TwistStamped, 0.0, None)
    assert _accounted(stream) == before + 1
    if not math.isfinite(value):
        assert stream.accepted == accepted
    if stream.accepted > accepted:
        assert stream.last_value == value and math.isfinite(value)


SAMPLE = st.tuples(st.sampled_from(['torque', 'speed']),
                   st.integers(0, 3_000_000_000),           # stamp offset (ns)
                   FLOATS,                                   # value
                   st.floats(0.0, 5.0))                      # receive time (s)


@settings(max_examples=100, deadline=None)
@given(samples=st.lists(SAMPLE, max_size=120), jitter=st.sampled_from([1, 7, 1_000_000]),
       interpolation=st.sampled_from(['linear', 'hold']), chunk=st.integers(1, 400))
def test_input_sync_never_raises_and_blocks_are_finite(samples, jitter, interpolation, chunk):
    cfg = InputConfig(rate=50000.0, interpolation=interpolation, stale_timeout=0.2,
                      max_future=0.0, max_gap=0.05, max_samples=64)
    sync = InputSync(cfg, *limits_from_gearset(GS))
    base = 1_700_000_000_000_000_000
    taken = 0
    accepted_values = {'torque': [], 'speed': []}
    for i, (kind, off, value, recv) in enumerate(sorted(samples, key=lambda s: s[3])):
        stream = getattr(sync, kind)
        reason = stream.push(base + off * jitter // 7, value, recv)
        assert reason is None or reason in REJECT_REASONS
        if reason is None:
            accepted_values[kind].append(value)
        sync.maybe_resync(recv)
        while True:
            n = sync.available(recv)
            if n <= 0:
                break
            if sync.restart_pending:
                v = sync.values_at(sync.n_done)
                assert v is not None and all(math.isfinite(x) for x in v)
                sync.restarted()
            res = sync.take(min(n, chunk), recv)
            assert len(res.torque) == len(res.speed) == min(n, chunk)
            assert np.isfinite(res.torque).all() and np.isfinite(res.speed).all()
            # resampling never leaves the range of the accepted values
            for arr, kind2 in ((res.torque, 'torque'), (res.speed, 'speed')):
                vals = accepted_values[kind2]
                assert arr.min() >= min(vals) - 1e-9 * max(1.0, abs(min(vals)))
                assert arr.max() <= max(vals) + 1e-9 * max(1.0, abs(max(vals)))
            for a, b in res.holes:
                assert a < b
            taken += len(res.torque)
    for stream in sync.streams:
        assert stream.received == _accounted(stream)     # every sample counted once
        assert stream.lost_estimated >= 0 and stream.holes <= stream.lost_estimated
    assert sync.n_done >= taken


@settings(max_examples=100, deadline=None)
@given(n=st.integers(20, 400), drops=st.sets(st.integers(10, 398), max_size=60),
       period_us=st.sampled_from([100, 1000, 2000, 10000]))
def test_every_dropped_sample_of_a_regular_stream_is_counted(n, drops, period_us):
    cfg = InputConfig(rate=50000.0, stale_timeout=3600.0, max_future=0.0, max_gap=10.0)
    sync = InputSync(cfg, *limits_from_gearset(GS))
    drops = {d for d in drops if d < n - 1}
    for k in range(n):
        if k not in drops:
            sync.torque.push(k * period_us * 1000, 50.0, 0.0)
    assert sync.torque.lost_estimated == len(drops)
    runs = sum(1 for d in drops if d - 1 not in drops)
    assert sync.torque.holes == runs


@pytest.mark.parametrize('keep', [0.5, 0.25, 0.15])
def test_heavy_loss_keeps_the_period_and_counts_every_lost_sample(keep):
    """
    A queue overflow (a best-effort burst): after 20 whole samples only a fraction arrives.

    Fewer than a quarter of the intervals are one period then, so the lower quartile of the
    intervals alone would double the period and count only part of the loss; the period stays
    while intervals of it are still seen.
    """
    cfg = InputConfig(rate=50000.0, stale_timeout=3600.0, max_future=0.0, max_gap=10.0)
    sync = InputSync(cfg, *limits_from_gearset(GS))
    rng = np.random.default_rng(11)
    n = 3000
    kept = [k for k in range(n) if k < 20 or k == n - 1 or rng.random() < keep]
    for k in kept:
        sync.torque.push(k * 1_000_000, 50.0, 0.0)
    assert sync.torque.period_ns == pytest.approx(1e6)
    assert sync.torque.accepted + sync.torque.lost_estimated == n


def test_a_rate_change_still_moves_the_period():
    """1 kHz, then 500 Hz: the period follows once no 1 ms interval is left in the history."""
    cfg = InputConfig(rate=50000.0, stale_timeout=3600.0, max_future=0.0, max_gap=10.0)
    sync = InputSync(cfg, *limits_from_gearset(GS))
    stamps = ([k * 1_000_000 for k in range(200)]
              + [199_000_000 + k * 2_000_000 for k in range(1, 401)])
    for t in stamps:
        sync.torque.push(t, 50.0, 0.0)
    assert sync.torque.period_ns == pytest.approx(2e6)
    # the 2 ms intervals counted as one lost sample each until the 1 ms ones left the history
    # of 64 intervals (61 of 64 must be 2 ms), re-estimated every 16: at most 64 + 16
    assert 0 < sync.torque.lost_estimated <= 80
