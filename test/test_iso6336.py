"""ISO 6336 rating against published chart values, closed forms and a second geometric method."""

import dataclasses
import math

from gear_twin.model.geometry import pair_geometry
from gear_twin.model.iso6336 import (dynamic_factor_b, elasticity_factor, form_factors,
                                     hertz_line_contact, life_factor_contact, life_factor_root,
                                     rate_gearset, root_stress_per_newton,
                                     single_contact_diameters, single_pair_factors, zone_factor)
from gear_twin.model.params import load_gearset, Material
from gear_twin.model.resources import default_gearset_path
import numpy as np
import pytest

# Published Y_Fa / Y_Sa (load at the tip) for the ISO 53 basic rack h_a = 1 m, h_f = 1.25 m,
# rho_f = 0.38 m, alpha = 20 deg, x = 0: the DIN 3990-3 / ISO 6336-3 chart values as tabulated
# in machine-design handbooks (e.g. GB/T 3480 tables, identical to the DIN charts).
PUBLISHED_TIP = {17: (2.97, 1.52), 20: (2.80, 1.55), 25: (2.62, 1.59), 30: (2.52, 1.625),
                 40: (2.40, 1.67), 50: (2.32, 1.70), 60: (2.28, 1.73), 80: (2.22, 1.77),
                 100: (2.18, 1.79)}


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


@pytest.fixture(scope='module')
def rating(gearset):
    return rate_gearset(gearset, 7500.0, 800.0 * math.pi / 30.0)


def _gear(gearset, z):
    # z = 17 is just below the rack's undercut limit z_min = 2 (1.25 - 0.38 (1 - sin 20)) /
    # sin^2 20 = 17.097 (x_min = 0.0057), which params.Gear refuses: a shift of 0.006 m makes it
    # valid and changes Y_Fa / Y_Sa by well under the chart tolerance.
    shift = 0.006 if z == 17 else 0.0
    return dataclasses.replace(gearset.pinion, teeth=z, bore_radius=0.004, profile_shift=shift)


@pytest.mark.parametrize('z', sorted(PUBLISHED_TIP))
def test_tip_form_factors_match_published_chart(gearset, z):
    gear = _gear(gearset, z)
    f = form_factors(gear, gear.module * (z + 2.0))
    y_fa, y_sa = PUBLISHED_TIP[z]
    assert f.y_f == pytest.approx(y_fa, rel=0.015)
    assert f.y_s == pytest.approx(y_sa, rel=0.01)


def test_paper_pair_tip_factors_by_interpolation(gearset, rating):
    # z = 38: between 35 (2.45 / 1.65) and 40 (2.40 / 1.67); z = 65: between 60 and 70
    # (2.24 / 1.75). Linear interpolation in z of the published table.
    assert rating.y_fa[0] == pytest.approx(2.45 + 0.6 * (2.40 - 2.45), rel=0.02)
    assert rating.y_sa[0] == pytest.approx(1.65 + 0.6 * (1.67 - 1.65), rel=0.02)
    assert rating.y_fa[1] == pytest.approx(0.5 * (2.28 + 2.24), rel=0.02)
    assert rating.y_sa[1] == pytest.approx(0.5 * (1.73 + 1.75), rel=0.02)


