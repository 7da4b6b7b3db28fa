"""Per-pair stress and per-tooth damage of the pair model (stiffness_model ltca)."""

import dataclasses
import math

from gear_twin.model.dynamics import advance, DynamicsState
from gear_twin.model.fatigue import rainflow_cycles, SNCurve
from gear_twin.model.iso6336 import root_stress_per_newton
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.twin.twin import Twin
from gear_twin.twin.windows import window_values
import numpy as np
import pytest
from test_twin_fast import synthetic_basis


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path()).with_model(stiffness_model='ltca')


@pytest.fixture(scope='module')
def basis20(gearset):
    return synthetic_basis(gearset)


def slot_positions(twin, phase):
    """Independent contact positions: slot j at s = (phi - tooth_offset[j]) p_b."""
    off = twin.model.pairs.tooth_offset
    return (np.asarray(phase)[:, None] - off[None, :]) * twin.geom.base_pitch


def test_fe_root_stress_of_each_pair_from_its_own_load_quasi_static(gearset, basis20):
    # 0.5 rpm, rated torque, 20 body modes: the modal excess vanishes, so the root stress of
    # the loaded pinion / wheel tooth is the largest |F_j u_g(s_j)| over the pairs, with each
    # pair's own force and position (not the basis's load share of the total).
    twin = Twin(gearset, basis20)
    assert twin.pair_tables is not None and twin.pair_tables.n_modes == 20
    torque = gearset.rating.torque
    w = 0.5 * math.pi / 30.0
    n = 60000
    twin.reset(torque=torque, phase=0.1)
    state = DynamicsState(twin.model)
    state.reset(torque=torque, phase=0.1)
    blk = twin.advance(np.full(n, torque), np.full(n, w))
    dyn = advance(twin.model, state, np.full(n, torque), np.full(n, w))
    np.testing.assert_array_equal(dyn.force_dynamic, blk.force_dynamic)
    s = slot_positions(twin, dyn.mesh_phase)
    s_grid = np.asarray(basis20.s_grid)
    rsu = np.asarray(basis20.root_stress_unit)
    for g, got in ((0, blk.root_stress_pinion), (1, blk.root_stress_wheel)):
        sig = dyn.pair_force * np.interp(s, s_grid, rsu[:, g])
        pick = np.argmax(np.abs(sig), axis=1)
        expect = sig[np.arange(n), pick]
        np.testing.assert_allclose(got, expect, rtol=2e-5, atol=1e-6 * np.max(np.abs(expect)))
    # Two pairs share the load somewhere in the run, so per-pair loads matter.
    assert np.any(np.count_nonzero(dyn.pair_force > 0.05 * dyn.force_dynamic[:, None],
                                   axis=1) >= 2)
    # Hertz per pair: the largest sqrt(F_j E* / (pi b R(s_j))).
    mat = gearset.material
    e_star = mat.youngs_modulus / (2.0 * (1.0 - mat.poisson_ratio ** 2))
    b = gearset.pinion.face_width
    sc = np.clip(s, 0.0, twin.geom.path_of_contact)
    r1, r2 = twin.geom.roll_distance_pinion(sc), twin.geom.roll_distance_wheel(sc)
    hz = np.sqrt(np.abs(dyn.pair_force) * e_star / (math.pi * b * r1 * r2 / (r1 + r2)))
    np.testing.assert_allclose(blk.contact_stress, hz.max(axis=1), rtol=1e-4)


def test_damage_per_tooth_from_each_tooth_own_history(gearset):
    # ISO nominal root stress per newton at each pair's own position; every tooth's history
    # (the slot it occupies in each mesh cycle, zero while unloaded) rainflow-counted on its
    # own (ASTM E1049 with the residue as half cycles) and summed by Miner = the twin's damage
    # per tooth, for pinion and wheel, over three pinion revolutions in blocks of 500.
    gs = dataclasses.replace(gearset, material=dataclasses.replace(gearset.material,
                                                                   sigma_f_lim=30e6))
    twin = Twin(gs)
    torque, speed = gs.rating.torque, gs.rating.speed
    twin.reset(torque=torque)
    state = DynamicsState(twin.model)
    state.reset(torque=torque)
    n = int(round(3.0 * 2.0 * math.pi / speed * twin.rate))
    rip = torque * (1.0 + 0.3 * np.sin(np.arange(n) * 2 * math.pi * 37.0 / twin.rate))
    for a in range(0, n, 500):
        twin.advance(rip[a:a + 500], np.full(min(500, n - a), speed))
    dyn = advance(twin.model, state, rip, np.full(n, speed))
    s = slot_positions(twin, dyn.mesh_phase)
    m = dyn.mesh_cycle[:, None] + twin.model.pairs.tooth_offset[None, :]
    curve = SNCurve.from_material(gs.material)
    for g, z in enumerate((gs.pinion.teeth, gs.wheel.teeth)):
        unit = root_stress_per_newton(gs, np.clip(s, 0.0, twin.geom.path_of_contact).ravel(),
                                      twin.geom)[:, g].reshape(s.shape)
        sig = dyn.pair_force * unit
        teeth = np.mod(m, z)
        expect = np.zeros(z)
        from_rest = np.zeros(z, dtype=bool)
        for tooth in range(z):
            hist = sig[teeth == tooth]                     # row-major: time order
            if hist.size:
                r, mean, cnt = rainflow_cycles(hist)
                expect[tooth] = curve.damage(r, mean + 0.5 * r, cnt)
                from_rest[tooth] = hist[0] == 0.0
        got = twin.damage_per_tooth()[g]
        assert np.count_nonzero(expect) > 0.9 * z and np.count_nonzero(from_rest) > 0.9 * z
        # Teeth whose history starts unloaded (all but those in mesh at the reset, whose open
        # first half passage the streaming counter and rainflow_cycles treat differently);
        # 2e-4: the ISO unit stress is tabulated on 161 points along the path.
        np.testing.assert_allclose(got[from_rest], expect[from_rest], rtol=2e-4,
                                   atol=1e-9 * expect.max())


def test_pair_model_window_table_is_advance_plus_window_values(gearset):
    ref, fast = Twin(gearset), Twin(gearset)
    for t in (ref, fast):
        t.reset(torque=gearset.rating.torque)
    rt = gearset.rating.torque
    for n, rpm in ((150, 800.0), (1000, 6000.0), (50, 6000.0)):
        torque = rt * (1.0 + 0.5 * np.sin(np.arange(n) * 0.3))
        speed = np.full(n, rpm * math.pi / 30.0)
        block = ref.advance(torque, speed)
        got = fast.advance_windows(torque, speed, 50)
        np.testing.assert_array_equal(got.values, window_values(block, n // 50))
        assert got.warnings == block.warnings
    assert np.array_equal(ref.damage_per_tooth()[0], fast.damage_per_tooth()[0])
