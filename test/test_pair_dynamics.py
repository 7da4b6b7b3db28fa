"""
Pair-model dynamics: the square wave as a PairTable equals today's kernel.

Also relief, extended contact and the series compliance against solve_ivp; resumability;
static start; back flank.
"""

import math

from gear_twin.model.dynamics import (advance, build_model, DynamicsState, ModalSet,
                                      pair_participation_at, with_pairs)
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.mesh_stiffness import iso_mesh_stiffness
from gear_twin.model.pairs import PairTable, square_wave_pairs
from gear_twin.model.params import ConfigError, load_gearset
from gear_twin.model.reference import solve_pair_reference
from gear_twin.model.resources import default_gearset_path
import numpy as np
import pytest


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


def relief_table(gearset, n_cells=24, relief=5e-6, series=0.0):
    """
    Return a synthetic loaded-contact table: three slots (approach, theoretical path, recess).

    Tip relief C_a = relief, linear over 30 % of the path at either end; outside the path the
    tip corner opens at 0.01 (m/m); stiffness a parabola over the path (per cell constant).
    """
    geom = pair_geometry(gearset)
    iso = iso_mesh_stiffness(gearset, geom)
    p_b, g_a = geom.base_pitch, geom.path_of_contact
    cells = np.linspace(0.0, 1.0, n_cells, endpoint=False)
    ends = np.concatenate([cells[1:], [1.0]])
    length = 0.3 * g_a

    def sep(s):
        r = relief * np.maximum(0.0, (length - s) / length) \
            + relief * np.maximum(0.0, (s - (g_a - length)) / length)
        return r + 0.01 * np.maximum(0.0, -s) + 0.01 * np.maximum(0.0, s - g_a)

    pos = np.stack([np.stack([(cells + j - 1) * p_b, (ends + j - 1) * p_b], -1)
                    for j in range(3)])
    r = sep(pos)
    # Out of reach where the corner gap exceeds 40 um (no load can close it).
    far = np.max(r, axis=-1) > 40e-6
    r[far] = np.inf
    mid = 0.5 * (pos[..., 0] + pos[..., 1]) / g_a
    k = iso.single * (0.7 + 0.5 * np.maximum(0.0, 1.0 - (2.0 * mid - 1.0) ** 2))
    return PairTable(phase=cells, stiffness=k, separation=r, position=pos,
                     tooth_offset=[1, 0, -1], base_pitch=p_b, path_of_contact=g_a,
                     pinion_teeth=geom.pinion.teeth, wheel_teeth=geom.wheel.teeth,
                     label='synthetic relief', series_compliance=series)


def quadratic_table(gearset, n_cells=7, relief=5e-6, series=1e-9):
    """
    Return a synthetic table whose k and r are quadratic inside each (wide) cell.

    Three slots as relief_table; parabolic tip relief over 30 % of the path at either end and
    a stiffness parabola over the path, both given by their values at each cell's start,
    middle and end (the PairTable's quadratic through them is the model integrated).
    """
    geom = pair_geometry(gearset)
    iso = iso_mesh_stiffness(gearset, geom)
    p_b, g_a = geom.base_pitch, geom.path_of_contact
    cells = np.linspace(0.0, 1.0, n_cells, endpoint=False)
    ends = np.concatenate([cells[1:], [1.0]])
    at = np.stack([cells, 0.5 * (cells + ends), ends], axis=-1)          # (P, 3)
    pos3 = np.stack([(at + j - 1) * p_b for j in range(3)])              # (J, P, 3)
    length = 0.3 * g_a
    r = relief * (np.maximum(0.0, (length - pos3) / length) ** 2
                  + np.maximum(0.0, (pos3 - (g_a - length)) / length) ** 2) \
        + 0.01 * np.maximum(0.0, -pos3) + 0.01 * np.maximum(0.0, pos3 - g_a)
    r[np.max(r, axis=-1) > 40e-6] = np.inf
    u = pos3 / g_a
    k = iso.single * (0.7 + 0.5 * np.maximum(0.0, 1.0 - (2.0 * u - 1.0) ** 2))
    return PairTable(phase=cells, stiffness=k[None], separation=r[None],
                     position=pos3[..., [0, 2]], tooth_offset=[1, 0, -1], base_pitch=p_b,
                     path_of_contact=g_a, pinion_teeth=geom.pinion.teeth,
                     wheel_teeth=geom.wheel.teeth, label='synthetic quadratic',
                     series_compliance=series)