@pytest.mark.parametrize('which, shift', [('pinion', 0.0), ('wheel', 0.0), ('pinion', 0.3)])
def test_root_chord_and_fillet_radius_from_the_trochoid(gearset, which, shift):
    # Second, numerical method: generate the fillet as the envelope of the rack's tip rounding
    # (radius rho_fP, centre at E from the space centre line, h_fP - rho_fP - x m below the
    # pitch line) rolling on the pitch circle, find the point whose tangent makes 30 deg with
    # the tooth centre line, and measure the root chord and the curvature radius there.
    gear = dataclasses.replace(getattr(gearset, which), profile_shift=shift)
    m, z, al = gear.module, gear.teeth, gear.pressure_angle
    r = 0.5 * m * z
    rho = gear.root_fillet_coefficient * m
    h_c = gear.dedendum_coefficient * m - rho - shift * m
    e = (0.25 * math.pi * m - gear.dedendum_coefficient * m * math.tan(al)
         - rho * (1.0 - math.sin(al)) / math.cos(al))
    phi = np.linspace(-0.3, 0.0, 300001)                     # roll angle of the gear (rad)
    cx = (e - r * phi) * np.cos(phi) + (r - h_c) * np.sin(phi)
    cy = -(e - r * phi) * np.sin(phi) + (r - h_c) * np.cos(phi)
    dx, dy = np.gradient(cx, phi), np.gradient(cy, phi)
    nrm = np.hypot(dx, dy)
    px, py = cx - rho * dy / nrm, cy + rho * dx / nrm        # envelope (fillet) points
    th = math.pi / z                                          # tooth centre line direction
    half_chord = np.abs(px * math.cos(th) - py * math.sin(th))
    angle = np.degrees(np.arccos(np.abs(dx * math.sin(th) + dy * math.cos(th)) / nrm))
    i = np.flatnonzero(angle <= 30.0).max()                   # first 30 deg point from the root
    x1, y1 = np.gradient(px, phi), np.gradient(py, phi)
    x2, y2 = np.gradient(x1, phi), np.gradient(y1, phi)
    curvature_radius = (x1 ** 2 + y1 ** 2) ** 1.5 / np.abs(x1 * y2 - y1 * x2)
    closed = form_factors(gear, 2.0 * r)
    assert angle[i] == pytest.approx(30.0, abs=1e-3)
    assert 2.0 * half_chord[i] == pytest.approx(closed.s_fn, rel=1e-4)
    assert curvature_radius[i] == pytest.approx(closed.rho_f, rel=1e-3)


def test_zone_and_elasticity_factors_standard_values(gearset):
    geom = pair_geometry(gearset)
    assert zone_factor(geom, gearset.pinion.pressure_angle) == pytest.approx(2.495, abs=0.002)
    steel = Material(youngs_modulus=206e9, poisson_ratio=0.3)
    assert elasticity_factor(steel) / 1e3 == pytest.approx(189.8, abs=0.1)   # sqrt(N/mm^2)


def test_single_pair_factor_equals_curvature_ratio(gearset):
    # Z_B = sqrt(rho_C1 rho_C2 / (rho_B1 rho_B2)) with the roll distances at the pitch point C
    # and at the inner point of single contact B of the pinion, s_B = (eps - 1) p_b.
    geom = pair_geometry(gearset)
    s_c = geom.pitch_point
    s_b = (geom.contact_ratio - 1.0) * geom.base_pitch
    s_d = geom.base_pitch

    def ratio(s):
        return math.sqrt(geom.roll_distance_pinion(s_c) * geom.roll_distance_wheel(s_c)
                         / (geom.roll_distance_pinion(s) * geom.roll_distance_wheel(s)))
    z_b, z_d = single_pair_factors(geom)
    assert z_b == pytest.approx(max(1.0, ratio(s_b)), rel=1e-9)
    assert z_d == pytest.approx(max(1.0, ratio(s_d)), rel=1e-9)
    assert z_b > 1.0


def test_nominal_contact_stress_is_hertz_at_pitch_point(gearset, rating):
    # sigma_H0 / Z_eps = Hertz line contact of the full normal force at the pitch point.
    geom = pair_geometry(gearset)
    b = gearset.pinion.face_width
    r1 = geom.roll_distance_pinion(geom.pitch_point)
    r2 = geom.roll_distance_wheel(geom.pitch_point)
    p0 = hertz_line_contact(rating.normal_force / b, r1, r2, gearset.material)
    assert rating.sigma_h0 / rating.z_eps == pytest.approx(float(p0), rel=1e-9)
    # Johnson's half width a = sqrt(4 F' R / (pi E*)), p0 = 2 F' / (pi a).
    e_star = 210e9 / (2.0 * (1.0 - 0.09))
    red = r1 * r2 / (r1 + r2)
    a = math.sqrt(4.0 * rating.normal_force / b * red / (math.pi * e_star))
    assert float(p0) == pytest.approx(2.0 * rating.normal_force / b / (math.pi * a), rel=1e-12)


