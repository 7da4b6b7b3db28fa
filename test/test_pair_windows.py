"""
The pair model's compiled window pipeline (pair_windows) against window_values(Twin.advance).

Reference: Twin.advance of a pair model (pair kernel, then pair_stress.estimate_pairs and
ToothDamage.update per slot in Python) + windows.window_values; the compiled path must give
the same window table, flags, warnings, per-tooth damage and state, bit for bit (a 1e-12
relative check would hide nothing an exact one does not).
"""

import math

from gear_twin.model.dynamics import DynamicsState, with_pairs
from gear_twin.model.pair_stress import pair_stress_tables
from gear_twin.model.pairs import PairTable
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.twin.pair_windows import PairFastPath
from gear_twin.twin.windows import QUANTITIES, window_values
import numpy as np
import pytest
from twin_compare import (assert_same_snapshot, assert_same_state, snapshot, step,
                          synthetic_basis, twin_pair)


@pytest.fixture(scope='module')
def gearset():
    gs = load_gearset(default_gearset_path())
    assert gs.model.stiffness_model == 'ltca'
    return gs


@pytest.fixture(scope='module')
def basis20(gearset):
    """Return the synthetic 20-mode basis of bench/node.py (timing shapes, magnitudes)."""
    return synthetic_basis(gearset.with_model(stiffness_model='square_wave'), 20)


def pair_step(ref, fast, torque, speed, window):
    """Return twin_compare.step(...), asserting the compiled pair pipeline ran."""
    out = step(ref, fast, torque, speed, window)
    assert isinstance(fast._fast, PairFastPath)
    return out


@pytest.mark.parametrize('with_basis', [False, True])
def test_rated_load_blocks_of_1_3_20_windows(gearset, basis20, with_basis):
    ref, fast = twin_pair(gearset, basis20 if with_basis else None)
    assert fast.stress_source == ('fe' if with_basis else 'iso')
    rt, rs = gearset.rating.torque, gearset.rating.speed
    for k in (1, 3, 1, 20, 1, 3):
        n = 50 * k
        t = rt * (1.0 + 0.2 * np.sin(np.arange(n) * 0.01))
        block, got = pair_step(ref, fast, t, np.full(n, rs), 50)
    # The table is the window statistics of the per-pair results (independent of the path).
    f = block.force_dynamic.reshape(3, 50)
    np.testing.assert_allclose(got.values[:, 0, 3], f.mean(axis=1), rtol=1e-14)
    # Every tooth that passed the mesh carries damage, and more than one tooth does.
    for g in fast.fatigue:
        assert np.count_nonzero(g.damage_per_tooth()) > 1


def test_resonance_run_up_with_contact_loss_and_back_flank(gearset, basis20):
    gs = gearset.with_model(backlash=20e-6)
    ref, fast = twin_pair(gs, basis20)
    rt = gs.rating.torque
    rpm = np.linspace(2000.0, 7000.0, 40)
    for i, r in enumerate(rpm):
        n = 50 * (1 + i % 3)
        t = rt * (1.0 + 0.5 * np.sin(np.arange(n) * 0.3 + i))
        block, got = pair_step(ref, fast, t, np.full(n, r * math.pi / 30.0), 50)
    # A negative torque swing through zero: low load and the back flank.
    t = 89.5 * np.cos(np.linspace(0.0, 3.0 * math.pi, 400))
    t[::97] = 0.0
    block, got = pair_step(ref, fast, t, np.full(400, 300.0), 40)
    assert np.any(block.contact == -1) and got.contact_loss.any() and got.low_load.any()


def test_noisy_speed_interleaved_with_advance(gearset, basis20):
    alone, mixed = twin_pair(gearset, basis20)
    rng = np.random.default_rng(3)
    rt, rs = gearset.rating.torque, gearset.rating.speed
    for i in range(16):
        k = int(rng.integers(1, 4))
        t = rt * (1.0 + 0.1 * rng.standard_normal(50 * k))
        s = rs * (1.0 + 1e-3 * rng.standard_normal(50 * k))
        expect = window_values(alone.advance(t, s), k)
        got = (window_values(mixed.advance(t, s), k) if i % 3 == 1
               else mixed.advance_windows(t, s, 50).values)
        np.testing.assert_array_equal(got, expect)
    assert_same_state(alone, mixed)


def test_odd_slot_count_feeds_a_padded_slot(gearset):
    # Three slots: the counters are fed two slots per row, the third padded with NaN (skipped).
    ref, fast = twin_pair(gearset)
    for tw in (ref, fast):
        tab = tw.model.pairs
        keep = slice(1, 4)
        three = PairTable(phase=tab.phase, stiffness=tab.stiffness[:, keep],
                          separation=tab.separation[:, keep], position=tab.position[keep],
                          tooth_offset=tab.tooth_offset[keep], base_pitch=tab.base_pitch,
                          path_of_contact=tab.path_of_contact,
                          pinion_teeth=tab.pinion_teeth, wheel_teeth=tab.wheel_teeth,
                          series_compliance=tab.series_compliance)
        tw.model = with_pairs(tw.model, three)
        tw.state = DynamicsState(tw.model)
        tw.pair_tables = pair_stress_tables(gearset, tw.model, None, tw.geom)
        tw.reset(torque=gearset.rating.torque)
    assert fast.model.pairs.n_slots == 3
    rt, rs = gearset.rating.torque, gearset.rating.speed
    for k in (1, 4, 2):
        pair_step(ref, fast, np.full(50 * k, rt), np.full(50 * k, rs), 50)
    assert fast._fast.fields['teeth1'].shape[1] == 2


def test_non_finite_results_are_guarded_like_advance(gearset):
    ref, fast = twin_pair(gearset)
    rs = gearset.rating.speed
    t = np.full(150, gearset.rating.torque)
    t[60:100] = 1e305
    t[100:] = 1e307
    with np.errstate(over='ignore', invalid='ignore'):
        block, got = pair_step(ref, fast, t, np.full(150, rs), 50)
    # The guarded series are finite (the input torque's own mean overflows at 1e307 N m in
    # both paths: input validation upstream rejects such torques).
    assert np.all(np.isfinite(got.values[:2]))
    others = [i for i, q in enumerate(QUANTITIES) if q[0] != 'torque']
    assert np.all(np.isfinite(got.values[2, others]))
    np.testing.assert_array_equal(block.dynamic_factor[100:], 1.0)


def test_bad_input_raises_and_leaves_the_state(gearset):
    ref, fast = twin_pair(gearset)
    rt, rs = gearset.rating.torque, gearset.rating.speed
    pair_step(ref, fast, np.full(50, rt), np.full(50, rs), 50)
    before = snapshot(fast)
    with pytest.raises(ValueError, match='finite'):
        fast.advance_windows(np.r_[np.full(49, rt), np.nan], np.full(50, rs), 50)
    with pytest.raises(ValueError, match='speed = -0.001'):
        fast.advance_windows(np.full(50, rt), np.r_[np.full(49, rs), -1e-3], 50)
    after = snapshot(fast)
    assert_same_snapshot(before, after)
    pair_step(ref, fast, np.full(100, rt), np.full(100, rs), 50)
