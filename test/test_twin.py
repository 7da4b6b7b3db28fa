"""The Twin: ISO fallback against ISO 6336, FE basis with real dynamics, fatigue, warnings."""

import dataclasses
import math

from gear_twin.model.dynamics import advance as dyn_advance, DynamicsState
from gear_twin.model.fatigue import SNCurve
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.iso6336 import rate_gearset
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.model.stress import estimate
from gear_twin.twin.twin import Twin, TwinBlock
import numpy as np
import pytest
from test_stress import beam_basis

RATED_SPEED = 800.0 * math.pi / 30.0


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


def _run(twin, torque, speed, n, block=None):
    block = block or n
    out = []
    for k in range(0, n, block):
        m = min(block, n - k)
        out.append(twin.advance(np.full(m, torque), np.full(m, speed)))
    return out


def _cat(blocks, name):
    return np.concatenate([getattr(b, name) for b in blocks])


def test_iso_fallback_constant_stiffness_matches_iso_nominal(gearset):
    gs = gearset.with_model(stiffness_model='constant')
    twin = Twin(gs)
    assert twin.stress_source == 'iso'
    torque = gs.rating.torque
    twin.reset(torque=torque)
    blocks = _run(twin, torque, RATED_SPEED, 2000)
    b = blocks[0]
    assert isinstance(b, TwinBlock) and len(b) == 2000
    rating = rate_gearset(gs)
    np.testing.assert_allclose(b.dynamic_factor, 1.0, atol=1e-6)
    # Max over the mesh cycles of the loaded-tooth root stress = ISO sigma_F0 (method B).
    assert b.root_stress_pinion.max() == pytest.approx(rating.sigma_f0[0], rel=2e-3)
    assert b.root_stress_wheel.max() == pytest.approx(rating.sigma_f0[1], rel=2e-3)
    # Hertz in single contact at the inner point B of the pinion = Z_B sigma_H0 / Z_eps.
    assert b.contact_stress.max() == pytest.approx(
        rating.z_b * rating.sigma_h0 / rating.z_eps, rel=2e-3)
    assert b.t[0] == pytest.approx(twin.dt) and twin.t == pytest.approx(2000 * twin.dt)


def test_many_small_blocks_equal_one_big_block(gearset):
    gs = dataclasses.replace(gearset, material=dataclasses.replace(gearset.material,
                                                                   sigma_f_lim=30e6))
    a, b = Twin(gs), Twin(gs)
    one = _run(a, gs.rating.torque, RATED_SPEED, 6000)
    many = _run(b, gs.rating.torque, RATED_SPEED, 6000, block=137)
    for name in ('root_stress_pinion', 'root_stress_wheel', 'contact_stress', 'force_dynamic'):
        np.testing.assert_allclose(_cat(many, name), _cat(one, name), rtol=1e-9, atol=1e-6)
    assert many[-1].damage_pinion == pytest.approx(one[-1].damage_pinion, rel=1e-9)
    assert many[-1].damage_wheel == pytest.approx(one[-1].damage_wheel, rel=1e-9)
    assert one[-1].damage_pinion > 0.0


def test_fatigue_each_tooth_one_pulsating_cycle_per_revolution(gearset):
    # Low sigma_Flim so that the nominal root stress is above the knee and damage is finite.
    gs = dataclasses.replace(gearset.with_model(stiffness_model='constant'),
                             material=dataclasses.replace(gearset.material, sigma_f_lim=30e6))
    twin = Twin(gs)
    torque = gs.rating.torque
    twin.reset(torque=torque)
    z1 = gs.pinion.teeth
    n = int(round(3.0 * 2.0 * math.pi / RATED_SPEED * twin.rate))   # three revolutions
    blocks = _run(twin, torque, RATED_SPEED, n, block=500)
    phase = _cat(blocks, 'mesh_phase')
    root = _cat(blocks, 'root_stress_pinion')
    # Independent bookkeeping: mesh cycle c is the single-contact passage of tooth c mod z1;
    # its peak is the max of the loaded-tooth stress over that cycle. Each tooth history is
    # 0 -> peak -> (half load on the way out) -> 0 once per revolution, so Miner gives one
    # pulsating cycle per completed passage and a half cycle for the last, open one.
    cycle = np.concatenate([[0], np.cumsum(phase[1:] < phase[:-1])])
    curve = SNCurve.from_material(gs.material)
    expect = np.zeros(z1)
    last = {}
    for c in range(cycle[-1]):                       # complete mesh cycles only
        peak = root[cycle == c].max()
        tooth = c % z1
        if tooth in last:
            expect[tooth] += 1.0 / curve.cycles_to_failure(last[tooth])
        last[tooth] = peak
    for tooth, peak in last.items():
        expect[tooth] += 0.5 / curve.cycles_to_failure(peak)
    d_p, d_w = twin.damage_per_tooth()
    rating = rate_gearset(gs)
    n_p = curve.cycles_to_failure(rating.sigma_f0[0])
    assert np.median(expect) * n_p == pytest.approx(2.5, rel=0.1)
    full = np.array([t for t in range(z1) if t in last and cycle[-1] - 1 - t >= 2 * z1])
    # Lower bound: the passages; above it only the small sub-cycle (half load near the tip)
    # and the broken last down-going half cycle, together < 8 % of one cycle.
    assert np.all(d_p[full] >= expect[full] * (1.0 - 1e-9))
    assert np.all(d_p[full] <= expect[full] + 0.08 / n_p)
    assert blocks[-1].damage_pinion == pytest.approx(d_p.max(), rel=1e-12)
    # The wheel turns 38/65 as fast: 114 mesh cycles pass teeth 0..48 twice and the rest
    # once. A wheel tooth's stress falls monotonically after its peak (the load moves towards
    # its root), so even the open last passage counts as one whole cycle.
    n_w = curve.cycles_to_failure(rating.sigma_f0[1])
    z2 = gs.wheel.teeth
    tooth = np.arange(z2)
    passes = np.where(tooth < cycle[-1] - z2, 2.0, 1.0)
    whole = tooth != cycle[-1] - z2                   # that tooth is in its second passage now
    np.testing.assert_allclose((d_w * n_w)[whole], passes[whole], rtol=0.1)
    assert np.isfinite(blocks[-1].life_remaining_pinion)
    assert blocks[-1].life_remaining_pinion > 0.0