def synthetic_participation(table, n_modes):
    """Per-pair participation (J, P, 2, N) smooth in the contact position."""
    s = table.position / table.path_of_contact                   # (J, P, 2)
    i = np.arange(n_modes)
    return (0.2 + 0.1 * i) * (1.0 + 0.5 * np.cos(np.pi * s[..., None] * (i + 1)))


def modes(n):
    return ModalSet(np.array([1631.48, 2500.0, 7000.0][:n]), np.full(n, 0.02),
                    np.arange(8) / 8.0, np.full((n, 8), 0.3))


def compare(block, ref, rtol):
    scale = np.max(np.abs(ref['force_dynamic']))
    np.testing.assert_allclose(block.deflection, ref['deflection'],
                               atol=rtol * np.max(np.abs(ref['deflection'])), rtol=0)
    np.testing.assert_allclose(block.force_dynamic, ref['force_dynamic'], atol=rtol * scale,
                               rtol=0)
    np.testing.assert_allclose(block.pair_force, ref['pair_force'], atol=rtol * scale, rtol=0)
    if ref['modal_q'].size:
        np.testing.assert_allclose(block.modal_q, ref['modal_q'],
                                   atol=rtol * np.max(np.abs(ref['modal_q'])), rtol=0)
    assert np.mean(block.contact == ref['contact']) > 0.995


def run_inputs(gearset, n, rpm, ripple=0.05, f_ripple=300.0, rate=50000.0):
    t = np.arange(1, n + 1) / rate
    torque = gearset.rating.torque * (1.0 + ripple * np.sin(2 * np.pi * f_ripple * t))
    return torque, np.full(n, rpm * math.pi / 30.0)


@pytest.mark.parametrize('backlash', [50e-6, 0.0])
def test_square_wave_pairs_equal_todays_kernel(gearset, backlash):
    # Through the mesh resonance (contact loss with backlash), STE and three modes with a
    # linear participation whose nodes are cell boundaries of the table: the same model.
    gs = gearset.with_model(stiffness_model='square_wave', backlash=backlash,
                            transmission_error=[1e-6, 0.3e-6])
    geom = pair_geometry(gs)
    ms = ModalSet(np.array([1631.48, 2500.0, 7000.0]), np.full(3, 0.02),
                  np.arange(16) / 16.0,
                  np.array([0.3 + 0.1 * np.cos(2 * np.pi * np.arange(16) / 16 + i)
                            for i in range(3)]), interpolation='linear')
    old = build_model(gs, modal=ms)
    table = square_wave_pairs(geom, iso_mesh_stiffness(gs, geom)).refined(ms.phase)
    new = with_pairs(old, table)
    n = 20000
    t = np.arange(1, n + 1) / old.internal_rate
    torque = gs.rating.torque * (1.0 + 0.05 * np.sin(2 * np.pi * 30 * t))
    speed = (5000.0 + 2000.0 * t / t[-1]) * math.pi / 30.0
    a = advance(old, DynamicsState(old), torque, speed)
    b = advance(new, DynamicsState(new), torque, speed)
    f_scale = np.max(np.abs(a.force_dynamic))
    np.testing.assert_allclose(b.deflection, a.deflection,
                               atol=1e-9 * np.max(np.abs(a.deflection)), rtol=0)
    np.testing.assert_allclose(b.force_dynamic, a.force_dynamic, atol=1e-9 * f_scale, rtol=0)
    # The modal force quadrature (degree 4 per piece) is the one approximation of both
    # kernels; they cut pieces differently (kinks integrated vs cells split): ~1e-8 apart.
    np.testing.assert_allclose(b.modal_q, a.modal_q, atol=2e-8 * np.max(np.abs(a.modal_q)),
                               rtol=0)
    np.testing.assert_allclose(b.pair_force.sum(axis=1), b.force_dynamic, rtol=1e-12,
                               atol=1e-9 * f_scale)
    # The resonance is reached: the force goes negative or the teeth separate.
    if backlash > 0.0:
        assert np.array_equal(a.contact, b.contact) and np.any(b.contact == 0)
    else:
        # Zero backlash: today's kernel says "drive" throughout; the pair model says back
        # flank wherever the flanks are pushed the other way (delta < 0).
        assert np.all(a.contact == 1)
        d = b.deflection - new.transmission_error(b.mesh_phase)
        assert np.any(d < 0.0)
        assert np.array_equal(b.contact == -1, d < 0.0)
        spring = b.force_dynamic - new.mesh_damping * b.deflection_rate
        assert np.all(spring[d < 0.0] <= 0.0) and np.all(spring[d > 0.0] >= 0.0)


