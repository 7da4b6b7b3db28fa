"""
An FE basis used with a gear set rated at another load than the one its curve was built at.

The basis's ``tabulated`` mesh-stiffness curve and its load shares are the FE compliance with the
load-dependent flank contact at the rated normal force of the config at build time
(``design_load``); the FE hash leaves the rating out, so the same file serves every rating. The
independent reference of every check is a second basis built by the precompute directly at the
other load (cyclic, coarse, order 1: ~2 s per basis).
"""

from dataclasses import replace
import logging
import math

from gear_twin.fe import basis as gb
from gear_twin.fe.cyclic_precompute import build_cyclic_basis
from gear_twin.model import mesh_stiffness as ms
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import config_path
from gear_twin.model.stress import basis_tables, von_mises_field
from gear_twin.model.tooth_contact import LineContact, rated_normal_force
from gear_twin.twin.twin import modal_set_from_basis, Twin
import numpy as np
import pytest

CONFIG = config_path('paper_gearset.yaml')
N_MODES = 2
POWER_B = 3000.0            # W: 0.4 x the paper's 7.5 kW
LOGGER = 'gear_twin.model.mesh_stiffness'


@pytest.fixture(scope='module')
def sets():
    """Return (gear set A: the paper's rating, gear set B: POWER_B), both tabulated."""
    a = load_gearset(CONFIG).with_model(stiffness_model='tabulated', n_modes=N_MODES)
    return a, replace(a, rating=replace(a.rating, power=POWER_B))


@pytest.fixture(scope='module')
def bases(sets):
    """Return the bases built by the precompute at load A and, directly, at load B."""
    return tuple(build_cyclic_basis(g, 'coarse', 1, N_MODES, config_path=str(CONFIG))[0]
                 for g in sets)


@pytest.fixture()
def log(caplog, monkeypatch):
    """Capture the warnings of basis_at_rated_load, with its once-only memory emptied."""
    monkeypatch.setattr(ms, '_NOTED', set())
    caplog.set_level(logging.WARNING, logger=LOGGER)
    return caplog


def _notes(caplog):
    return [r.getMessage() for r in caplog.records if r.name == LOGGER]


def _assert_same_tables(gearset, basis, reference):
    """Stress tables of gearset from basis equal those from reference to 1e-10 (relative)."""
    want = basis_tables(gearset, reference).table
    np.testing.assert_allclose(basis_tables(gearset, basis).table, want, rtol=1e-10,
                               atol=1e-10 * np.max(np.abs(want)))


