"""
gear_twin_precompute says what it built: model mass and volume, the paper's column if it fits.

The paper's frequencies are shown for the paper's gear pair only.

Mass and volume are checked against an independent closed form: the area inside the exact
tooth outline (dense polygon of the profile, shoelace) minus the bore, times the face width,
times the density.
"""

import json
import math

from gear_twin.cli.precompute import main
from gear_twin.fe.precompute import is_paper_gearset, mode_table
from gear_twin.model import profile as prof
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
import numpy as np


def _outline_area(gear, n=400):
    tp = prof.tooth_profile(gear, n_fillet=n, n_flank=n)
    pitch = 2.0 * math.pi / gear.teeth
    a_root = math.atan2(tp.fillet[0, 1], tp.fillet[0, 0])
    a_tip = math.atan2(tp.flank[-1, 1], tp.flank[-1, 0])
    t = np.linspace(-a_tip, a_tip, n)
    tip = np.stack([tp.tip_radius * np.cos(t), tp.tip_radius * np.sin(t)], axis=-1)
    t = np.linspace(a_root, pitch - a_root, n)
    root = np.stack([tp.root_radius * np.cos(t), tp.root_radius * np.sin(t)], axis=-1)
    one = np.concatenate([tp.mirrored(tp.fillet), tp.mirrored(tp.flank)[1:], tip[1:],
                          tp.flank[::-1][1:], tp.fillet[::-1][1:], root[1:-1]])
    pts = np.concatenate([one @ np.array([[math.cos(k * pitch), math.sin(k * pitch)],
                                          [-math.sin(k * pitch), math.cos(k * pitch)]])
                          for k in range(gear.teeth)])
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_other_gear_set_has_no_paper_column_and_mass_is_reported(tmp_path, capsys):
    text = default_gearset_path().read_text()
    for old, new in (('n_modes: 20', 'n_modes: 4'), ('  teeth: 38', '  teeth: 19'),
                     ('  teeth: 65', '  teeth: 33'), ('face_width: 0.020 ', 'face_width: 0.010 ')):
        assert text.count(old) >= 1, old
        text = text.replace(old, new)
    config = tmp_path / 'other.yaml'
    config.write_text(text)
    gearset = load_gearset(config)
    assert not is_paper_gearset(gearset) and is_paper_gearset(
        load_gearset(default_gearset_path()))
    out = tmp_path / 'b.npz'
    assert main(['--config', str(config), '--out', str(out), '--preset', 'coarse',
                 '--order', '2', '--quiet']) == 0
    printed = capsys.readouterr().out
    assert 'paper' not in printed and '1631.48' not in printed
    line = next(x for x in printed.splitlines() if x.startswith('model: mass pinion'))
    from gear_twin.fe.basis import load_basis
    stats = json.loads(load_basis(out, gearset).mesh_stats)
    rho = gearset.material.density
    for name, gear in (('pinion', gearset.pinion), ('wheel', gearset.wheel)):
        exact = gear.face_width * (_outline_area(gear) - math.pi * gear.bore_radius ** 2)
        assert abs(stats[f'volume_{name}'] / exact - 1.0) < 3e-3, (name, stats, exact)
        assert stats[f'mass_{name}'] == rho * stats[f'volume_{name}']
        assert f'{name} {stats[f"mass_{name}"]:.5g} kg' in line
    # the mass matrix agrees: sum(M) / 3 = rho V
    assert abs(stats['mass'] / (rho * stats['volume']) - 1.0) < 1e-9
    # the cached basis says the same
    assert main(['--config', str(config), '--out', str(out), '--preset', 'coarse',
                 '--order', '2', '--quiet']) == 0
    again = capsys.readouterr().out
    assert 'up to date' in again and line in again and 'paper' not in again


def test_mode_table_columns():
    assert 'paper (Hz)' in mode_table([1000.0, 2000.0])
    plain = mode_table([1000.0, 2000.0], paper=False)
    assert 'paper' not in plain and '1000.00' in plain


def test_bad_threads_is_a_usage_error_naming_the_option(tmp_path, capsys):
    out = tmp_path / 'never.npz'
    for bad in ('0', 'two', '-3'):
        assert main(['--config', str(default_gearset_path()), '--out', str(out),
                     '--threads', bad]) == 2
        err = capsys.readouterr().err
        assert f'--threads {bad}' in err and 'auto or an integer >= 1' in err
    assert not out.exists()
