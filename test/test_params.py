"""Gear-set parameters: the YAML edge, unit conversion and validation messages."""

import math

from gear_twin.model.params import (config_hash, ConfigError, Gear, gearset_from_dict,
                                    gearset_to_dict, load_gearset)
from gear_twin.model.resources import default_gearset_path
import pytest
import yaml


def paper_dict():
    return yaml.safe_load(default_gearset_path().read_text())


def test_paper_config_loads_in_si():
    gs = load_gearset(default_gearset_path())
    assert gs.pinion.teeth == 38 and gs.wheel.teeth == 65
    assert gs.pinion.module == pytest.approx(0.003)
    assert gs.pinion.pressure_angle == pytest.approx(math.radians(20.0), rel=1e-15)
    assert gs.rating.speed == pytest.approx(800.0 * math.pi / 30.0, rel=1e-15)
    # Paper operating point: T1 = P / omega = 7500 / 83.776 = 89.525 N m.
    assert gs.rating.torque == pytest.approx(89.5247, rel=1e-5)
    assert gs.material.youngs_modulus == pytest.approx(210e9)


def test_round_trip_and_hash_stability():
    gs = load_gearset(default_gearset_path())
    again = gearset_from_dict(gearset_to_dict(gs))
    assert again == gs
    assert config_hash(again) == config_hash(gs)
    changed = gs.with_model(backlash=1e-5)
    assert config_hash(changed) != config_hash(gs)


@pytest.mark.parametrize('section, key, value, words', [
    ('pinion', 'teeth', 3, ['pinion.teeth = 3', 'undercut', 'teeth >= 18']),
    ('pinion', 'module', -0.003, ['pinion.module = -0.003', 'allowed range [0.0001, 0.1] m']),
    ('wheel', 'face_width', 0.0, ['wheel.face_width = 0.0', 'allowed range (0, 2] m']),
    ('pinion', 'face_width', 2.5, ['pinion.face_width = 2.5', 'allowed range (0, 2] m']),
    ('pinion', 'bore_radius', 0.06, ['pinion.bore_radius = 0.06', 'allowed range (0, 0.04875)',
                                     'at least 1.5 modules (4.5 mm)']),
    ('wheel', 'pressure_angle_deg', 40, ['wheel.pressure_angle = 0.698', 'rad (40 deg)',
                                         '[10, 35] deg']),
    ('material', 'poisson_ratio', 0.7, ['material.poisson_ratio = 0.7']),
    ('model', 'stiffness_model', 'wobbly', ['model.stiffness_model', 'square_wave']),
    ('damping', 'mesh_damping_ratio', -0.1, ['damping.mesh_damping_ratio = -0.1']),
])
def test_bad_values_name_field_value_and_range(section, key, value, words):
    data = paper_dict()
    data[section][key] = value
    with pytest.raises(ConfigError) as err:
        gearset_from_dict(data)
    for w in words:
        assert w in str(err.value)


def test_undercut_rejected_with_the_shift_that_cures_it():
    data = paper_dict()
    data['pinion']['teeth'] = 12
    data['pinion']['bore_radius'] = 0.005
    with pytest.raises(ConfigError, match='undercut') as err:
        gearset_from_dict(data)
    # z_min = 2 (1.25 - 0.38 (1 - sin 20)) / sin^2 20 = 17.09 (the textbook 17);
    # x_min = 0.99997 - 6 sin^2 20 = 0.2981
    assert 'profile_shift >= 0.298' in str(err.value)
    cured = Gear(teeth=12, module=0.003, face_width=0.02, bore_radius=0.005, profile_shift=0.3)
    assert cured.teeth == 12
    # With that shift the pair is accepted and the centre distance grows by the shift rule:
    # inv(a_w) = inv(20) + 2 tan(20) 0.3 / 77 -> a_w = 21.1526 deg (brentq);
    # a = a0 cos 20 / cos a_w.
    data['pinion']['profile_shift'] = 0.3
    gs = gearset_from_dict(data)
    from gear_twin.model.geometry import pair_geometry
    g = pair_geometry(gs)
    assert math.degrees(g.working_pressure_angle) == pytest.approx(21.152614, abs=1e-6)
    assert g.centre_distance == pytest.approx(
        0.1155 * math.cos(math.radians(20)) / math.cos(g.working_pressure_angle), rel=1e-12)


def test_contact_ratio_below_one_rejected():
    data = paper_dict()
    for key in ('pinion', 'wheel'):
        data[key]['addendum_coefficient'] = 0.5
        data[key]['dedendum_coefficient'] = 0.8
    with pytest.raises(ConfigError, match='contact ratio'):
        gearset_from_dict(data)


def test_unknown_key_and_bad_yaml_name_the_file(tmp_path):
    data = paper_dict()
    data['pinion']['teeth_count'] = 38
    path = tmp_path / 'bad.yaml'
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match='bad.yaml.*unknown key.*teeth_count'):
        load_gearset(path)
    path.write_text('pinion: [1, 2\n')
    with pytest.raises(ConfigError, match='bad.yaml: not valid YAML'):
        load_gearset(path)
    with pytest.raises(ConfigError, match='cannot read'):
        load_gearset(tmp_path / 'missing.yaml')


def test_gear_rejects_non_integer_teeth():
    with pytest.raises(ConfigError, match='integer'):
        Gear(teeth=38.5, module=0.003, face_width=0.02, bore_radius=0.015)
