"""FE model updating: synthetic recovery, identifiability, pairing, calibrated YAML, CLI."""

from gear_twin.cli import calibrate as cli
from gear_twin.fe import calibrate as cal
from gear_twin.fe import sensitivity as sens
from gear_twin.fe.mesh import mesh_single_gear, MeshSize
from gear_twin.model.params import Gear, GearSet, load_gearset, Web
import numpy as np
import pytest
import yaml

# a small, cheap mesh (tests only): the fit machinery is the same as on the presets
TINY = MeshSize(tooth=3.0, body=7.0, fine=2.0, n_fillet=6, n_flank=8)
WEB = Web(hub_radius=0.014, rim_radius=0.024, thickness=0.006)
GS = GearSet(pinion=Gear(teeth=19, module=0.002, face_width=0.016, bore_radius=0.006),
             wheel=Gear(teeth=31, module=0.002, face_width=0.016, bore_radius=0.008, web=WEB))
FREE = [sens.Parameter('wheel', 'face_width'), sens.Parameter('wheel', 'web_thickness'),
        sens.Parameter('pinion', 'face_width')]
TRUE = (0.0150, 0.0054)
LABELS = ['wheel/axial/1ND/1a', 'wheel/torsion/0ND/1', 'wheel/axial/0ND/1',
          'wheel/axial/2ND/1a']


def _measured_from(gearset, labels):
    """Return the 'measurement': a fresh mesh of the true blank (not the fit's mesh)."""
    m = mesh_single_gear(gearset, 'wheel', sizes=TINY, order=2)
    r = sens.solve_morphed(m, gearset, gearset, [], 8, gears=('wheel',), derivatives=False,
                           solver='scipy')
    f = {c['label']: fr for c, fr in zip(r.classes, r.frequencies)}
    return [cal.Measured(float(f[lab]), lab) for lab in labels]


@pytest.fixture(scope='module')
def recovery(tmp_path_factory):
    true = sens.with_values(GS, FREE[:2], TRUE)
    measured = _measured_from(true, LABELS)
    cache = tmp_path_factory.mktemp('cache')
    # remesh_passes=0: the tiny mesh's own noise between two meshes (~0.6 %) would blur a
    # 1 % check; the 'measurement' comes from a different mesh (of the true blank) all the same
    res = cal.calibrate(GS, measured, FREE, preset=TINY, order=2, cache_dir=cache,
                        labels=LABELS, remesh_passes=0, n_modes=7, ftol=1e-6)
    return res, measured, cache


@pytest.mark.slow
def test_synthetic_recovery(recovery):
    """Frequencies of a known blank (8 % / 10 % from the start) give it back within 1 %."""
    res, measured, _ = recovery
    np.testing.assert_allclose(res.values[:2], TRUE, rtol=1e-2)
    assert np.all(np.abs(res.start_values[:2] / np.array(TRUE) - 1.0) > 0.05)
    assert res.max_residual_pct < 1.5      # a fresh tiny mesh of the fit (its own noise)
    assert res.identifiable[:2] == [True, True]
    assert np.all(np.isfinite(res.std[:2])) and np.all(res.std[:2] < 0.05 * res.values[:2])
    # the pinion's face width moves none of the (wheel) modes: reported, not invented
    assert res.identifiable[2] is False and not np.isfinite(res.std[2])
    assert res.values[2] == pytest.approx(GS.pinion.face_width)
    lines = cal.report_lines(res)
    assert any('pinion.face_width' in ln and 'NOT identifiable' in ln for ln in lines)
    assert res.fe_solves >= 4 and len(res.passes) == 1


@pytest.mark.slow
def test_solve_cache_reused(recovery):
    res, measured, cache = recovery
    files = sorted(cache.glob('solve_*.npz'))
    assert len(files) == res.fe_solves
    with np.load(files[0], allow_pickle=False) as d:
        assert set(d.files) >= {'omega2', 'd_frequency', 'classes'}
    again = cal.calibrate(GS, measured, FREE, preset=TINY, order=2, cache_dir=cache,
                          labels=LABELS, remesh_passes=0, n_modes=7, ftol=1e-6)
    assert again.fe_solves == 0 and again.cache_hits > 0      # meshing only, no solve
    np.testing.assert_allclose(again.values, res.values, rtol=1e-12)


def test_uncertainty_flags_a_rank_deficient_pair():
    """Two measured members of one pair and two parameters: one combination is undetermined."""
    jac = np.array([[2.0, 1.0], [2.0, 1.0]])
    std, corr, sv, null = cal._uncertainty(jac, np.array([1.0, 1.0]))
    assert np.all(null) and np.all(~np.isfinite(std))
    jac = np.array([[2.0, 1.0], [1.0, 2.0], [0.0, 0.0]])
    std, corr, sv, null = cal._uncertainty(jac, np.array([1.0, 1.0]))
    cov = np.linalg.inv(jac.T @ jac)
    np.testing.assert_allclose(std, np.sqrt(np.diag(cov)), rtol=1e-12)
    np.testing.assert_allclose(corr[0, 1], cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1]))
    np.testing.assert_allclose(sv, [3.0, 1.0], rtol=1e-12)
    assert not null.any()


