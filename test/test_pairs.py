"""PairTable contract: validation, evaluation, square wave as the special case r in {0, inf}."""

from gear_twin.model.geometry import pair_geometry
from gear_twin.model.mesh_stiffness import iso_mesh_stiffness, square_wave_curve, tabulated_curve
from gear_twin.model.pairs import from_curve, PairTable, PairTableError, square_wave_pairs
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
import numpy as np
import pytest


@pytest.fixture(scope='module')
def geom_iso():
    gs = load_gearset(default_gearset_path())
    geom = pair_geometry(gs)
    return geom, iso_mesh_stiffness(gs, geom)


def test_square_wave_pairs_reproduce_the_square_wave(geom_iso):
    geom, iso = geom_iso
    table = square_wave_pairs(geom, iso)
    curve = square_wave_curve(geom, iso)
    phase = np.linspace(0.0, 1.0, 2001, endpoint=False)
    for delta in (1e-7, 4e-6, 3e-5):
        np.testing.assert_allclose(table.mesh_force(delta, phase), curve(phase) * delta,
                                   rtol=1e-14)
        # Negative deflection: no drive-flank force.
        assert np.all(table.mesh_force(-delta, phase) == 0.0)
    np.testing.assert_allclose(table.static_deflection(1671.4, 0.1), 1671.4 / curve(0.1),
                               rtol=1e-14)
    # Positions on the theoretical path, pair 1 one base pitch ahead of pair 0.
    s = table.position_at(phase)
    np.testing.assert_allclose(s[:, 0], phase * geom.base_pitch, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(s[:, 1] - s[:, 0], geom.base_pitch, rtol=1e-12)
    r = table.separation_at(phase)
    assert np.array_equal(np.isfinite(r[:, 1]), geom.double_contact(phase))
    # Teeth: pair 0 of cycle n is tooth n mod z, pair 1 tooth n - 1 (today's convention).
    assert table.teeth(0, 40) == (40 % 38, 40 % 65)
    assert table.teeth(1, 0) == (37, 64)


def test_from_curve_total_equals_the_staircase(geom_iso):
    geom, iso = geom_iso
    ph = np.linspace(0, 1, 64, endpoint=False)
    curve = tabulated_curve(ph, iso.mesh * (1.0 + 0.2 * np.cos(2 * np.pi * ph)))
    table = from_curve(geom, curve)
    bp, levels = curve.staircase()
    probe = np.linspace(0.0, 1.0, 5003, endpoint=False)
    stair = levels[np.searchsorted(bp, probe, side='right') - 1]
    np.testing.assert_allclose(table.mesh_force(1e-6, probe), stair * 1e-6, rtol=1e-13)


def test_static_deflection_piecewise_linear_against_bisection(geom_iso):
    geom, iso = geom_iso
    base = square_wave_pairs(geom, iso)
    r = np.array(base.separation)
    r[0, 0, 0] = [2e-6, 1.3e-6, 1e-6]  # relief on pair 0 in double contact (start, mid, end)
    table = PairTable(base.phase, base.stiffness, r, base.position, base.tooth_offset,
                      base.base_pitch, base.path_of_contact, 38, 65)
    for force in (100.0, 1671.4, 2e4):
        d = table.static_deflection(force, 0.25)
        assert table.mesh_force(d, 0.25) == pytest.approx(force, rel=1e-13)
        lo, hi = 0.0, 1e-3
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if table.mesh_force(mid, 0.25) < force else (lo, mid)
        assert d == pytest.approx(0.5 * (lo + hi), rel=1e-12)
    # Separation is the quadratic through the cell's start, middle and end values: at phase
    # 0.25 of the cell [0, eps - 1) against numpy's fit through the same three points.
    width = geom.contact_ratio - 1.0
    fit = np.polyfit([0.0, 0.5 * width, width], [2e-6, 1.3e-6, 1e-6], 2)
    assert table.separation_at(0.25)[0] == pytest.approx(np.polyval(fit, 0.25), rel=1e-13)
    # The kernel's coefficients (r0 + r1 u + r2 u^2) are the same quadratic.
    r0, r1, r2 = (a[0, 0, 0] for a in table.separation_coefficients())
    assert [r2, r1, r0] == pytest.approx(list(fit), rel=1e-12)
    # A (start, end) table is the linear special case.
    lin = np.array(base.separation)[..., [0, 2]]
    lin[0, 0, 0] = [2e-6, 1e-6]
    linear = PairTable(base.phase, base.stiffness, lin, base.position, base.tooth_offset,
                       base.base_pitch, base.path_of_contact, 38, 65)
    assert linear.separation_at(0.25)[0] == pytest.approx(2e-6 - 1e-6 * 0.25 / width,
                                                          rel=1e-14)
    # Refining keeps every function.
    fine = table.refined(np.linspace(0.01, 0.99, 37))
    probe = np.linspace(0, 1, 999, endpoint=False)
    for d in (5e-7, 3e-6):
        np.testing.assert_allclose(fine.mesh_force(d, probe), table.mesh_force(d, probe),
                                   rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(fine.position_at(probe), table.position_at(probe), rtol=1e-12)


def test_bad_tables_name_the_field(geom_iso):
    geom, iso = geom_iso
    t = square_wave_pairs(geom, iso)
    args = {'phase': t.phase, 'stiffness': t.stiffness, 'separation': t.separation,
            'position': t.position, 'tooth_offset': t.tooth_offset, 'base_pitch': t.base_pitch,
            'path_of_contact': t.path_of_contact, 'pinion_teeth': 38, 'wheel_teeth': 65}
    cases = {'phase': [0.1, 0.5], 'stiffness': -t.stiffness, 'tooth_offset': [0, 1],
             'base_pitch': 0.0, 'pinion_teeth': 0.5,
             'separation': np.where(np.isinf(t.separation), np.nan, t.separation)}
    for field, value in cases.items():
        with pytest.raises(PairTableError, match=f'PairTable.{field}'):
            PairTable(**{**args, field: value})
    half = np.array(t.separation)
    half[0, 1, 1, 0] = 0.0
    with pytest.raises(PairTableError, match=r'separation\[0, 1, 1\]'):
        PairTable(**{**args, 'separation': half})