def near_resonance_against_reference(gs, model):
    """Run 160 steps near the resonance (5800 rpm, torque ripple) against solve_ivp; return."""
    torque, speed = run_inputs(gs, 160, 5800.0, ripple=1.3, f_ripple=1500.0)
    st = DynamicsState(model)
    st.reset(torque=torque[0], phase=0.3)
    ref_state = DynamicsState(model)
    ref_state.reset(torque=torque[0], phase=0.3)
    block = advance(model, st, torque, speed)
    ref = solve_pair_reference(model, ref_state, torque, speed)
    compare(block, ref, 2e-8)
    return block


def test_relief_extended_contact_series_compliance_against_solve_ivp(gearset):
    # 3 slots, linear tip relief, tip-corner gaps, c_s, 20 um backlash, 3 modes driven by each
    # pair's force at its own participation: near the resonance with separations.
    gs = gearset.with_model(stiffness_model='square_wave', backlash=20e-6)
    table = relief_table(gs, series=1e-9)
    base = build_model(gs, modal=modes(3))
    model = with_pairs(base, table, synthetic_participation(table, 3))
    block = near_resonance_against_reference(gs, model)
    # The table's features are exercised: extended contact, entering/leaving pairs, loss.
    touching = np.abs(block.pair_force) > 0.0
    assert np.any(touching[:, 0]) and np.any(touching.sum(axis=1) == 1)
    assert np.any(block.contact == 0) and np.any(block.contact == -1)


@pytest.mark.parametrize('rate', [50000.0, 4000.0])
def test_quadratic_cells_against_solve_ivp(gearset, rate):
    # k and r quadratic inside wide cells (a step's pieces solved by their Taylor series),
    # series compliance, 20 um backlash, 3 modes, near the resonance; at 4 kHz (250 us steps)
    # a step is longer than the series' piece cap and is split into capped pieces.
    gs = gearset.with_model(stiffness_model='square_wave', backlash=20e-6, internal_rate=rate)
    table = quadratic_table(gs)
    assert np.ptp(table.stiffness, axis=-1).max() > 0.05 * table.stiffness.max()
    model = with_pairs(build_model(gs, modal=modes(3)), table, synthetic_participation(table, 3))
    assert (model._tables['hcap'] < model.dt) == (rate < 10000.0)
    torque, speed = run_inputs(gs, 160, 5800.0, ripple=1.3, f_ripple=1500.0, rate=rate)
    st = DynamicsState(model)
    st.reset(torque=torque[0], phase=0.3)
    ref_state = DynamicsState(model)
    ref_state.reset(torque=torque[0], phase=0.3)
    block = advance(model, st, torque, speed)
    # At 250 us steps through the resonance the reference itself moves by 1.6e-8 of the peak
    # between rtol 1e-10 and 1e-12 (measured), the kernel is within 2.7e-8 of the latter.
    compare(block, solve_pair_reference(model, ref_state, torque, speed),
            2e-8 if rate > 1e4 else 1e-7)
    assert np.any(block.contact == 0) and np.any(np.abs(block.pair_force[:, 0]) > 0.0)
    if rate < 1e4:
        # The series is exact: a 4x shorter piece cap gives the same trajectory to rounding.
        model._tables['hcap'] /= 4.0
        st = DynamicsState(model)
        st.reset(torque=torque[0], phase=0.3)
        short = advance(model, st, torque, speed)
        np.testing.assert_allclose(short.deflection, block.deflection, rtol=0,
                                   atol=1e-12 * np.max(np.abs(block.deflection)))