def test_method_b_root_stress_is_nominal_per_newton_at_single_contact(gearset, rating):
    geom = pair_geometry(gearset)
    s = np.array([geom.base_pitch, (geom.contact_ratio - 1.0) * geom.base_pitch])
    per_n = root_stress_per_newton(gearset, s, geom)
    assert per_n[0, 0] * rating.normal_force == pytest.approx(rating.sigma_f0[0], rel=1e-9)
    assert per_n[1, 1] * rating.normal_force == pytest.approx(rating.sigma_f0[1], rel=1e-9)
    d1, d2 = single_contact_diameters(gearset, geom)
    assert 0.5 * d1 == pytest.approx(float(geom.contact_radius_pinion(s[0])), rel=1e-12)
    assert 0.5 * d2 == pytest.approx(float(geom.contact_radius_wheel(s[1])), rel=1e-12)
    # Method B and the tip-load variant with Y_eps describe the same tooth: within 10 %.
    for g in range(2):
        assert rating.sigma_f0[g] == pytest.approx(rating.sigma_f0_tip[g], rel=0.10)


def test_paper_pair_rating_values(rating):
    assert rating.tangential_force == pytest.approx(1570.6, abs=0.2)
    assert rating.normal_force == pytest.approx(1671.4, abs=0.2)
    assert rating.dynamic.region == 'subcritical'
    assert rating.dynamic.k_v == pytest.approx(
        1.0 + rating.dynamic.resonance_ratio * (0.32 * rating.dynamic.b_p
                                                + 0.34 * rating.dynamic.b_f
                                                + 0.23 * rating.dynamic.b_k), rel=1e-12)
    assert rating.sigma_f[0] == pytest.approx(rating.sigma_f0[0] * rating.dynamic.k_v,
                                              rel=1e-12)
    assert rating.safety_f[0] == pytest.approx(500e6 * 2.0 * rating.y_nt[0]
                                               / rating.sigma_f[0], rel=1e-12)


def test_dynamic_factor_regions_and_continuity():
    args = {'resonance_speed': 1000.0, 'load_per_width': 200e3,
            'single_stiffness_per_width': 14e9, 'f_pb_eff': 8e-6, 'f_f_eff': 7e-6,
            'tip_relief': 0.0, 'eps_gamma': 1.6}
    k = {n: dynamic_factor_b(n * 1000.0, **args) for n in (0.5, 0.85, 1.0, 1.15, 1.3, 1.5, 2.0)}
    assert k[0.5].region == 'subcritical'
    assert k[1.0].region == 'main resonance'
    assert k[1.3].region == 'intermediate'
    assert k[2.0].region == 'supercritical'
    b_p, b_f, b_k = 14e9 * 8e-6 / 200e3, 14e9 * 7e-6 / 200e3, 1.0
    assert k[0.5].k_v == pytest.approx(1.0 + 0.5 * (0.32 * b_p + 0.34 * b_f + 0.23 * b_k))
    main = 0.32 * b_p + 0.34 * b_f + 0.90 * b_k + 1.0
    sup = 0.47 * b_p + 0.47 * b_f + 0.125 * math.sin(math.pi * (1.6 - 2.0)) + 0.875
    assert k[1.0].k_v == pytest.approx(main)
    assert k[1.15].k_v == pytest.approx(main)
    assert k[1.5].k_v == pytest.approx(sup)
    assert k[2.0].k_v == pytest.approx(sup)
    # Intermediate region joins the two continuously (linear in N).
    assert k[1.3].k_v == pytest.approx(sup + (main - sup) * (1.5 - 1.3) / 0.35)
    lo = dynamic_factor_b(1150.0 + 1e-6, **args).k_v
    assert lo == pytest.approx(main, rel=1e-6)


