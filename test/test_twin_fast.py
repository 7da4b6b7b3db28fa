"""Twin.advance_windows against its reference, window_values(Twin.advance(...)), bit for bit."""

import math

from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.twin.windows import LIFE_CLAMP, window_values
import numpy as np
import pytest
from twin_compare import (assert_same_snapshot, assert_same_state, snapshot, step,
                          synthetic_basis, twin_pair)


@pytest.fixture(scope='module')
def gearset():
    # The compiled window pipeline is the two-pair one: its tests name the square wave (the
    # paper set's default, ltca, is a pair model whose advance_windows is window_values(advance),
    # tested in test_pair_model_ltca_fast_path_equals_advance).
    return load_gearset(default_gearset_path()).with_model(stiffness_model='square_wave')


@pytest.fixture(scope='module')
def basis20(gearset):
    return synthetic_basis(gearset)


def test_twenty_modes_rated_load_k_1_3_20(gearset, basis20):
    ref, fast = twin_pair(gearset, basis20)
    assert fast.model.n_modes == 20 and fast.stress_source == 'fe'
    rt, rs = gearset.rating.torque, gearset.rating.speed
    for k in (1, 3, 1, 20, 1, 3):
        n = 50 * k
        t = rt * (1.0 + 0.2 * np.sin(np.arange(n) * 0.01))
        block, got = step(ref, fast, t, np.full(n, rs), 50)
    # Independent checks of the table itself on the last block (k = 3).
    f = block.force_dynamic.reshape(3, 50)
    np.testing.assert_allclose(got.values[:, 0, 0], f[:, -1], rtol=0, atol=0)
    np.testing.assert_allclose(got.values[:, 0, 3], f.mean(axis=1), rtol=1e-14)
    assert np.all(got.values[:, 0, 1] >= got.values[:, 0, 3])
    assert np.all(got.values[:, 10, :] == block.damage_pinion)
    assert 0.0 < got.values[0, 12, 0] <= LIFE_CLAMP


def test_iso_fallback_without_basis_and_other_windows(gearset):
    ref, fast = twin_pair(gearset)
    assert fast.model.n_modes == 0 and fast.stress_source == 'iso'
    rt, rs = gearset.rating.torque, gearset.rating.speed
    for n, window in ((50, 50), (1000, 50), (60, 20), (7, 7), (50, 50)):
        step(ref, fast, np.full(n, rt), np.full(n, rs), window)
    # Low load (|F_s| < 1 % of rated): dynamic factor 1 and flagged, in some windows only.
    t = np.concatenate([np.full(50, rt), np.full(50, 0.001 * rt), np.full(50, rt)])
    _, got = step(ref, fast, t, np.full(150, rs), 50)
    np.testing.assert_array_equal(got.low_load, [False, True, False])
    assert got.values[1, 2, 0] == 1.0


def test_speed_ramp_across_resonances_gives_the_same_warnings(gearset, basis20):
    ref, fast = twin_pair(gearset, basis20)
    seen = []
    speeds = np.linspace(0.3, 2.0, 60) * gearset.rating.speed
    for i, w in enumerate(speeds):
        s = np.linspace(w, w * 1.001, 100)
        _, got = step(ref, fast, np.full(100, gearset.rating.torque), s, 50)
        seen += list(got.warnings)
        if i % 7 == 3:                       # constant speed: the cached resonance texts
            step(ref, fast, np.full(50, gearset.rating.torque), np.full(50, w), 50)
    assert any(text.startswith('resonance:') for text in seen)
    assert len(set(seen)) >= 3


def test_noisy_speed_at_a_resonance_keeps_warnings_and_texts(gearset, basis20):
    # Rated speed excites body modes (3 x and 4 x mesh frequency within 10 %); a measured
    # speed changes every block, so the texts (rpm, Hz, %) change while the keys do not.
    ref, fast = twin_pair(gearset, basis20)
    rng = np.random.default_rng(11)
    rt, rs = gearset.rating.torque, gearset.rating.speed
    for i in range(24):
        s = rs * (1.0 + 2e-3 * rng.standard_normal(50))
        t = np.full(50, rt)
        if i % 6 == 5:                       # a slow block in between, on both twins
            assert fast.advance(t, s).warnings == ref.advance(t, s).warnings
            continue
        block = ref.advance(t, s)
        got = fast.advance_windows(t, s, 50)
        np.testing.assert_array_equal(got.values, window_values(block, 1))
        assert got.warnings == block.warnings
        if i % 4 == 0:
            assert fast.active_warnings == ref.active_warnings
    assert len(ref.active_warnings) >= 1
    assert_same_state(ref, fast)