def test_the_basis_records_the_load_of_its_curve(sets, bases):
    for g, b in zip(sets, bases):
        w = rated_normal_force(g)
        assert b.design_load == pytest.approx(w, rel=1e-15)
        assert b.stats()['mesh_stiffness_load'] == b.design_load
    # the rating is no FE input: same hash, the same FE arrays bit for bit
    a, b = bases
    assert a.config_hash == b.config_hash
    for name in ('compliance', 'cross_compliance', 's_grid', 'participation'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_a_basis_at_load_a_gives_the_curve_at_load_b(sets, bases, log):
    (_, gs_b), (a, b) = sets, bases
    geom = pair_geometry(gs_b)
    w_b = rated_normal_force(gs_b, geom)
    moved = ms.basis_at_rated_load(gs_b, a, geom)
    assert moved.design_load == w_b
    np.testing.assert_array_equal(moved.phase_grid, b.phase_grid)
    np.testing.assert_allclose(moved.mesh_stiffness, b.mesh_stiffness, rtol=1e-10, atol=0)
    np.testing.assert_allclose(moved.load_share, b.load_share, rtol=0, atol=1e-10)
    # Independent of both precompute routes: the fixed point at load B, each grid position's
    # contact compliance at its own share of F_bn(B) in compliance_curve.
    s_g, pb = b.s_grid, geom.base_pitch
    share = np.where(s_g < pb, np.interp(s_g / pb, moved.phase_grid, moved.load_share[:, 0]),
                     np.interp(s_g / pb - 1.0, moved.phase_grid, moved.load_share[:, 1]))
    contact = LineContact.of(gs_b, geom).compliance(s_g, w_b * np.maximum(share, 0.05))
    again = ms.compliance_curve(s_g, b.compliance, b.cross_compliance, pb,
                                geom.path_of_contact, contact)
    np.testing.assert_allclose(moved.mesh_stiffness, again.stiffness, rtol=1e-10)
    np.testing.assert_allclose(moved.load_share, again.load_share, rtol=0, atol=1e-10)
    # What the stale curve would have been: at 0.4 x the load the flank contact is softer,
    # mean stiffness 2.05 % lower, up to 2.9 % at one phase, load shares 0.0044 apart.
    assert a.mesh_stiffness.mean() / b.mesh_stiffness.mean() - 1.0 == pytest.approx(
        0.0205, abs=0.001)
    assert np.max(np.abs(a.mesh_stiffness / b.mesh_stiffness - 1.0)) > 0.025
    assert np.max(np.abs(a.load_share - b.load_share)) > 0.004
    # said once, with both loads
    ms.basis_at_rated_load(gs_b, a, geom)
    notes = _notes(log)
    assert len(notes) == 1, notes
    assert f'{a.design_load:.6g} N' in notes[0] and f'F_bn = {w_b:.6g} N' in notes[0]


def test_every_user_of_the_curve_sees_load_b(sets, bases, log):
    (_, gs_b), (a, b) = sets, bases
    geom = pair_geometry(gs_b)
    iso = ms.iso_mesh_stiffness(gs_b, geom)
    np.testing.assert_allclose(ms.mesh_stiffness_curve(gs_b, geom, iso, a).stiffness,
                               b.mesh_stiffness, rtol=1e-10, atol=0)
    _assert_same_tables(gs_b, a, b)
    for ph in (0.05, 0.9):
        np.testing.assert_allclose(von_mises_field(gs_b, a, ph, 1e3),
                                   von_mises_field(gs_b, b, ph, 1e3), rtol=1e-6)
    one, two = modal_set_from_basis(gs_b, a, geom), modal_set_from_basis(gs_b, b, geom)
    np.testing.assert_array_equal(one.phase, two.phase)
    np.testing.assert_allclose(one.participation, two.participation, rtol=1e-10,
                               atol=1e-10 * np.max(np.abs(two.participation)))
    twin = Twin(gs_b, a)
    assert twin.basis.design_load == b.design_load
    np.testing.assert_allclose(twin.model.stiffness.stiffness, Twin(gs_b, b).model.stiffness
                               .stiffness, rtol=1e-10)
    # one warning for all of these users of the same basis and loads
    assert len(_notes(log)) == 1, _notes(log)


def test_the_same_load_is_bit_identical_and_silent(sets, bases, log):
    (gs_a, _), (a, _) = sets, bases
    geom = pair_geometry(gs_a)
    assert ms.basis_at_rated_load(gs_a, a, geom) is a
    curve = ms.mesh_stiffness_curve(gs_a, geom, None, a)
    np.testing.assert_array_equal(curve.stiffness, a.mesh_stiffness)
    np.testing.assert_array_equal(curve.phase, a.phase_grid)
    assert Twin(gs_a, a).basis is a
    assert ms.basis_at_rated_load(gs_a, None) is None
    assert _notes(log) == []


def test_an_old_file_without_design_load(sets, bases, tmp_path, log):
    (gs_a, gs_b), (a, b) = sets, bases
    path = tmp_path / 'a.npz'
    gb.save_basis(path, a)
    assert gb.load_basis(path).design_load == a.design_load          # round trip, exact
    old = dict(np.load(path, allow_pickle=False))
    del old['design_load']
    old_path = tmp_path / 'old.npz'
    np.savez_compressed(old_path, **old)
    raw = gb.load_basis(old_path)
    assert math.isnan(raw.design_load)
    np.testing.assert_array_equal(raw.mesh_stiffness, a.mesh_stiffness)   # the file, as is
    # With a gear set the curve is recomputed at its load, never taken as it: at load B ...
    at_b = gb.load_basis(old_path, gs_b, config='cfg.yaml')
    assert at_b.design_load == b.design_load
    np.testing.assert_allclose(at_b.mesh_stiffness, b.mesh_stiffness, rtol=1e-10, atol=0)
    np.testing.assert_allclose(at_b.load_share, b.load_share, rtol=0, atol=1e-10)
    # ... and at its own load A, the stored numbers to rounding.
    at_a = gb.load_basis(old_path, gs_a, config='cfg.yaml')
    np.testing.assert_allclose(at_a.mesh_stiffness, a.mesh_stiffness, rtol=1e-12, atol=0)
    np.testing.assert_allclose(at_a.load_share, a.load_share, rtol=0, atol=1e-12)
    notes = _notes(log)
    assert len(notes) == 2, notes
    for note in notes:
        assert str(old_path) in note and 'no design_load' in note
        assert f'gear_twin_precompute --config cfg.yaml --out {old_path} --force' in note
    # Loaded without a gear set (NaN: unknown), the model layer recomputes on use.
    _assert_same_tables(gs_b, raw, b)


@pytest.mark.parametrize('value, words', [
    (np.asarray(-5.0), ('design_load = -5.0', 'must be > 0')),
    (np.asarray(np.inf), ('design_load = inf',)),
    (np.ones(3), ('design_load must be one number',)),
])
def test_a_bad_design_load_is_rejected(bases, tmp_path, value, words):
    path = tmp_path / 'a.npz'
    gb.save_basis(path, bases[0])
    data = dict(np.load(path, allow_pickle=False))
    data['design_load'] = value
    bad = tmp_path / 'bad.npz'
    np.savez(bad, **data)
    with pytest.raises(gb.BasisError) as err:
        gb.load_basis(bad)
    msg = str(err.value)
    assert str(bad) in msg and 'gear_twin_precompute --config' in msg
    for w in words:
        assert w in msg, msg
    with pytest.raises(gb.BasisError, match='design_load'):
        gb.save_basis(tmp_path / 'x.npz', replace(bases[0], design_load=-1.0))