def test_life_factors_anchor_points():
    # The standard rounds: (3e6 / 1e3)^0.115 = 2.511 against the tabulated static 2.5.
    assert life_factor_root(1e3) == pytest.approx(2.5, rel=5e-3)
    assert life_factor_root(10.0) == pytest.approx(life_factor_root(1e3))
    assert life_factor_root(3e6) == pytest.approx(1.0)
    assert life_factor_root(1e10) == pytest.approx(0.85, abs=0.003)
    assert life_factor_root(1e10, optimum=True) == pytest.approx(1.0)
    assert life_factor_contact(1e5) == pytest.approx(1.6, rel=3e-3)
    assert life_factor_contact(5e7) == pytest.approx(1.0)
    assert life_factor_contact(1e10) == pytest.approx(0.85, abs=0.003)


def test_rate_gearset_rejects_bad_operating_point(gearset):
    with pytest.raises(ValueError, match='power'):
        rate_gearset(gearset, power=-1.0, speed=80.0)
    with pytest.raises(ValueError, match='speed'):
        rate_gearset(gearset, power=1000.0, speed=float('nan'))


def test_rate_cli_prints_table_and_json(tmp_path, capsys, rating):
    from gear_twin.cli.rate import main
    out_json = tmp_path / 'rate.json'
    n_e1 = rating.dynamic.resonance_speed * 30.0 / math.pi
    # The sweep below checks the twin's mesh resonance against ISO's n_E1, which both take from
    # c_gamma_alpha only with the square-wave stiffness: the paper set with that model named (its
    # default, ltca, has the lower LTCA mesh stiffness and its resonance below n_E1).
    text = default_gearset_path().read_text()
    assert 'stiffness_model: ltca' in text
    config = tmp_path / 'square_wave.yaml'
    config.write_text(text.replace('stiffness_model: ltca', 'stiffness_model: square_wave'))
    code = main(['--config', str(config), '--seconds', '0.02',
                 '--sweep-rpm', f'{n_e1:.3f}', '--json', str(out_json)])
    assert code == 0
    text = capsys.readouterr().out
    assert 'sigma_F0 (method B, Y_eps = 1)' in text and 'Campbell table' in text
    assert 'ratio K twin / ISO K_v (constant)' in text
    import json
    data = json.loads(out_json.read_text())
    sf0 = data['iso']['sigma_f0']
    assert sf0['label'] == 'sigma_F0 (method B, Y_eps = 1)' and sf0['unit'] == 'MPa'
    assert sf0['pinion'] == pytest.approx(rating.sigma_f0[0] * 1e-6, rel=1e-12)
    # Constant mesh stiffness and no STE: the twin has no excitation, K = 1.
    assert data['twin']['constant']['k_max'] == pytest.approx(1.0, abs=1e-6)
    # The loaded tooth contact (design tip relief) is printed too: the same K as gear_twin_ltca's
    # pair dynamics at the same point (no basis: analytic pair table, no body modes), and far
    # below the square wave's (whose stiffness jumps 1.75x at each change of contact).
    from gear_twin.model.ltca import dynamic_factor_vs_speed
    k_ltca = dynamic_factor_vs_speed(load_gearset(config), [rating.speed], settle=0.05,
                                     seconds=0.02)[0]
    assert data['twin']['ltca']['k_max'] == pytest.approx(k_ltca, rel=1e-9)
    assert 1.0 <= k_ltca < rating.k_v
    assert data['twin']['square_wave']['k_max'] > 1.5
    cross = np.array(data['campbell']['crossing_rpm'])
    f_mesh = data['campbell']['frequencies_hz'][0]
    assert cross[0, 0] == pytest.approx(60.0 * f_mesh / 38.0, rel=1e-12)
    # At n1 = n_E1 ISO is in the main resonance and the twin's mesh mode is excited (K > K_v).
    sweep = data['sweep'][0]
    assert sweep['region'] == 'main resonance'
    assert sweep['twin_k'] > sweep['iso_k_v']
    assert main(['--config', str(tmp_path / 'missing.yaml')]) == 2
