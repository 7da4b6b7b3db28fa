"""
Config errors say what is wrong where: the section (pinion / wheel), the unit, the fix.

Each message is checked for the section, field, value, range with its unit and, where a value
is derived (the undercut limit, the rim under the root circle), against its closed form.
"""

import copy
import math

from gear_twin.model.params import ConfigError, gearset_from_dict, load_gearset
from gear_twin.model.resources import default_gearset_path
import pytest
import yaml

BASE = yaml.safe_load(open(default_gearset_path()))


def error_of(change):
    data = copy.deepcopy(BASE)
    change(data)
    with pytest.raises(ConfigError) as err:
        gearset_from_dict(data)
    return str(err.value)


@pytest.mark.parametrize('section', ['pinion', 'wheel'])
def test_gear_messages_name_the_gear(section):
    text = error_of(lambda d: d[section].__setitem__('face_width', -0.01))
    assert text.startswith(f'{section}.face_width = -0.01: allowed range (0, 2] m'), text
    assert 'gear.' not in text
    text = error_of(lambda d: d[section].__setitem__('web', {'hub_radius': 0.001,
                                                             'rim_radius': 0.02,
                                                             'thickness': 0.005}))
    assert text.startswith(f'{section}.web.hub_radius = 0.001: allowed range'), text


@pytest.mark.parametrize('field, unit, example', [('face_width', 'm', '0.02'),
                                                  ('teeth', 'teeth', '38'),
                                                  ('bore_radius', 'm', '0.015')])
def test_missing_field_names_section_unit_and_example(field, unit, example):
    text = error_of(lambda d: d['wheel'].pop(field))
    assert text.startswith(f'wheel: missing {field} ('), text
    assert f'unit {unit}' in text and f'"{field}: {example}" under wheel:' in text
    assert '__init__' not in text and 'positional argument' not in text


def test_too_few_teeth_says_undercut_with_the_closed_form_limit():
    # z_min = 2 (h_fP - rho_fP (1 - sin a)) / sin^2 a = 17.09 at x = 0 (ISO 53 A, 20 deg)
    a = math.radians(20.0)
    z_min = 2.0 * (1.25 - 0.38 * (1.0 - math.sin(a))) / math.sin(a) ** 2
    for teeth in (5, 12, 17):
        text = error_of(lambda d: (d['pinion'].__setitem__('teeth', teeth),
                                   d['pinion'].__setitem__('bore_radius', 0.002)))
        assert text.startswith(f'pinion.teeth = {teeth}: undercut'), text
        assert f'below {z_min:.2f} teeth' in text and 'teeth >= 18' in text
        x_min = 1.25 - 0.38 * (1.0 - math.sin(a)) - 0.5 * teeth * math.sin(a) ** 2
        assert f'profile_shift >= {x_min:.3f}' in text
        assert '[6, 1000]' not in text


def test_rim_is_in_modules_and_ranges_carry_units():
    text = error_of(lambda d: d['pinion'].__setitem__('bore_radius', 0.05))
    r_root = 0.5 * 38 * 0.003 - 1.25 * 0.003
    assert 'at least 1.5 modules (4.5 mm) under the root circle' in text
    assert f'allowed range (0, {r_root - 4.5e-3:g}) m' in text and '1.5 m ' not in text
    assert error_of(lambda d: d['material'].__setitem__('density', 5.0)).endswith(
        'allowed range [100, 30000] kg/m^3')
    assert error_of(lambda d: d['damping'].__setitem__('mesh_damping_ratio', 3.0)).endswith(
        '[0, 2] (dimensionless)')
    assert error_of(lambda d: d['model'].__setitem__('internal_rate', 10.0)).endswith(
        '[1000, 1e+06] Hz')


def test_yaml_syntax_error_names_file_and_line(tmp_path):
    path = tmp_path / 'gears.yaml'
    path.write_text('name: x\npinion:\n  teeth: 38\n  module: [0.003\nwheel: {}\n')
    with pytest.raises(ConfigError) as err:
        load_gearset(path)
    text = str(err.value)
    assert text.startswith(f'{path}: not valid YAML: line 5, column 6'), text
    assert 'unicode string' not in text and 'flow sequence at line 4' in text