def test_ltca_table_many_modes_against_solve_ivp(gearset):
    # The loaded-tooth-contact table (many cells: pieces every step) with 22 modes, so the
    # pair kernel's loops over the modes run their vector code, near the resonance.
    from gear_twin.model.tooth_contact import pair_table

    gs = gearset.with_model(backlash=20e-6, n_modes=22)
    table = pair_table(gs, pair_geometry(gs))
    ms = ModalSet(np.linspace(1600.0, 9000.0, 22), np.full(22, 0.02), np.arange(8) / 8.0,
                  np.full((22, 8), 0.3))
    model = with_pairs(build_model(gs, modal=ms), table, synthetic_participation(table, 22))
    near_resonance_against_reference(gs, model)


def test_pairs_block_size_invariance_bit_identical(gearset):
    gs = gearset.with_model(stiffness_model='square_wave', backlash=20e-6,
                            transmission_error=[0.5e-6])
    table = relief_table(gs, series=1e-9)
    model = with_pairs(build_model(gs, modal=modes(3)), table,
                       synthetic_participation(table, 3))
    torque, speed = run_inputs(gs, 3000, 5800.0, ripple=0.3)
    one = advance(model, DynamicsState(model), torque, speed)
    st = DynamicsState(model)
    parts = [advance(model, st, torque[a:a + 7], speed[a:a + 7]) for a in range(0, 3000, 7)]
    for name in ('deflection', 'force_dynamic', 'pair_force', 'modal_q', 'contact',
                 'mesh_cycle'):
        assert np.array_equal(np.concatenate([getattr(p, name) for p in parts]),
                              getattr(one, name)), name


def test_static_start_and_quasi_static_load_sharing(gearset):
    # Started in the pair-model equilibrium and run slowly at constant torque, the pair
    # forces are the static load sharing of the table (1e-6 of the load) wherever the
    # ringing after a stiffness step at a cell boundary (k_j is constant per cell, so the
    # static deflection steps there) has decayed: 15 ms after the boundary (zeta 0.05 at
    # 4 kHz: e^-19). The damping force c x' of the slow change is ~1e-7 of the load here.
    gs = gearset.with_model(stiffness_model='square_wave', backlash=20e-6)
    table = relief_table(gs, series=1e-9)
    model = with_pairs(build_model(gs, modal=modes(3)), table,
                       synthetic_participation(table, 3))
    load = gs.rating.torque
    force = load / model.base_radius_pinion
    n = 100000
    speed = np.full(n, 2.0 * math.pi / 60.0 * 0.1)           # 0.1 rpm
    st = DynamicsState(model)
    st.reset(torque=load, phase=0.30)
    block = advance(model, st, np.full(n, load), speed)
    # At the samples: the exact static solution of the table.
    ph = block.mesh_phase[::50]
    static = np.array([table.pair_forces(table.static_deflection(force, p), p) for p in ph])
    cell = np.searchsorted(table.phase, ph, side='right') - 1
    since = (ph - table.phase[cell]) / (speed[0] * 38 / (2 * math.pi))      # s
    settled = (since > 0.015) | (cell == cell[0])
    np.testing.assert_allclose(block.pair_force[::50][settled], static[settled],
                               atol=1e-6 * force, rtol=0)
    assert np.count_nonzero(settled) > 500 and np.unique(cell).size >= 3
    # Load sharing changes over the run (a pair leaving through its relief).
    assert np.ptp(static[settled][:, 1]) > 0.1 * force
    # The first sample too: no start-up transient (same bound).
    assert abs(block.force_dynamic[0] - force) < 1e-6 * force
    # Modes start at their static response under the pair forces (they ring for longer
    # after a cell step: zeta 0.02 at 1.6 kHz, so only the start is checked).
    start = DynamicsState(model)
    start.reset(torque=load, phase=0.30)
    w2 = (2 * np.pi * model.modal.frequencies_hz) ** 2
    f0 = table.pair_forces(table.static_deflection(force, 0.30), 0.30)
    np.testing.assert_allclose(start.modal_q, f0 @ pair_participation_at(model, 0.30) / w2,
                               rtol=1e-12)
    np.testing.assert_allclose(start.modal_qd, 0.0, atol=1e-12 * np.max(np.abs(start.modal_q)))
    p = pair_participation_at(model, block.mesh_phase[0])
    np.testing.assert_allclose(block.modal_q[0], static[0] @ p / w2, rtol=1e-5)


