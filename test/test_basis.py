"""Modal-basis file: validation on load, and a coarse gear-pair basis built end to end."""

from dataclasses import replace
import json
import math

from gear_twin.cli.precompute import main
from gear_twin.fe import basis as gb
from gear_twin.fe.precompute import build_basis
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import config_path
from gear_twin.model.tooth_contact import rated_normal_force
import numpy as np
import pytest

CONFIG = config_path('paper_gearset.yaml')


def _synthetic(gearset, n=3, s=5, p=8, v=6):
    """Return a small, valid ModalBasis (values arbitrary but consistent)."""
    rng = np.random.default_rng(0)
    return gb.ModalBasis(
        frequencies=np.array([1000.0, 1500.0, 2000.0])[:n], modal_damping=np.full(n, 0.02),
        mode_gear=np.array([0, 1, 0], dtype=np.int8)[:n], s_grid=np.linspace(0, 0.014, s),
        participation=rng.standard_normal((n, s, 2)), compliance=np.full((s, 2), 2e-9),
        cross_compliance=np.zeros((s, 2)), phase_grid=np.arange(p) / p,
        mesh_stiffness=np.full(p, 3e8), load_share=np.full((p, 2), 0.5),
        root_stress_unit=np.full((s, 2), 5e4), root_point=np.zeros((2, 3)),
        root_direction=np.eye(3)[:2], root_stress_modes=np.ones((n, 2)),
        surface_vertices=rng.standard_normal((v, 3)),
        surface_triangles=np.array([[0, 1, 2], [3, 4, 5]], dtype=np.int32),
        surface_vertex_gear=np.array([0, 0, 0, 1, 1, 1], dtype=np.int8),
        surface_mode_shapes=np.zeros((n, v, 3), dtype=np.float32),
        surface_vm_unit=np.zeros((s, 2, v), dtype=np.float32),
        format_version=gb.FORMAT_VERSION,
        config_hash=gb.fe_hash(gearset, 'coarse', 2, n, s), gearset_hash='x',
        software=json.dumps({'numpy': np.__version__}),
        mesh_stats=json.dumps({'preset': 'coarse', 'order': 2}),
        design_load=rated_normal_force(gearset))


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(CONFIG)


def _assert_rejected(path, *words):
    with pytest.raises(gb.BasisError) as err:
        gb.load_basis(path)
    msg = str(err.value)
    assert str(path) in msg
    assert 'gear_twin_precompute --config' in msg and f'--out {path}' in msg
    for w in words:
        assert w in msg, msg
    return msg


def test_round_trip_and_hash_check(tmp_path, gearset):
    b = _synthetic(gearset)
    path = tmp_path / 'b.npz'
    gb.save_basis(path, b)
    back = gb.load_basis(path, gearset.with_model(n_modes=3))
    np.testing.assert_array_equal(back.participation, b.participation)
    assert back.surface_triangles.dtype == np.int32
    # The gear set's modal damping replaces the stored one (not an FE result).
    other = replace(gearset, damping=replace(gearset.damping, modal_damping_ratio=0.05))
    np.testing.assert_allclose(gb.load_basis(path, other.with_model(n_modes=3)).modal_damping,
                               0.05)
    # A change the FE depends on (face width) is a hash mismatch.
    wider = replace(gearset, pinion=replace(gearset.pinion, face_width=0.03))
    with pytest.raises(gb.BasisError, match='config hash'):
        gb.load_basis(path, wider.with_model(n_modes=3))
    # Damping and model options do not change the FE hash.
    assert gb.fe_hash(other, 'coarse', 2) == gb.fe_hash(gearset, 'coarse', 2)
    assert gb.fe_hash(gearset.with_model(stiffness_model='tabulated'), 'coarse', 2) == \
        gb.fe_hash(gearset, 'coarse', 2)
    assert gb.fe_hash(gearset, 'paper', 2) != gb.fe_hash(gearset, 'coarse', 2)


