"""Tests of gear_twin.twin.inputs: validation by reason, stale detection, resampling."""

import math

from gear_twin.model.params import ConfigError, load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.twin.inputs import (InputConfig, InputSync, limits_from_gearset, REJECT_REASONS,
                                   StreamLimits)
import numpy as np
import pytest

RATE = 50000.0
T0 = 1_700_000_000_000_000_000    # an epoch stamp (ns), as a real sensor would send


def _sync(**kw):
    cfg = InputConfig(rate=kw.pop('rate', RATE), **kw)
    return InputSync(cfg, StreamLimits(500.0, 'torque_limit'),
                     StreamLimits(300.0, 'speed_limit', allow_negative=False), start_s=0.0)


def _feed(sync, stream, stamps_ns, values, recv=0.0):
    push = sync.push_torque if stream == 'torque' else sync.push_speed
    return [push(int(t), float(v), recv) for t, v in zip(stamps_ns, values)]


def test_linear_resampling_is_exact_for_linear_inputs():
    rng = np.random.default_rng(1)
    # Irregular stamps: torque ~1 kHz with jitter, speed ~300 Hz.
    tt = T0 + np.cumsum(rng.uniform(0.5e6, 1.5e6, 200)).astype(np.int64)
    ts = T0 + np.cumsum(rng.uniform(2e6, 4e6, 60)).astype(np.int64)

    def torque(t_ns):
        return 50.0 + 1.0e3 * (t_ns - T0) * 1e-9

    def speed(t_ns):
        return 80.0 - 40.0 * (t_ns - T0) * 1e-9

    sync = _sync()
    assert _feed(sync, 'torque', tt, torque(tt)) == [None] * len(tt)
    assert _feed(sync, 'speed', ts, speed(ts)) == [None] * len(ts)
    first = max(tt[0], ts[0])
    origin = -(-first // 20000) * 20000          # rounded up to whole 20 us steps
    cover = min(tt[-1], ts[-1])
    n = sync.available(0.0)
    assert n == (cover - origin) // 20000
    res = sync.take(n, 0.0)
    grid = origin + 20000 * np.arange(1, n + 1, dtype=np.int64)
    assert res.stamp_end == grid[-1]
    np.testing.assert_allclose(res.torque, torque(grid), rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.speed, speed(grid), rtol=0, atol=1e-9)
    assert not res.stale_torque and not res.stale_speed
    assert sync.available(0.0) == 0
    # Bounded memory: consumed samples are dropped, one is kept before the consumed time.
    assert len(sync.torque) == np.count_nonzero(tt > grid[-1]) + 1
    assert len(sync.speed) == np.count_nonzero(ts > grid[-1]) + 1


def test_hold_resampling_matches_a_direct_reference_and_blocks_resume():
    rng = np.random.default_rng(2)
    tt = T0 + np.cumsum(rng.integers(100_000, 2_000_000, 100))
    vt = rng.normal(80.0, 20.0, tt.size)
    ts = T0 + np.cumsum(rng.integers(1_000_000, 5_000_000, 30))
    vs = rng.uniform(10.0, 90.0, ts.size)

    def run(chunks):
        sync = _sync(interpolation='hold')
        _feed(sync, 'torque', tt, vt)
        _feed(sync, 'speed', ts, vs)
        parts, n = [], sync.available(0.0)
        for k in chunks(n):
            parts.append(sync.take(k, 0.0))
        return sync, parts

    sync, one = run(lambda n: [n])
    grid = sync.origin_ns + 20000 * np.arange(1, one[0].torque.size + 1)
    # Reference: value of the newest sample at or before each grid instant, by a plain loop.
    ref_t = [vt[max(i for i in range(tt.size) if tt[i] <= g)] for g in grid[::97]]
    ref_s = [vs[max(i for i in range(ts.size) if ts[i] <= g)] for g in grid[::97]]
    np.testing.assert_array_equal(one[0].torque[::97], ref_t)
    np.testing.assert_array_equal(one[0].speed[::97], ref_s)
    _, many = run(lambda n: [37] * (n // 37) + [n % 37])
    np.testing.assert_array_equal(np.concatenate([p.torque for p in many]), one[0].torque)
    np.testing.assert_array_equal(np.concatenate([p.speed for p in many]), one[0].speed)
    assert [p.n0 for p in many[:3]] == [0, 37, 74]


def test_every_rejection_reason_is_counted():
    sync = _sync(frame_id='shaft', max_future=1.0, backward_jump=1.0, max_samples=16)
    clock = T0 + 10_000_000_000
    t, s = sync.torque, sync.speed

    def pt(stamp, v, frame='shaft'):
        return t.push(stamp, v, 0.0, frame, clock)

    def ps(stamp, v, frame='shaft'):
        return s.push(stamp, v, 0.0, frame, clock)

    assert pt(T0, 10.0) is None
    assert pt(T0 + 1, math.nan) == 'non_finite'
    assert pt(T0 + 2, math.inf) == 'non_finite'
    assert ps(T0 + 2, -math.inf) == 'non_finite'
    assert pt(T0 + 3, 1.0, 'world') == 'wrong_frame'
    assert pt(clock + 1_000_000_001, 1.0) == 'stamp_future'
    assert pt(clock + 999_000_000, 1.0) is None           # within max_future: accepted
    assert pt(clock + 999_000_000, 1.0) == 'stamp_duplicate'
    assert pt(clock + 998_000_000, 1.0) == 'stamp_out_of_order'
    assert pt(T0 + 5, 1.0) == 'stamp_backwards'
    assert pt(clock + 1_000_000_000, 501.0) == 'torque_limit'
    assert pt(clock + 1_000_000_000, -500.0) is None      # coast flank within the limit
    assert ps(T0, 0.0) is None                            # standing still is valid
    assert ps(T0 + 10, -1.0) == 'reverse_speed'
    assert ps(T0 + 10, 300.5) == 'speed_limit'
    for k in range(14):
        assert ps(T0 + 100 + k, 10.0) is None
    assert len(s) == 15
    assert ps(T0 + 200, 10.0) is None
    assert ps(T0 + 201, 10.0) == 'overflow'
    assert s.reject('missing_field') == 'missing_field'
    assert s.reject('malformed') == 'malformed'
    expected = {'non_finite': 3, 'wrong_frame': 1, 'stamp_future': 1, 'stamp_duplicate': 1,
                'stamp_out_of_order': 1, 'stamp_backwards': 1, 'reverse_speed': 1,
                'speed_limit': 1, 'torque_limit': 1, 'missing_field': 1, 'malformed': 1,
                'overflow': 1}
    assert sync.rejected() == expected
    assert set(expected) == set(REJECT_REASONS)
    assert t.accepted == 3 and s.accepted == 16
    assert t.received == 11 and s.received == 22


def test_reverse_rotation_when_allowed_and_limits_from_the_rating():
    gs = load_gearset(default_gearset_path())
    tl, sl = limits_from_gearset(gs, allow_reverse=True)
    r = gs.rating
    assert tl.abs_max == pytest.approx(r.max_torque_factor * r.power / r.speed, rel=1e-12)
    assert sl.abs_max == pytest.approx(r.max_speed_factor * r.speed, rel=1e-12)
    sync = InputSync(InputConfig(rate=RATE), tl, sl)
    assert sync.push_speed(T0, -0.9 * sl.abs_max, 0.0) is None
    assert sync.push_speed(T0 + 1, -1.01 * sl.abs_max, 0.0) == 'speed_limit'
    assert sync.push_torque(T0, 1.01 * r.max_torque_factor * r.torque, 0.0) == 'torque_limit'


def test_burst_and_gap_events_do_not_reject():
    sync = _sync(burst_count=10, burst_window=0.005, max_gap=0.1)
    # 25 messages within 1 ms of wall time: one burst; all accepted.
    res = [sync.push_torque(T0 + k * 1_000_000, 1.0, 1.0 + k * 4e-5) for k in range(25)]
    assert res == [None] * 25
    assert sync.torque.events['burst'] == 1
    # A second burst after a quiet period counts again.
    sync.push_torque(T0 + 30_000_000, 1.0, 2.0)
    for k in range(10):
        sync.push_torque(T0 + 40_000_000 + k, 1.0, 3.0 + k * 1e-5)
    assert sync.torque.events['burst'] == 2
    assert sync.torque.events['gap'] == 0
    assert sync.push_torque(T0 + 300_000_000, 1.0, 4.0) is None
    assert sync.torque.events['gap'] == 1


def test_stale_stream_is_held_and_flagged():
    sync = _sync(stale_timeout=0.5)
    # Both streams at 1 kHz for 10 ms, then speed stops; torque continues to 100 ms.
    for k in range(11):
        sync.push_speed(T0 + k * 1_000_000, 50.0 + k, 0.0)
    for k in range(101):
        sync.push_torque(T0 + k * 1_000_000, 2.0 * k, 0.001 * k)
    assert sync.stale(0.2) == (False, False)
    n = sync.available(0.2)
    assert n == 500                                   # 10 ms covered by both streams
    first = sync.take(n, 0.2)
    assert not first.stale_speed
    assert sync.available(0.2) == 0
    assert sync.lag() == pytest.approx(0.090, abs=1e-12)
    # 0.6 s after the last speed sample the speed stream is stale: torque alone drives the grid.
    assert sync.stale(0.7) == (True, True)            # torque's last was at 0.1 s wall
    assert sync.available(0.7) == 0                   # nothing live: no progress
    assert sync.stale(0.55) == (False, True)
    n = sync.available(0.55)
    assert n == 4500
    res = sync.take(n, 0.55)
    assert res.stale_speed and not res.stale_torque
    np.testing.assert_array_equal(res.speed, 60.0)    # held at the last value
    np.testing.assert_allclose(res.torque[-1], 200.0, rtol=1e-12)
    assert sync.stale_steps == 4500


def test_never_received_stream_blocks_and_skip_moves_the_time_base():
    sync = _sync()
    for k in range(10):
        sync.push_torque(T0 + k * 1_000_000, 1.0, 0.0)
    assert sync.available(0.0) == 0 and sync.origin_ns is None
    assert sync.stale(1.0) == (True, True)
    for k in range(10):
        sync.push_speed(T0 + k * 1_000_000, 1.0, 0.0)
    assert sync.available(0.0) == 450
    assert sync.skip(400) == 400
    assert sync.stamp_of(sync.n_done) == T0 + 400 * 20000
    assert sync.available(0.0) == 50
    assert sync.events['skip'] == 1 and sync.skipped_steps == 400


def test_time_base_restarts_after_a_clock_jump_on_every_stream():
    sync = _sync(stale_timeout=0.2, backward_jump=1.0)
    for k in range(5):
        sync.push_torque(T0 + k * 1_000_000, 1.0, 0.0)
        sync.push_speed(T0 + k * 1_000_000, 1.0, 0.0)
    sync.take(sync.available(0.0), 0.0)
    back = T0 - 3_600_000_000_000
    assert sync.push_torque(back, 1.0, 1.0) == 'stamp_backwards'
    assert sync.push_speed(back, 1.0, 1.05) == 'stamp_backwards'
    assert not sync.maybe_resync(1.2)
    assert sync.maybe_resync(1.3)
    assert sync.events['time_reset'] == 1
    assert sync.push_torque(back + 1_000_000, 2.0, 1.3) is None
    assert sync.push_speed(back + 1_000_000, 2.0, 1.3) is None
    assert sync.origin_ns is None and sync.available(1.3) == 0
    sync.push_torque(back + 2_000_000, 2.0, 1.3)
    sync.push_speed(back + 2_000_000, 2.0, 1.3)
    assert sync.available(1.3) == 50


def test_config_validation_names_the_setting():
    with pytest.raises(ConfigError, match='interpolation'):
        InputConfig(rate=RATE, interpolation='cubic')
    with pytest.raises(ConfigError, match='stale_timeout'):
        InputConfig(rate=RATE, stale_timeout=-1.0)
    with pytest.raises(ConfigError, match='abs_max'):
        StreamLimits(0.0, 'torque_limit')


def test_non_integer_step_rates_stay_on_the_grid():
    sync = _sync(rate=30000.0)
    for k in range(31):
        sync.push_torque(T0 + k * 1_000_000, float(k), 0.0)
        sync.push_speed(T0 + k * 1_000_000, 1.0, 0.0)
    n = sync.available(0.0)
    assert n == 900
    res = sync.take(n, 0.0)
    t = np.arange(1, n + 1) / 30000.0
    np.testing.assert_allclose(res.torque, t * 1e3, rtol=0, atol=1e-9)
    assert res.stamp_end == T0 + 30_000_000


@pytest.mark.parametrize('interpolation', ['linear', 'hold'])
def test_resampling_kernel_is_bit_identical_to_numpy_over_blocks_and_buffer_growth(
        interpolation):
    # The compiled resampler must reproduce np.interp (linear) and the searchsorted hold rule
    # exactly: the offline replay resamples whole streams with numpy and promises equal outputs.
    rng = np.random.default_rng(11)
    tt = T0 + np.cumsum(rng.uniform(0.2e6, 1.9e6, 6000)).astype(np.int64)   # > 4096: growth
    ts = T0 + np.cumsum(rng.uniform(0.5e6, 3.1e6, 3000)).astype(np.int64)
    vt = rng.normal(0.0, 100.0, tt.size)
    vs = rng.uniform(0.0, 200.0, ts.size)
    flat = np.arange(1, tt.size, 7)
    vt[flat] = vt[flat - 1]                  # equal neighbours (flat segments)
    sync = _sync(interpolation=interpolation, max_samples=10 ** 5)
    _feed(sync, 'torque', tt, vt)
    _feed(sync, 'speed', ts, vs)
    blocks = []
    while sync.available(0.0):
        blocks.append(sync.take(int(rng.integers(1, 700)), 0.0))
    torque = np.concatenate([b.torque for b in blocks])
    speed = np.concatenate([b.speed for b in blocks])
    origin = -(-max(tt[0], ts[0]) // 20000) * 20000
    k = np.arange(1, torque.size + 1, dtype=np.float64) / RATE
    t_t, t_s = (tt - origin) * 1e-9, (ts - origin) * 1e-9
    if interpolation == 'linear':
        ref_t, ref_s = np.interp(k, t_t, vt), np.interp(k, t_s, vs)
    else:
        ref_t = vt[np.maximum(np.searchsorted(t_t, k + 1e-12, side='right') - 1, 0)]
        ref_s = vs[np.maximum(np.searchsorted(t_s, k + 1e-12, side='right') - 1, 0)]
    assert torque.size == (min(tt[-1], ts[-1]) - origin) // 20000
    np.testing.assert_array_equal(torque, ref_t)
    np.testing.assert_array_equal(speed, ref_s)