def test_reset_negative_torque_starts_on_the_back_flank(gearset):
    gs = gearset.with_model(stiffness_model='square_wave', backlash=20e-6)
    table = relief_table(gs)
    model = with_pairs(build_model(gs), table)
    st = DynamicsState(model)
    st.reset(torque=-100.0, phase=0.4)
    assert st.contact == -1 and np.all(st.pair_states[np.isfinite(
        table.separation_at(0.4))] <= 0)
    block = advance(model, st, np.full(50, -100.0), np.full(50, 0.01))
    assert np.all(block.contact == -1)
    np.testing.assert_allclose(block.force_dynamic, -100.0 / model.base_radius_pinion,
                               rtol=1e-6)


def test_pair_model_rejects_separations_that_touch_both_flanks(gearset):
    gs = gearset.with_model(stiffness_model='square_wave', backlash=10e-6)
    table = relief_table(gs)
    r = np.array(table.separation)
    r[0, 1, 3] = -6e-6
    bad = PairTable(table.phase, table.stiffness, r, table.position, table.tooth_offset,
                    table.base_pitch, table.path_of_contact, 38, 65)
    with pytest.raises(ConfigError, match='MeshModel.pairs.separation'):
        with_pairs(build_model(gs), bad)
    with pytest.raises(ConfigError, match='MeshModel.pair_participation'):
        with_pairs(build_model(gs, modal=modes(2)), table, np.zeros((3, 2, 2, 2)))


def test_ltca_quasi_static_load_sharing_and_k_with_the_design_relief(gearset):
    # The gear set's own loaded-tooth-contact table (tooth_contact.pair_table, design tip
    # relief, backlash): at 0.1 rpm and the rated torque the pair forces equal the static
    # LTCA load sharing (tooth_contact.table_static, an independent solve of the same table)
    # within 1e-6 of the load wherever the ringing after a cell step has decayed (25 ms after
    # a cell boundary), and the dynamic factor stays within 1.05 of the static force.
    from gear_twin.model.tooth_contact import table_static

    gs = gearset.with_model(stiffness_model='ltca')
    model = build_model(gs)
    table = model.pairs
    load = gs.rating.torque
    force = load / model.base_radius_pinion
    w = 0.1 * math.pi / 30.0
    n = 400000
    st = DynamicsState(model)
    st.reset(torque=load, speed=w, phase=0.45)
    block = advance(model, st, np.full(n, load), np.full(n, w))
    idx = np.arange(0, n, 400)
    ph = block.mesh_phase[idx]
    cell = np.searchsorted(table.phase, ph, side='right') - 1
    since = (ph - table.phase[cell]) / (w * gs.pinion.teeth / (2 * math.pi))
    settled = (since > 0.025) | (cell == cell[0])
    # From phase 0.45 the run (half a mesh cycle) crosses 7 of the table's 11 cells.
    assert np.count_nonzero(settled) > 400 and np.unique(cell).size >= 6
    for i in idx[settled]:
        _, static = table_static(table, force, block.mesh_phase[i],
                                 cycle=int(block.mesh_cycle[i]))
        np.testing.assert_allclose(block.pair_force[i], static[0], atol=1e-6 * force, rtol=0)
    # Load sharing moves between the pairs over the run (not one pair throughout).
    assert np.ptp(block.pair_force[idx[settled]], axis=0).max() > 0.3 * force
    assert block.dynamic_factor.max() <= 1.05 and block.dynamic_factor.min() >= 0.95


def fe_like_basis(table, n_modes, nodes=13, seed=5, s_extra=()):
    """
    Return a basis stand-in (s_grid, participation (N, S, 2)) piecewise linear in s.

    Random values on `nodes` s nodes over the path of contact (plus s_extra): every node a
    kink, of both signs and of the size of the values (an FE participation's are milder).
    """
    from types import SimpleNamespace

    rng = np.random.default_rng(seed)
    s = np.unique(np.concatenate([np.linspace(0.0, table.path_of_contact, nodes), s_extra]))
    part = rng.uniform(0.1, 0.5, (n_modes, s.size, 2))
    return SimpleNamespace(s_grid=s, participation=part)