def test_corrupt_truncated_and_inconsistent_files(tmp_path, gearset):
    path = tmp_path / 'b.npz'
    gb.save_basis(path, _synthetic(gearset))
    raw = path.read_bytes()
    trunc = tmp_path / 'trunc.npz'
    trunc.write_bytes(raw[:len(raw) // 2])
    _assert_rejected(trunc, 'corrupt or truncated')
    garbage = tmp_path / 'garbage.npz'
    garbage.write_bytes(b'not a zip file at all' * 10)
    _assert_rejected(garbage, 'corrupt or truncated')
    flipped = tmp_path / 'flipped.npz'
    data = bytearray(raw)
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)
    flipped.write_bytes(bytes(data))
    with pytest.raises(gb.BasisError):
        gb.load_basis(flipped)
    _assert_rejected(tmp_path / 'missing.npz', 'not found')
    # Arrays with NaN, a wrong shape, a missing key, an old version.
    arrays = dict(np.load(path, allow_pickle=False))
    for name, change, words in (
            ('compliance', lambda a: a * np.nan, ('non-finite', 'compliance')),
            ('participation', lambda a: a[:, :3], ('participation', 'disagrees')),
            ('format_version', lambda a: np.asarray(0), ('format_version 0',)),
            ('frequencies', lambda a: a[::-1].copy(), ('ascending',))):
        bad = dict(arrays)
        bad[name] = change(arrays[name])
        p = tmp_path / f'bad_{name}.npz'
        np.savez(p, **bad)
        _assert_rejected(p, *words)
    bad = dict(arrays)
    del bad['surface_vm_unit']
    p = tmp_path / 'bad_missing.npz'
    np.savez(p, **bad)
    _assert_rejected(p, 'missing', 'surface_vm_unit')
    # An object array would need pickle: refused, not executed.
    bad = dict(arrays)
    bad['software'] = np.array([{'x': 1}], dtype=object)
    p = tmp_path / 'bad_pickle.npz'
    np.savez(p, **bad)
    _assert_rejected(p, 'corrupt or truncated')


# ---------------------------------------------------------------------------------------------
# End to end on the coarse preset

@pytest.fixture(scope='module')
def coarse(gearset, tmp_path_factory):
    b, report = build_basis(gearset, 'coarse', 2, n_modes=8, config_path=str(CONFIG))
    path = tmp_path_factory.mktemp('basis') / 'coarse.npz'
    gb.save_basis(path, b)
    return b, report, path


def _iso_mesh_stiffness(gearset, geom):
    """ISO 6336-1 c' and c_gamma_alpha totals (N/m): the project's module, else the formula."""
    try:
        from gear_twin.model.mesh_stiffness import iso_mesh_stiffness
        iso = iso_mesh_stiffness(gearset)
        return iso.single, iso.mesh
    except ImportError:
        z1, z2 = gearset.pinion.teeth, gearset.wheel.teeth
        q = 0.04723 + 0.15551 / z1 + 0.25791 / z2          # x1 = x2 = 0 (mm um / N)
        c1 = 0.8 / q * 1e9 * gearset.pinion.face_width       # C_M = 0.8, C_R = C_B = 1
        return c1, c1 * (0.75 * geom.contact_ratio + 0.25)


def test_coarse_basis_end_to_end(coarse, gearset):
    b, report, path = coarse
    geom = pair_geometry(gearset)
    loaded = gb.load_basis(path, gearset.with_model(n_modes=8), preset='coarse', order=2)
    assert loaded.n_modes == 8
    # the full-ring path records the load of its curve too (and the file keeps it)
    assert b.design_load == pytest.approx(rated_normal_force(gearset, geom), rel=1e-15)
    assert loaded.design_load == b.design_load
    np.testing.assert_array_equal(loaded.mesh_stiffness, b.mesh_stiffness)
    assert np.all(np.diff(b.frequencies) >= 0.0) and 500.0 < b.frequencies[0] < 20000.0
    assert report['residual_mass'] < 1e-9 and report['residual_stiffness'] < 1e-8
    # Mass of the meshed pair against the blank mass of the geometry module (teeth included).
    np.testing.assert_allclose(report['mass'], geom.pinion.mass + geom.wheel.mass, rtol=0.01)
    # Compliance grows towards each gear's tip: pinion tip at s = g_alpha, wheel tip at s = 0.
    assert b.compliance[-1, 0] > 1.5 * b.compliance[0, 0]
    assert b.compliance[0, 1] > 1.5 * b.compliance[-1, 1]
    # FE vs ISO 6336-1. The FE gear is fixed at a small bore (rim/body torsion included), so it
    # is softer than ISO's c' (a standard solid blank, C_M = 0.8): band 0.6 .. 1.15.
    single_iso, mesh_iso = _iso_mesh_stiffness(gearset, geom)
    single = b.mesh_stiffness[~geom.double_contact(b.phase_grid)].max()
    assert 0.6 < single / single_iso < 1.15, (single, single_iso)
    assert 0.45 < b.mesh_stiffness.mean() / mesh_iso < 1.15, (b.mesh_stiffness.mean(), mesh_iso)
    # Load sharing: both pairs in double contact, and one carries all in single contact.
    dbl = geom.double_contact(b.phase_grid)
    np.testing.assert_allclose(b.load_share.sum(axis=1), 1.0, rtol=1e-12)
    assert np.all(b.load_share[dbl] > 0.2) and np.all(b.load_share[~dbl, 0] == 1.0)
    # Root stress per newton against the ISO 6336-3 nominal root stress at the tip load
    # (method B, Y_F Y_S ~ 4.0-4.6 for 38 teeth), within the FE's coarse-mesh band.
    sigma_nominal = 1.0 / (gearset.pinion.face_width * gearset.pinion.module) \
        * math.cos(geom.working_pressure_angle)
    ratio = b.root_stress_unit[-1, 0] / sigma_nominal
    assert 2.5 < ratio < 6.0, ratio
    assert np.all(np.isfinite(b.surface_vm_unit)) and b.surface_vm_unit.max() > 0.0


def test_precompute_cli_uses_cache(coarse, capsys):
    b, report, path = coarse
    rc = main(['--config', str(CONFIG), '--out', str(path), '--preset', 'coarse',
               '--modes', '8', '--quiet'])
    out = capsys.readouterr().out
    assert rc == 0
    assert 'up to date' in out and '1631.48' in out
    assert f'{b.frequencies[0]:.2f}' in out
