"""Streaming rainflow against ASTM E1049, block invariance, and Miner damage in closed form."""

from collections import Counter
import math

from gear_twin.model.fatigue import rainflow_cycles, RainflowCounter, SNCurve, ToothDamage
from gear_twin.model.params import Material
import numpy as np
import pytest

# ASTM E1049-85 (2017), Fig. 6 / Table 4 (rainflow counting, 5.4.4): history and counted
# cycles (range: cycles).
ASTM_HISTORY = [-2.0, 1.0, -3.0, 5.0, -1.0, 3.0, -4.0, 4.0, -2.0]
ASTM_COUNTS = {3.0: 0.5, 4.0: 1.5, 6.0: 0.5, 8.0: 1.0, 9.0: 0.5}


def _histogram(ranges, counts):
    h = Counter()
    for r, c in zip(ranges, counts):
        h[round(float(r), 9)] += float(c)
    return dict(h)


def test_astm_e1049_worked_example():
    ranges, means, counts = rainflow_cycles(np.array(ASTM_HISTORY))
    assert _histogram(ranges, counts) == ASTM_COUNTS
    # The one full cycle is -1 -> 3 (mean 1); the half cycle of range 9 runs -4 -> 5 (mean 0.5).
    full = counts == 1.0
    assert ranges[full].tolist() == [4.0] and means[full].tolist() == [1.0]
    assert means[(ranges == 9.0)].tolist() == [0.5]


def test_astm_example_densely_sampled():
    # The same reversals joined by sampled half-cosines count identically.
    x = np.array(ASTM_HISTORY)
    t = np.linspace(0.0, 1.0, 50, endpoint=False)
    dense = [a + (b - a) * 0.5 * (1.0 - np.cos(np.pi * t)) for a, b in zip(x[:-1], x[1:])]
    dense = np.concatenate(dense + [x[-1:]])
    ranges, _, counts = rainflow_cycles(dense)
    assert _histogram(ranges, counts) == ASTM_COUNTS


def test_block_invariance_random_history():
    rng = np.random.default_rng(7)
    x = np.cumsum(rng.normal(size=20000)) + 3.0 * rng.normal(size=20000)
    whole = RainflowCounter(1)
    c0, r0, m0, n0 = whole.feed(0, x)
    res0 = whole.residue()
    split = RainflowCounter(1)
    parts = []
    cuts = np.sort(rng.choice(np.arange(1, x.size), size=300, replace=False))
    for block in np.split(x, cuts):
        parts.append(split.feed(0, block))
    r1 = np.concatenate([p[1] for p in parts])
    m1 = np.concatenate([p[2] for p in parts])
    np.testing.assert_array_equal(r1, r0)
    np.testing.assert_array_equal(m1, m0)
    for a, b in zip(split.residue(), res0):
        np.testing.assert_array_equal(a, b)
    # Total of all ranges counted (full + residue halves) is independent of the blocking.
    assert r1.size > 1000


def test_residue_capacity_overflow_counts_half_cycles():
    # A diverging history never closes a cycle; with a small stack the oldest reversals are
    # counted as half cycles and nothing is lost.
    x = np.array([(-1.0) ** k * (k + 1.0) for k in range(40)])
    c = RainflowCounter(1, capacity=8)
    ch, r, mx, n = c.feed(0, x)
    assert np.all(n == 0.5)
    _, r_res, _ = c.residue()
    ranges, _, counts = rainflow_cycles(x)
    assert sorted(np.concatenate([r, r_res]).tolist()) == sorted(ranges.tolist())


def test_channels_are_independent():
    x = np.array(ASTM_HISTORY)
    c = RainflowCounter(2)
    # Interleave the ASTM history on channel 1 with noise on channel 0.
    noise = np.random.default_rng(1).normal(size=x.size)
    ch = np.repeat([[0, 1]], x.size, axis=0).ravel()
    vals = np.stack([noise, x], axis=1).ravel()
    out_ch, r, _, n = c.feed(ch, vals)
    res_ch, r_res, _ = c.residue()
    got = _histogram(np.concatenate([r[out_ch == 1], r_res[res_ch == 1]]),
                     np.concatenate([n[out_ch == 1], np.full(np.sum(res_ch == 1), 0.5)]))
    assert got == ASTM_COUNTS


def test_sn_curve_matches_iso_life_factor():
    curve = SNCurve.from_material(Material(sigma_f_lim=500e6))
    s_fe = 1000e6
    assert curve.cycles_to_failure(s_fe) == pytest.approx(3e6, rel=1e-12)
    # sigma_FE Y_NT(N) with Y_NT = (3e6 / N)^0.115 inverts to N = 3e6 (s_FE / S)^(1 / 0.115).
    for n in (1e4, 1e5, 1e6):
        s = s_fe * (3e6 / n) ** 0.115
        assert curve.cycles_to_failure(s) == pytest.approx(n, rel=1e-9)
    assert curve.cycles_to_failure(0.85 * s_fe) == pytest.approx(1e10, rel=0.05)
    assert curve.cycles_to_failure(2.6 * s_fe) == 1.0        # beyond the static limit
    assert math.isinf(curve.cycles_to_failure(0.0))


def test_constant_amplitude_damage_closed_form():
    # n pulsating cycles 0 -> S: D = n / N(S) = n / (3e6 (s_FE / S)^(1/0.115)).
    curve = SNCurve.from_material(Material(sigma_f_lim=500e6))
    s = 1300e6
    n_cycles = 2000
    t = np.arange(n_cycles * 20) / 20.0
    sigma = 0.5 * s * (1.0 - np.cos(2.0 * np.pi * t))
    counter = ToothDamage(2, curve)
    tooth = np.tile([0, 1], (t.size, 1))               # pair 0 on tooth 0, pair 1 on tooth 1
    counter.update(tooth, np.stack([sigma, 0.0 * sigma], axis=1), t[-1])
    closed = n_cycles / (3e6 * (1000e6 / s) ** (1.0 / 0.115))
    assert counter.damage == pytest.approx(closed, rel=2e-3)


def test_tooth_damage_life_estimate_steady_state():
    # Tooth passages once per 'revolution' of 4 teeth: each tooth sees one 0 -> S -> 0 cycle
    # per revolution; remaining life = (1 - D) / rate with rate = f_rev / N(S).
    curve = SNCurve.from_material(Material(sigma_f_lim=500e6))
    s, teeth, f_rev, per_pass = 1200e6, 4, 10.0, 25
    dmg = ToothDamage(teeth, curve, time_constant=0.5)
    n_rev = 40
    shape = np.sin(np.pi * (np.arange(per_pass) + 0.5) / per_pass) ** 2
    tooth = np.repeat(np.tile(np.arange(teeth), n_rev), per_pass)
    stress = s * np.tile(shape, teeth * n_rev)
    duration = n_rev / f_rev
    blocks = 40
    for tb, sb in zip(np.array_split(tooth, blocks), np.array_split(stress, blocks)):
        dmg.update(np.stack([tb, (tb + 1) % teeth], axis=1), np.stack([sb, 0 * sb], axis=1),
                   duration / blocks)
    n_f = curve.cycles_to_failure(s * shape.max())
    assert dmg.damage == pytest.approx(n_rev / n_f, rel=0.03)
    assert dmg.rate == pytest.approx(f_rev / n_f, rel=0.05)
    assert dmg.life_remaining() == pytest.approx((1.0 - dmg.damage) * n_f / f_rev, rel=0.05)
    np.testing.assert_allclose(dmg.damage_per_tooth(), dmg.damage, rtol=0.03)