def test_fe_basis_with_real_dynamics_slow_load_gives_static_fe_stress(gearset):
    gs = gearset.with_model(stiffness_model='constant', n_modes=8)
    basis, a_of, p = beam_basis(gs, n_keep=4)
    twin = Twin(gs, basis)
    assert twin.stress_source == 'fe' and twin.model.n_modes == 8
    geom = pair_geometry(gs)
    speed = 0.5                                    # rad/s: mesh frequency 3 Hz << modes
    n = 4000
    torque = gs.rating.torque * (1.15 - 0.15 * np.cos(np.linspace(0.0, math.pi, n)))  # C1 ramp
    # From phase 0, right at the load-share step where a pair enters (P steps there): static
    # from the first sample, no start-up transient (P splined on the grid gave 3.7 % here).
    twin.reset(torque=torque[0], phase=0.0)
    blk = twin.advance(torque, np.full(n, speed))
    # Static FE root stress of the loaded pinion tooth under the current force and share.
    ph = blk.mesh_phase
    s0 = ph * geom.base_pitch
    share = np.where(geom.double_contact(ph), 0.5, 1.0)
    s1 = (ph + 1.0) * geom.base_pitch
    unit = 6.0 / (p['width'] * p['height'] ** 2)
    sig0 = share * blk.force_dynamic * unit * a_of[0](s0)
    sig1 = np.where(geom.double_contact(ph), 0.5 * blk.force_dynamic * unit * a_of[0](s1), 0.0)
    static = np.where(np.abs(sig0) >= np.abs(sig1), sig0, sig1)
    err = np.max(np.abs(blk.root_stress_pinion / static - 1.0))
    assert err < 2e-4, err
    # The same block through dynamics + stress by hand: the modal part is active (q != 0) and
    # mode displacement alone would be far off, the mode-acceleration form is not.
    state = DynamicsState(twin.model)
    state.reset(torque=torque[0], phase=0.0)
    dyn = dyn_advance(twin.model, state, torque, np.full(n, speed))
    assert np.max(np.abs(dyn.modal_q)) > 0.0
    md = dyn.modal_q @ basis.root_stress_modes[:8, 0]
    assert np.max(np.abs(md - static)) / np.max(static) > 0.01
    ma = estimate(twin.tables, dyn.mesh_phase, dyn.force_dynamic, dyn.modal_q).root_pinion
    np.testing.assert_allclose(ma, blk.root_stress_pinion, rtol=1e-12)


def test_resonance_warning_onset_only(gearset):
    twin = Twin(gearset)
    f_mode = twin.modes[0].frequency
    speed = 2.0 * math.pi * f_mode / (2 * gearset.pinion.teeth)   # 2 x f_z on the mesh mode
    twin.reset(torque=gearset.rating.torque)
    first = twin.advance(np.full(200, gearset.rating.torque), np.full(200, speed))
    assert any('resonance' in w and '2 x mesh frequency' in w for w in first.warnings)
    second = twin.advance(np.full(200, gearset.rating.torque), np.full(200, speed))
    assert not any('resonance' in w for w in second.warnings)
    assert any('resonance' in w for w in twin.active_warnings)
    assert np.all(np.isfinite(second.root_stress_pinion))


def test_bad_input_rejected_state_untouched_and_reset(gearset):
    twin = Twin(gearset)
    twin.advance(np.full(10, 50.0), np.full(10, 50.0))
    t = twin.t
    with pytest.raises(ValueError, match='finite'):
        twin.advance(np.array([50.0, np.nan]), np.array([50.0, 50.0]))
    with pytest.raises(ValueError, match='speed'):
        twin.advance(np.array([50.0]), np.array([-1.0]))
    with pytest.raises(ValueError, match='same length'):
        twin.advance(np.array([50.0]), np.array([50.0, 50.0]))
    assert twin.t == t
    empty = twin.advance(np.zeros(0), np.zeros(0))
    assert len(empty) == 0
    twin.reset()
    assert twin.t == 0.0 and twin.fatigue[0].damage == 0.0
    zero = twin.advance(np.zeros(100), np.zeros(100))
    np.testing.assert_allclose(zero.root_stress_pinion, 0.0, atol=1e-9)
    np.testing.assert_allclose(zero.dynamic_factor, 1.0)
    assert np.all(zero.low_load)
    assert twin.campbell().harmonic_frequencies.shape == (301, 4)