def kinked_model(gs, table, n_modes, basis):
    from gear_twin.model.dynamics import pair_participation_from_basis

    ms = ModalSet(np.array([1631.48, 2500.0, 7000.0, 11000.0][:n_modes]), np.full(n_modes, 0.02),
                  np.arange(8) / 8.0, np.full((n_modes, 8), 0.3))
    same, part, kinks = pair_participation_from_basis(table, basis, n_modes, tolerance=0.0)
    assert same is table                      # the stiffness table's cells: no cuts
    return with_pairs(build_model(gs, modal=ms), table, part, kinks), part, kinks


def participation_by_interp(table, basis, n_modes, phase):
    """P (J, N) at phase straight from the basis: np.interp at each slot's clipped position."""
    s = np.clip(table.position_at(phase), basis.s_grid[0], basis.s_grid[-1])
    tot = basis.participation.sum(axis=2)
    return np.stack([np.interp(s, basis.s_grid, tot[i]) for i in range(n_modes)], axis=-1)


@pytest.mark.parametrize('rate', [50000.0, 4000.0])
def test_participation_kinks_inside_cells_against_solve_ivp(gearset, rate):
    # An FE-like participation, piecewise linear in the contact position with a kink at every
    # basis node: each slot's position crosses nodes inside the 7 wide cells, so P has kinks
    # inside cells, which the kernel integrates exactly per pair (full steps and pieces; at
    # 4 kHz the fastest modes take the closed form of the kink integral). Against
    # solve_pair_reference, cut at every kink; near the resonance with contact loss.
    gs = gearset.with_model(stiffness_model='square_wave', backlash=20e-6, internal_rate=rate)
    table = quadratic_table(gs)
    n_modes = 4
    basis = fe_like_basis(table, n_modes)
    model, part, kinks = kinked_model(gs, table, n_modes, basis)
    assert model.pairs.n_cells == 7 and kinks.n_kinks >= 12
    assert np.unique(kinks.slot).size >= 2
    # The kinks and cell values are the basis's P exactly (np.interp at the positions).
    for ph in np.linspace(0.0, 1.0, 301, endpoint=False):
        ok = np.isfinite(table.separation_at(ph))
        np.testing.assert_allclose(pair_participation_at(model, ph)[ok],
                                   participation_by_interp(table, basis, n_modes, ph)[ok],
                                   rtol=0, atol=1e-13)
    # 160 steps at 50 kHz, 50 at 4 kHz (12.5 ms, ~45 mesh cycles: the reference is the cost).
    torque, speed = run_inputs(gs, 160 if rate > 1e4 else 50, 5800.0, ripple=1.3,
                               f_ripple=1500.0, rate=rate)
    runs = {}
    for name, m in (('kinks', model), ('cell lines', with_pairs(model, table, part))):
        st = DynamicsState(m)
        st.reset(torque=torque[0], phase=0.3)
        runs[name] = advance(m, st, torque, speed)
    ref_state = DynamicsState(model)
    ref_state.reset(torque=torque[0], phase=0.3)
    ref = solve_pair_reference(model, ref_state, torque, speed)
    # At 4 kHz the reference itself moves by 2.9e-8 of the peak force between rtol 1e-10 and
    # 1e-12; the kernel is within 4.7e-8 of the latter (measured; the mesh, which the modes
    # do not feed back into, sets it).
    compare(runs['kinks'], ref, 2e-8 if rate > 1e4 else 1e-7)
    # Without the kinks (each cell's line through its end values) the modes are visibly off:
    # the test sees the kink terms.
    peak = np.max(np.abs(ref['modal_q']))
    assert np.max(np.abs(runs['cell lines'].modal_q - ref['modal_q'])) > 1e-3 * peak
    assert np.any(runs['kinks'].contact == 0)