def test_backlash_contact_loss_flags_and_warning(gearset):
    # Near the mesh resonance the teeth separate (as in test_dynamics).
    gs = gearset.with_model(backlash=50e-6)
    ref, fast = twin_pair(gs, torque=89.5)
    speed = np.full(800, 6100.3 * math.pi / 30)
    block, got = step(ref, fast, np.full(800, 89.5), speed, 50)
    assert 0.1 < np.mean(block.contact == 0) < 0.9
    assert got.contact_loss.any() and any(w.startswith('contact loss') for w in got.warnings)
    # Torque reversal: drive flank -> back flank.
    t = 89.5 * np.cos(np.linspace(0.0, 3.0 * math.pi, 400))
    block, got = step(ref, fast, t, np.full(400, 300.0), 40)
    assert np.any(block.contact == -1) and got.contact_loss.any()


def test_interleaving_with_advance_equals_advance_alone(gearset, basis20):
    alone, mixed = twin_pair(gearset, basis20)
    rng = np.random.default_rng(5)
    rt, rs = gearset.rating.torque, gearset.rating.speed
    for i in range(12):
        k = int(rng.integers(1, 4))
        t = rt * (1.0 + 0.1 * rng.standard_normal(50 * k))
        s = rs * (1.0 + 0.01 * rng.standard_normal(50 * k))
        expect = window_values(alone.advance(t, s), k)
        if i % 2:
            got = window_values(mixed.advance(t, s), k)
        else:
            got = mixed.advance_windows(t, s, 50).values
        np.testing.assert_array_equal(got, expect)
    assert_same_state(alone, mixed)


def test_non_finite_results_are_guarded_like_advance(gearset):
    # Finite but absurd torques overflow the results: both paths replace the non-finite
    # series values (dynamic factor 1, the rest 0) and no NaN reaches the table.
    ref, fast = twin_pair(gearset)
    rs = gearset.rating.speed
    t = np.full(150, gearset.rating.torque)
    t[60:100] = 1e305          # root stress overflows (F_s ~ 3e306 N)
    t[100:] = 1e307            # F_s = inf: dynamic factor NaN, deflection NaN
    with np.errstate(over='ignore', invalid='ignore'):
        block, got = step(ref, fast, t, np.full(150, rs), 50)
    np.testing.assert_array_equal(block.root_stress_pinion[60:], 0.0)
    np.testing.assert_array_equal(block.force_static[100:], 0.0)
    np.testing.assert_array_equal(block.dynamic_factor[100:], 1.0)
    assert np.all(np.isfinite(got.values[:2]))
    assert got.values[2, 2, 1] == 1.0 and got.values[2, 1, 2] == 0.0


@pytest.mark.parametrize('torque, speed, window, match', [
    (np.ones(50), np.ones(49), 50, 'same length'),
    (np.ones((2, 25)), np.ones((2, 25)), 25, '1-D'),
    (np.ones(60), np.ones(60), 50, 'whole windows'),
    (np.ones(30), np.ones(30), 50, 'whole windows'),
    (np.ones(50), np.ones(50), 0, 'whole windows'),
    (np.ones(50), np.ones(50), 2.5, 'whole number'),
    (np.r_[np.ones(49), np.nan], np.ones(50), 50, 'finite'),
    (np.ones(50), np.r_[np.ones(49), np.inf], 50, 'finite'),
    (np.ones(50), np.r_[np.ones(49), -1e-3], 50, 'speed = -0.001'),
])
def test_bad_input_raises_and_leaves_the_state(gearset, torque, speed, window, match):
    ref, fast = twin_pair(gearset)
    rt, rs = gearset.rating.torque, gearset.rating.speed
    step(ref, fast, np.full(50, rt), np.full(50, rs), 50)
    before = snapshot(fast)
    with pytest.raises(ValueError, match=match):
        fast.advance_windows(torque, speed, window)
    after = snapshot(fast)
    assert_same_snapshot(before, after)
    # ... and the next good block still matches the reference exactly.
    step(ref, fast, np.full(100, rt), np.full(100, rs), 50)


