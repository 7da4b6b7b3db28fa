"""ISO 6336-1 mesh stiffness, stiffness curves over the mesh phase, transmission error."""

import math

from gear_twin.model.geometry import pair_geometry
from gear_twin.model.mesh_stiffness import (blank_factor, constant_curve, iso_mesh_stiffness,
                                            mesh_stiffness_curve, q_prime, rack_factor,
                                            square_wave_curve, StiffnessCurve, tabulated_curve,
                                            transmission_error)
from gear_twin.model.params import Gear, load_gearset, Web
from gear_twin.model.resources import default_gearset_path
import numpy as np
import pytest


@pytest.fixture(scope='module')
def paper():
    gs = load_gearset(default_gearset_path())
    return gs, pair_geometry(gs)


def test_iso_single_and_mesh_stiffness_paper_pair_by_hand(paper):
    # Hand calculation from ISO 6336-1:2006 eq. (method B), z1 = 38, z2 = 65, x = 0:
    #   q'   = 0.04723 + 0.15551/38 + 0.25791/65 = 0.0552902 mm um/N
    #   c'th = 1/q' = 18.0863 N/(mm um); C_M = 0.8; C_R = 1 (solid); C_B = 1 + 0.5(1.2-1.25)
    #        = 0.975 (alpha = 20 deg); F_t = 89.5247 / 0.057 = 1570.61 N, F_t/b = 78.53 N/mm
    #        < 100 -> load factor (0.7853)^0.25 = 0.94137
    #   c'   = 18.0863 * 0.8 * 0.975 * 0.94137 = 13.280 N/(mm um)
    #   c_ga = 13.280 * (0.75 * 1.75015 + 0.25) = 20.752 N/(mm um); * b = 20 mm: 415.0 N/um.
    gs, geom = paper
    iso = iso_mesh_stiffness(gs, geom)
    assert iso.q_prime == pytest.approx(0.0552902, rel=1e-5)
    assert iso.theoretical_per_width / 1e9 == pytest.approx(18.0863, rel=1e-5)
    assert iso.rack_factor == pytest.approx(0.975, rel=1e-12)
    assert iso.blank_factor == 1.0
    assert iso.load_factor == pytest.approx(0.94137, rel=1e-4)
    assert iso.single_per_width / 1e9 == pytest.approx(13.280, rel=2e-4)
    assert iso.mesh_per_width / 1e9 == pytest.approx(20.752, rel=2e-4)
    assert iso.mesh == pytest.approx(415.0e6, rel=5e-4)
    assert iso.single == pytest.approx(iso.single_per_width * 0.020, rel=1e-15)
    # Without the low-load correction: c' = 18.0863 * 0.8 * 0.975 = 14.107 N/(mm um).
    bare = iso_mesh_stiffness(gs, geom, load_correction=False)
    assert bare.single_per_width / 1e9 == pytest.approx(14.107, rel=2e-4)
    assert bare.load_factor == 1.0


def test_q_prime_with_profile_shift_by_hand():
    # z1 = 20, z2 = 50, x1 = 0.5, x2 = -0.5 (Table 8 coefficients):
    # 0.04723 + 0.15551/20 + 0.25791/50 - 0.00635*0.5 - 0.11654*0.5/20 + 0.00193*0.5
    # + 0.24188*0.5/50 + 0.00529*0.25 + 0.00182*0.25 = 0.0592365
    hand = (0.04723 + 0.0077755 + 0.0051582 - 0.003175 - 0.0029135 + 0.000965 + 0.0024188
            + 0.0013225 + 0.000455)
    assert q_prime(20, 50, 0.5, -0.5) == pytest.approx(hand, rel=1e-6)
    assert hand == pytest.approx(0.0592365, rel=1e-6)


def test_blank_and_rack_factors_by_hand():
    # Web b_s = b/2, rim s_R = r_f - rim_radius = 3 m: C_R = 1 + ln(0.5) / (5 e^0.6) = 0.9239185.
    m = 0.003
    r_f = 0.5 * 65 * m - 1.25 * m
    web = Web(hub_radius=0.03, rim_radius=r_f - 3 * m, thickness=0.010)
    gear = Gear(teeth=65, module=m, face_width=0.020, bore_radius=0.02, web=web)
    assert blank_factor(gear, r_f) == pytest.approx(1.0 + math.log(0.5) / (5 * math.exp(0.6)),
                                                    rel=1e-12)
    assert blank_factor(gear, r_f) == pytest.approx(0.9239185, rel=1e-6)
    # h_fP = 1.4 m, alpha = 18 deg: C_B = (1 + 0.5 (1.2 - 1.4)) (1 - 0.02 * 2) = 0.9 * 0.96.
    g2 = Gear(teeth=65, module=m, face_width=0.02, bore_radius=0.02, dedendum_coefficient=1.4,
              pressure_angle=math.radians(18.0))
    assert rack_factor(g2) == pytest.approx(0.864, rel=1e-12)