def test_participation_kinks_on_cell_boundaries_and_piece_starts(gearset):
    # Basis nodes exactly at the slots' positions on cell boundaries give no kink (the cell
    # lines hold them); kinks exactly at the phase where a step starts (the kernel's own
    # sample phases) are taken by the piece after them, never twice. Constant speed, 800 rpm:
    # full steps (the fast path) crossing kinks, against solve_pair_reference.
    gs = gearset.with_model(stiffness_model='square_wave', backlash=20e-6)
    table = quadratic_table(gs)
    n_modes = 3
    on_bounds = table.position[1, :, 0][(table.position[1, :, 0] > 0.0)
                                        & (table.position[1, :, 0] < table.path_of_contact)]
    basis = fe_like_basis(table, n_modes, nodes=4, s_extra=on_bounds)
    model, part, kinks = kinked_model(gs, table, n_modes, basis)
    assert not np.any(np.isin(kinks.phase, table.phase))
    torque = np.full(120, gs.rating.torque)
    speed = np.full(120, 800.0 * math.pi / 30.0)
    st = DynamicsState(model)
    st.reset(torque=torque[0], phase=0.02)
    probe = advance(model, st, torque, speed)
    # Kinks at sample phases of slot 1 (inside cells): a node at the position there.
    ph = probe.mesh_phase[[10, 47, 90]]
    s_at = table.position_at(ph)[:, 1]
    basis = fe_like_basis(table, n_modes, nodes=4, s_extra=np.concatenate([on_bounds, s_at]))
    model, part, kinks = kinked_model(gs, table, n_modes, basis)
    at_sample = kinks.slot == 1
    assert np.count_nonzero(np.isclose(kinks.phase[at_sample][:, None], ph[None, :],
                                       rtol=0, atol=1e-15)) == 3
    # The kink phases equal the kernel's piece starts to the last bit: force them to.
    kp = np.array(kinks.phase)
    for p in ph:
        kp[at_sample & np.isclose(kp, p, rtol=0, atol=1e-15)] = p
    from gear_twin.model.dynamics import PairKinks
    kinks = PairKinks(kinks.slot, kp, kinks.slope_change)
    model = with_pairs(model, table, part, kinks)
    st = DynamicsState(model)
    st.reset(torque=torque[0], phase=0.02)
    block = advance(model, st, torque, speed)
    assert np.all(np.isin(ph, block.mesh_phase))
    ref_state = DynamicsState(model)
    ref_state.reset(torque=torque[0], phase=0.02)
    compare(block, solve_pair_reference(model, ref_state, torque, speed), 2e-8)


def test_pair_kinks_rejected_with_a_clear_error(gearset):
    from gear_twin.model.dynamics import PairKinks

    gs = gearset.with_model(stiffness_model='square_wave')
    table = quadratic_table(gs)
    base = build_model(gs, modal=modes(2))
    part = synthetic_participation(table, 2)
    good = {'slot': [1, 1], 'phase': [0.05, 0.2], 'slope_change': np.ones((2, 2))}
    with_pairs(base, table, part, PairKinks(**good))
    for change, match in (({'phase': [0.2, 0.05]}, 'out of order'),
                          ({'phase': [0.05, 1.0]}, r'PairKinks.phase'),
                          ({'slot': [1, -1]}, r'PairKinks.slot'),
                          ({'slope_change': np.ones((2, 2)) * np.nan}, 'slope_change')):
        with pytest.raises(ConfigError, match=match):
            PairKinks(**{**good, **change})
    for kinks, participation, match in (
            (PairKinks(**{**good, 'phase': [0.05, table.phase[2]]}), part, 'cell boundary'),
            (PairKinks(**{**good, 'slot': [1, 3]}), part, r'pair_kinks.slot'),
            (PairKinks(**{**good, 'slope_change': np.ones((2, 3))}), part, '3 modes'),
            (PairKinks(**good), None, 'without pair_participation')):
        with pytest.raises(ConfigError, match=match):
            with_pairs(base, table, participation, kinks)


