"""Resonance map: harmonics vs modes, live warnings with a band, Campbell crossings."""

import math

from gear_twin.model.dynamics import build_model
from gear_twin.model.params import load_gearset
from gear_twin.model.resonance import (campbell, mesh_mode_frequency, Mode, modes_of,
                                       ResonanceChecker)
from gear_twin.model.resources import default_gearset_path
import numpy as np
import pytest


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


def test_mesh_mode_matches_dynamics_model(gearset):
    # The square wave (mean = ISO c_gamma_alpha b), named: the paper set's default is ltca.
    square = gearset.with_model(stiffness_model='square_wave')
    model = build_model(square)
    modes = modes_of(square, model=model)
    assert modes[0].frequency == pytest.approx(model.natural_frequency_hz, rel=1e-12)
    # Independent: sqrt(k_mean / m_e) with the ISO c_gamma_alpha b and the geometry's m_e.
    assert mesh_mode_frequency(square) == pytest.approx(model.natural_frequency_hz, rel=1e-9)
    # The default (ltca): the mesh mode follows the model's own mean stiffness, the mean LTCA
    # tangent stiffness at the rated load (here sampled on a finer phase grid than the model's
    # curve: within 1 %), not ISO's.
    from gear_twin.model import tooth_contact as tc
    assert gearset.model.stiffness_model == 'ltca'
    model = build_model(gearset)
    modes = modes_of(gearset, model=model)
    assert modes[0].frequency == pytest.approx(model.natural_frequency_hz, rel=1e-12)
    res = tc.ltca(gearset, loads=[tc.rated_normal_force(gearset)], n_phase=400)
    k_mean = float(np.mean(res.stiffness_tangent[0]))
    assert mesh_mode_frequency(gearset, k_mean) == pytest.approx(model.natural_frequency_hz,
                                                                 rel=0.01)
    assert model.natural_frequency_hz < 0.9 * mesh_mode_frequency(gearset)


def test_warning_band_edges():
    z1 = 38
    chk = ResonanceChecker([Mode('m', 1000.0)], z1, harmonics=4, band=0.10)
    w_at = 2.0 * math.pi * 1000.0 / (2 * z1)              # 2nd harmonic exactly on the mode
    assert len(chk.check(w_at)) == 1
    assert '2 x mesh frequency' in chk.check(w_at)[0]
    assert len(chk.check(w_at * 1.099)) == 1               # +9.9 %: inside
    assert chk.check(w_at * 1.101) == ()                   # +10.1 %: outside
    assert len(chk.check(w_at * 0.901)) == 1
    assert chk.check(0.0) == ()


def test_new_warnings_only_on_onset():
    chk = ResonanceChecker([Mode('a', 1000.0), Mode('b', 3000.0)], 10, harmonics=4, band=0.05)
    w1 = 2.0 * math.pi * 1000.0 / 10.0                     # 1 x on a; 3 x on b
    first = chk.new_warnings(w1)
    assert len(first) == 2
    assert chk.new_warnings(w1 * 1.01) == ()               # still active: no repeat
    assert chk.new_warnings(w1 * 2.0) == ()                # f_z = 2000 Hz: no harmonic near
    assert chk.active == frozenset()
    assert len(chk.new_warnings(w1)) == 2                  # back on: raised again


def test_campbell_crossings(gearset):
    modes = (Mode('m1', 1631.48), Mode('m2', 4000.0))
    speeds = np.linspace(10.0, 600.0, 200)
    table = campbell(modes, 38, speeds, harmonics=4)
    assert table.harmonic_frequencies.shape == (200, 4)
    np.testing.assert_allclose(table.harmonic_frequencies[:, 0], 38 * speeds / (2 * math.pi))
    # Crossing of h x z1 n / 60 with f: n = 60 f / (h z1) rpm.
    for m, f in enumerate((1631.48, 4000.0)):
        for h in range(1, 5):
            rpm = 60.0 * f / (h * 38)
            assert table.crossing_speeds[m, h - 1] * 30.0 / math.pi == pytest.approx(rpm)
    inside = table.in_range()
    assert all(10.0 <= w <= 600.0 for _, _, w in inside)
    assert [r[:2] for r in inside][:1] == [('m1', 4)]
