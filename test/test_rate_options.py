"""
gear_twin_rate: Z_eps in the table and the JSON, stable JSON keys, K_Hbeta / K_Fbeta / C_a.

Each option is checked against the closed form of what ISO 6336 does with it: sigma_H scales
with sqrt(K_Hbeta K_Halpha), sigma_F with K_Fbeta K_Falpha, K_Fbeta = K_Hbeta^N_F (ISO 6336-3),
and C_a enters K_v method B only through B_k = |1 - c' C_a / (K_A F_t / b)|.
"""

import json
import math

from gear_twin.cli.rate import main
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.iso6336 import rate_gearset
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
import pytest


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


def run(tmp_path, capsys, *extra):
    out = tmp_path / 'r.json'
    code = main(['--config', str(default_gearset_path()), '--no-twin', '--json', str(out),
                 *extra])
    assert code == 0
    return capsys.readouterr().out, json.loads(out.read_text())


def test_z_eps_row_and_stable_json_keys(tmp_path, capsys, gearset):
    text, data = run(tmp_path, capsys)
    eps = pair_geometry(gearset).contact_ratio
    z_eps = math.sqrt((4.0 - eps) / 3.0)                # ISO 6336-2, spur
    row = next(line for line in text.splitlines() if line.startswith('Z_eps'))
    assert f'{z_eps:.4g}' in row
    assert data['iso']['z_eps']['pinion'] == pytest.approx(z_eps, rel=1e-12)
    assert data['iso']['z_e']['unit'] == 'sqrt(MPa)'
    # the keys do not change with the results (region, Y_eps): another speed, same keys
    _, fast = run(tmp_path, capsys, '--speed-rpm', '6265')
    assert set(fast['iso']) == set(data['iso'])
    assert data['iso']['k_v']['label'] != fast['iso']['k_v']['label']   # the text does
    assert all(k == k.lower() and ' ' not in k for k in data['iso'])
    assert all(set(v) == {'label', 'pinion', 'wheel', 'unit'} for v in data['iso'].values())


def test_face_and_transverse_load_factors(tmp_path, capsys, gearset):
    _, base = run(tmp_path, capsys)
    _, got = run(tmp_path, capsys, '--k-h-beta', '1.3', '--k-f-beta', '1.2',
                 '--k-h-alpha', '1.1', '--k-f-alpha', '1.05')
    iso = got['iso']
    for g in ('pinion', 'wheel'):
        assert iso['sigma_h'][g] == pytest.approx(base['iso']['sigma_h'][g]
                                                  * math.sqrt(1.3 * 1.1), rel=1e-12)
        assert iso['sigma_f'][g] == pytest.approx(base['iso']['sigma_f'][g] * 1.2 * 1.05,
                                                  rel=1e-12)
        assert iso['sigma_f0'][g] == pytest.approx(base['iso']['sigma_f0'][g], rel=1e-12)
    assert (iso['k_h_beta']['pinion'], iso['k_f_beta']['pinion']) == (1.3, 1.2)
    # only K_Hbeta: K_Fbeta = K_Hbeta^N_F, N_F = (b/h)^2 / (1 + b/h + (b/h)^2), h = 2.25 m
    text, only = run(tmp_path, capsys, '--k-h-beta', '1.5')
    bh = gearset.pinion.face_width / (2.25 * gearset.pinion.module)
    n_f = bh ** 2 / (1.0 + bh + bh ** 2)
    assert only['iso']['k_f_beta']['pinion'] == pytest.approx(1.5 ** n_f, rel=1e-12)
    assert 'K_Hbeta = 1.5' in text
    assert main(['--config', str(default_gearset_path()), '--no-twin',
                 '--k-h-beta', '0.9']) == 2
    assert 'K_Hbeta = 0.9: allowed range [1, 10]' in capsys.readouterr().err


def test_tip_relief_enters_k_v_through_b_k(tmp_path, capsys, gearset):
    _, base = run(tmp_path, capsys)
    r0 = rate_gearset(gearset)
    assert base['iso']['tip_relief']['pinion'] == pytest.approx(r0.tip_relief * 1e6)
    assert 'C_ay' in base['iso']['tip_relief']['label']
    c_a = 20e-6
    _, got = run(tmp_path, capsys, '--tip-relief-um', '20')
    r1 = rate_gearset(gearset, tip_relief=c_a)
    assert got['iso']['k_v']['pinion'] == pytest.approx(r1.k_v, rel=1e-12)
    # subcritical: K_v = N (C_v1 B_p + C_v2 B_f + C_v3 B_k) + 1 with C_v3 = 0.23 (eps <= 2)
    assert r0.dynamic.region == r1.dynamic.region == 'subcritical'
    w = gearset.rating.application_factor * r0.tangential_force / min(
        gearset.pinion.face_width, gearset.wheel.face_width)
    c1 = r0.single_stiffness_per_width
    b_k0, b_k1 = abs(1 - c1 * r0.tip_relief / w), abs(1 - c1 * c_a / w)
    n = r0.dynamic.resonance_ratio
    assert r1.k_v - r0.k_v == pytest.approx(n * 0.23 * (b_k1 - b_k0), rel=1e-9)
    assert r1.sigma_h[0] / r0.sigma_h[0] == pytest.approx(math.sqrt(r1.k_v / r0.k_v),
                                                          rel=1e-12)