def test_lists_read_only_and_strided_inputs(gearset):
    ref, fast = twin_pair(gearset)
    rt, rs = gearset.rating.torque, gearset.rating.speed
    t = np.full(100, rt)
    s = np.full(100, rs)
    t.setflags(write=False)                              # e.g. np.frombuffer of a message
    step(ref, fast, t, s, 50)
    wide = np.full((100, 2), rs)
    block = ref.advance(list(t), wide[:, 0])
    got = fast.advance_windows(list(t), wide[:, 0], np.int64(25))   # strided, numpy int
    np.testing.assert_array_equal(got.values, window_values(block, 4))
    assert_same_state(ref, fast)


@pytest.mark.parametrize('with_basis', [False, True])
def test_pair_model_ltca_fast_path_equals_advance(gearset, basis20, with_basis):
    # The loaded-tooth-contact pair model (stiffness_model ltca) through the pair kernel:
    # the fast path runs the same compiled kernel; through the mesh resonance with backlash.
    gs = gearset.with_model(stiffness_model='ltca', backlash=20e-6)
    ref, fast = twin_pair(gs, basis20 if with_basis else None)
    assert fast.model.pairs is not None
    assert (fast.model.pair_participation is not None) == with_basis
    if with_basis:
        # The basis's participation nodes are kinks inside the stiffness table's cells (the
        # pair kernel integrates them), not cuts: the cells are the stiffness table's.
        from gear_twin.model.tooth_contact import pair_table

        stiff = pair_table(gs, fast.geom, basis=fast.basis)
        np.testing.assert_array_equal(fast.model.pairs.phase, stiff.phase)
        assert fast.model.pair_kinks.n_kinks > 0
    rt = gearset.rating.torque
    for n, rpm in ((150, 800.0), (1000, 6000.0), (50, 6000.0), (500, 3000.0)):
        t = rt * (1.0 + 0.5 * np.sin(np.arange(n) * 0.3))
        block, _ = step(ref, fast, t, np.full(n, rpm * math.pi / 30.0), 50)
        np.testing.assert_array_equal(ref.state.pair_states, fast.state.pair_states)
    assert np.any(block.contact != 1)


def _sharing(args):
    """Return the (i, j) positions of array arguments that share memory."""
    arrays = [(i, a) for i, a in enumerate(args) if isinstance(a, np.ndarray)]
    return [(i, j) for k, (i, a) in enumerate(arrays) for j, b in arrays[k + 1:]
            if np.shares_memory(a, b)]


@pytest.mark.parametrize('model', ['square_wave', 'ltca'])
def test_kernel_arguments_share_no_memory(gearset, basis20, model):
    # The kernels are compiled with their array arguments marked noalias
    # (jit_options.NoAliasCompiler): a written array that overlaps another argument would be
    # undefined behaviour. The argument lists of dynamics.advance and of the fast paths'
    # workspaces must be distinct allocations (the table of a model included).
    from gear_twin.model.dynamics import (DynamicsState, kernel_args, pair_kernel_args,
                                          PAIR_SPEED_ARG, PAIR_TORQUE_ARG, SPEED_ARG,
                                          TORQUE_ARG)

    gs = gearset.with_model(stiffness_model=model, backlash=20e-6)
    ref, fast = twin_pair(gs, basis20)
    n = 100
    step(ref, fast, np.full(n, gs.rating.torque), np.full(n, gs.rating.speed), 50)
    kargs = fast._fast.kargs        # torque and speed: the last block's inputs
    m = fast.model
    tq, w = np.zeros(n), np.zeros(n)
    if m.pairs is None:
        assert kargs[TORQUE_ARG].size == kargs[SPEED_ARG].size == n
        args = kernel_args(m, DynamicsState(m), tq, w, np.empty((7, n)),
                           np.empty(n, np.int8), np.empty((n, m.n_modes)))
    else:
        assert kargs[PAIR_TORQUE_ARG].size == kargs[PAIR_SPEED_ARG].size == n
        args = pair_kernel_args(m, DynamicsState(m), tq, w, np.empty((8, n)),
                                np.empty((n, m.pairs.n_slots)), np.empty(n, np.int8),
                                np.empty((n, m.n_modes)))
    assert sum(isinstance(a, np.ndarray) for a in kargs) > 40
    assert _sharing(kargs) == []
    assert _sharing(args) == []