def test_linear_modal_set_nodes_inside_cells_are_kinks(gearset):
    # Without a per-pair participation a 'linear' ModalSet drives every pair: its nodes inside
    # the table's cells are kinks (pair_kinks), so the unrefined table gives the refined one's
    # result (cells cut at the nodes: P linear in every cell), to the modal quadrature.
    gs = gearset.with_model(stiffness_model='square_wave', backlash=20e-6,
                            transmission_error=[1e-6, 0.3e-6])
    geom = pair_geometry(gs)
    ms = ModalSet(np.array([1631.48, 2500.0, 7000.0]), np.full(3, 0.02), np.arange(16) / 16.0,
                  np.array([0.3 + 0.1 * np.cos(2 * np.pi * np.arange(16) / 16 + i)
                            for i in range(3)]), interpolation='linear')
    base = build_model(gs, modal=ms)
    square = square_wave_pairs(geom, iso_mesh_stiffness(gs, geom))
    coarse = with_pairs(base, square)
    fine = with_pairs(base, square.refined(ms.phase))
    from gear_twin.model.dynamics import pair_kinks
    assert pair_kinks(coarse).n_kinks > 10 and pair_kinks(fine).n_kinks == 0
    torque, speed = run_inputs(gs, 4000, 5800.0, ripple=0.3)
    a = advance(coarse, DynamicsState(coarse), torque, speed)
    b = advance(fine, DynamicsState(fine), torque, speed)
    np.testing.assert_allclose(a.deflection, b.deflection, rtol=0,
                               atol=1e-12 * np.max(np.abs(b.deflection)))
    np.testing.assert_allclose(a.modal_q, b.modal_q, rtol=0,
                               atol=2e-8 * np.max(np.abs(b.modal_q)))


@pytest.mark.parametrize('h_dt', [1.0, 0.37])
def test_kink_integral_against_quadrature(gearset, h_dt):
    # The pair kernel's kink term kappa fbar int_{s_k}^h e^{lambda (h - s)} (s - s_k) F(s) ds
    # (F the quartic through the piece's node forces) against scipy's quad, for modes in the
    # Taylor range (|lambda| h Y <= 2) and beyond it (the closed form), two kinks in a piece.
    from scipy.integrate import quad

    from gear_twin.model.dynamics import LOBATTO
    from gear_twin.model.pair_kernel import _modal_kinks

    freqs = np.array([900.0, 6000.0, 30000.0])
    ms = ModalSet(freqs, np.array([0.02, 0.05, 0.1]), np.arange(4) / 4.0, np.full((3, 4), 0.3))
    gs = gearset.with_model(stiffness_model='square_wave')
    model = with_pairs(build_model(gs, modal=ms), quadratic_table(gs))
    t = model._tables
    lam = t['lam_re'] + 1j * t['lam_im']
    dt = model.dt
    h = h_dt * dt
    fbar, w0 = 700.0, 0.011
    span = fbar * h
    coef = np.array([3.0, -1.0, 2.5, 0.7, -1.9])                 # F(sigma), sigma = s / h
    force = np.polyval(coef[::-1], LOBATTO)
    fjn = np.zeros((2, 5))
    fjn[1] = force                                              # pair 1
    uk = w0 + span * np.array([0.1, 0.8])                       # two kinks inside the piece
    kwt = np.array([[np.inf] * 3, [uk[0], uk[1], np.inf]])
    kapt = np.zeros((2, 3, 3))
    kapt[1, 0] = [1.0, -2.0, 0.5]
    kapt[1, 1] = [-0.3, 0.8, 1.2]
    er = np.zeros(3)                        # eta from zero: the increment is the kink terms
    ei = np.zeros(3)
    nd = t['tk2'].shape[0]
    _modal_kinks(1, 0, w0, span, h, dt, fbar, fjn, kwt, kapt, t['G'], t['tk2'], t['R'],
                 t['tk_n'], t['lam_re'], t['lam_im'], float(np.max(np.abs(lam))), np.empty(5),
                 np.empty(nd), np.empty(6), er, ei)
    # A full step: mode 3 beyond the Taylor range at the first kink (Y = 0.9); 0.37 dt: none.
    assert (np.max(np.abs(lam)) * h * 0.9 > 2.0) == (h_dt == 1.0)
    want = np.zeros(3, complex)
    for k in range(2):
        sk = (uk[k] - w0) / fbar
        for i in range(3):
            def f(s, part):
                v = np.exp(lam[i] * (h - s)) * (s - sk) * np.polyval(coef[::-1], s / h)
                return v.real if part == 0 else v.imag
            val = quad(f, sk, h, args=(0,), epsabs=0, epsrel=1e-13)[0] \
                + 1j * quad(f, sk, h, args=(1,), epsabs=0, epsrel=1e-13)[0]
            want[i] += kapt[1, k, i] * fbar * val
    np.testing.assert_allclose(er + 1j * ei, want, rtol=1e-12, atol=0)