def test_parsing_and_bounds():
    ms = cal.parse_measured('1631.48, 1650.80=wheel/axial/1ND/1b')
    assert [m.frequency for m in ms] == [1631.48, 1650.80]
    assert ms[1].label == 'wheel/axial/1ND/1b'
    with pytest.raises(cal.CalibrationError, match='not a frequency in Hz'):
        cal.parse_measured('16x')
    with pytest.raises(cal.CalibrationError, match=r'label .*expected gear/family'):
        cal.parse_measured('1631=wheel/wobble/1ND/1')
    ps = cal.parse_free('face_width,wheel.bore_radius', ['wheel'])
    assert [p.label for p in ps] == ['wheel.face_width', 'wheel.bore_radius']
    assert len(cal.parse_free('face_width', ['pinion', 'wheel'])) == 2
    with pytest.raises(cal.CalibrationError, match='allowed names'):
        cal.parse_free('bore', ['wheel'])
    assert cal.parse_bounds('wheel.face_width=0.01:0.03') == {'wheel.face_width': (0.01, 0.03)}
    with pytest.raises(cal.CalibrationError, match='expected gear.name=lo:hi'):
        cal.parse_bounds('wheel.face_width=0.01')
    # every default range is accepted by the Gear validation at both ends
    for name in sens.PARAMETERS:
        lo, hi = cal.default_bounds(GS.wheel, name)
        assert lo < sens.gear_value(GS.wheel, name) < hi or name == 'web_offset'
        for v in (lo, hi):
            sens.with_value(GS.wheel, name, v)
    with pytest.raises(cal.CalibrationError, match='outside its bounds'):
        cal.calibrate(GS, [cal.Measured(1000.0, LABELS[0])], FREE[:1],
                      bounds={'wheel.face_width': (0.02, 0.03)}, labels=LABELS[:1])


def test_calibrated_yaml_keeps_comments_and_reads_back(tmp_path):
    src = 'config/paper_gearset.yaml'
    gs = load_gearset(src)
    params = [sens.Parameter('wheel', 'face_width'), sens.Parameter('wheel', 'bore_radius')]
    fitted = sens.with_values(gs, params, [0.0141, 0.0305])
    res = cal.CalibrationResult(
        gearset=fitted, start=gs, params=params, values=np.array([0.0141, 0.0305]),
        start_values=np.array([0.02, 0.02]), std=np.array([1e-4, np.inf]),
        correlation=np.eye(2), singular_values=np.array([10.0, 0.0]),
        identifiable=[True, False], at_bound=['', ''], bounds=[(0.009, 0.045), (0.006, 0.09)],
        measured=[cal.Measured(1631.48)], labels=['wheel/axial/1ND/1a'],
        fe_frequencies=np.array([1630.0]), start_frequencies=np.array([2304.0]),
        residual_pct=np.array([-0.09]), order_consistent=True, intruders=[], sigma=0.005,
        preset='coarse', order=2, fe_solves=3, cache_hits=0, seconds=1.0, passes=[])
    out = tmp_path / 'cal.yaml'
    cal.write_calibrated_yaml(src, out, res, command='gear_twin_calibrate ...')
    text = out.read_text()
    back = load_gearset(out)
    assert back.wheel.face_width == pytest.approx(0.0141)
    assert back.wheel.bore_radius == pytest.approx(0.0305)
    assert back.pinion.face_width == gs.pinion.face_width      # not fitted: unchanged
    line = [ln for ln in text.splitlines() if ln.strip().startswith('bore_radius: 0.0305')][0]
    assert 'CALIBRATED' in line and 'NOT identifiable' in line and '1631.48' in line
    assert '# ASSUMPTION: b = 20 mm' in text          # the source's own comments stay
    assert yaml.safe_load(text)['wheel']['face_width'] == pytest.approx(0.0141)
    # a key absent in the source is inserted under its parent
    web_src = tmp_path / 'web.yaml'
    data = open(src).read().replace('wheel:\n', 'wheel:\n  web:\n    hub_radius: 0.03\n'
                                    '    rim_radius: 0.08\n    thickness: 0.008\n', 1)
    web_src.write_text(data)
    gw = load_gearset(web_src)
    p = [sens.Parameter('wheel', 'web_offset')]
    res2 = cal.CalibrationResult(**{**res.__dict__, 'params': p, 'values': np.array([0.002]),
                                    'start_values': np.array([0.0]), 'std': np.array([1e-4]),
                                    'gearset': sens.with_values(gw, p, [0.002]),
                                    'start': gw})
    cal.write_calibrated_yaml(web_src, tmp_path / 'web_cal.yaml', res2)
    assert load_gearset(tmp_path / 'web_cal.yaml').wheel.web.offset == pytest.approx(0.002)


def test_cli_rejects_bad_input(tmp_path, capsys):
    rc = cli.main(['gear_twin_calibrate', '--config', 'config/paper_gearset.yaml',
                   '--measured', '1631.48,abc', '--out', str(tmp_path / 'x.yaml')])
    assert rc == 2
    err = capsys.readouterr().err
    assert "'abc' is not a frequency in Hz" in err
    assert not (tmp_path / 'x.yaml').exists()