def test_square_wave_mean_equals_c_gamma_alpha_and_levels(paper):
    gs, geom = paper
    iso = iso_mesh_stiffness(gs, geom)
    curve = square_wave_curve(geom, iso)
    assert curve.mean == pytest.approx(iso.mesh, rel=1e-13)
    # Independent check of the mean: fine-grid average of the curve itself.
    ph = (np.arange(2_000_000) + 0.5) / 2_000_000
    assert np.mean(curve(ph)) == pytest.approx(iso.mesh, rel=1e-6)
    eps = geom.contact_ratio
    assert curve(0.5 * (eps - 1.0)) == pytest.approx(1.75 * iso.single, rel=1e-15)
    assert curve(0.5 * eps) == pytest.approx(iso.single, rel=1e-15)
    assert curve(1.0 + 0.5 * (eps - 1.0)) == curve(0.5 * (eps - 1.0))   # periodic
    # Double contact exactly where the geometry says two pairs carry the load.
    assert np.array_equal(curve(ph) > 1.1 * iso.single, geom.double_contact(ph))


def test_tabulated_curve_periodic_linear_mean_and_staircase():
    ph = np.array([0.1, 0.3, 0.6, 0.8])
    k = np.array([3e8, 5e8, 4e8, 2e8])
    curve = tabulated_curve(ph, k)
    fine = (np.arange(1_000_000) + 0.5) / 1_000_000
    xp = np.concatenate([ph - 1.0, ph, ph + 1.0])
    ref = np.interp(fine, xp, np.tile(k, 3))       # independent periodic interpolation
    np.testing.assert_allclose(curve(fine), ref, rtol=1e-13)
    assert curve.mean == pytest.approx(np.mean(ref), rel=1e-9)
    bp, lv = curve.staircase()
    assert bp[0] == 0.0 and np.all(np.diff(bp) > 0)
    total = np.sum(lv * np.diff(np.concatenate([bp, [1.0]])))
    assert total == pytest.approx(curve.mean, rel=1e-14)
    assert curve(0.3) == pytest.approx(5e8) and curve(1.3) == pytest.approx(5e8)
    # Adaptive cells: the level stays within the tolerance of the curve everywhere (checked
    # on a fine independent grid), for several tolerances; fewer cells for looser ones.
    sizes = []
    for tol in (1e-3, 5e-3, 2e-2):
        bp, lv = curve.staircase(tol)
        stair = lv[np.searchsorted(bp, fine, side='right') - 1]
        assert np.max(np.abs(stair - ref)) <= tol * curve.mean * (1 + 1e-9)
        assert np.sum(lv * np.diff(np.concatenate([bp, [1.0]]))) == pytest.approx(
            curve.mean, rel=1e-13)
        sizes.append(bp.size)
    assert sizes[0] > sizes[1] > sizes[2]
    # A curve flat between samples needs no cells beyond its samples and phase 0.
    flat = tabulated_curve([0.0, 0.5], [3e8, 3e8])
    assert flat.staircase()[0].size == 1
    with pytest.raises(ValueError, match='tolerance'):
        curve.staircase(0.0)


def test_mesh_stiffness_curve_options(paper):
    gs, geom = paper
    iso = iso_mesh_stiffness(gs, geom)
    const = mesh_stiffness_curve(gs.with_model(stiffness_model='constant'), geom, iso)
    assert const.mean == pytest.approx(iso.mesh, rel=1e-15)
    assert constant_curve(3e8)(0.77) == 3e8

    class Basis:
        phase_grid = np.linspace(0.0, 1.0, 50, endpoint=False)
        mesh_stiffness = 4e8 + 1e8 * np.cos(2 * np.pi * phase_grid)

    tab = mesh_stiffness_curve(gs.with_model(stiffness_model='tabulated'), geom, iso, Basis())
    assert tab.mean == pytest.approx(4e8, rel=1e-12)
    with pytest.raises(ValueError, match='tabulated.*phase_grid'):
        mesh_stiffness_curve(gs.with_model(stiffness_model='tabulated'), geom, iso, None)


def test_transmission_error_harmonics():
    ste = transmission_error([2e-6, -0.5e-6])
    ph = np.linspace(0, 3, 301)
    ref = 2e-6 * np.sin(2 * np.pi * ph) - 0.5e-6 * np.sin(4 * np.pi * ph)
    np.testing.assert_allclose(ste(ph), ref, rtol=0, atol=1e-20)
    assert ste(0.25) == pytest.approx(2e-6, rel=1e-12)


@pytest.mark.parametrize('kwargs, match', [
    ({'phase': [0.0, 0.5], 'stiffness': [1e8, -1e8]}, 'stiffness'),
    ({'phase': [0.5, 0.2], 'stiffness': [1e8, 1e8]}, 'phase'),
    ({'phase': [0.0, 1.2], 'stiffness': [1e8, 1e8]}, 'phase'),
    ({'phase': [0.0], 'stiffness': [1e8, 2e8]}, 'phase'),
    ({'phase': [0.1], 'stiffness': [1e8], 'kind': 'step'}, r'phase\[0\]'),
    ({'phase': [0.0], 'stiffness': [np.nan]}, 'stiffness'),
])
def test_bad_stiffness_curves_rejected_with_field_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StiffnessCurve(**kwargs)


def test_mesh_natural_frequency_is_a_few_khz(paper):
    gs, geom = paper
    iso = iso_mesh_stiffness(gs, geom)
    f_n = math.sqrt(iso.mesh / geom.equivalent_mass) / (2 * math.pi)
    # sqrt(4.150e8 / 0.66786) / 2 pi = 3967.5 Hz
    assert f_n == pytest.approx(3967.5, rel=2e-4)
