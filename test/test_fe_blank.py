"""Rim + web + hub blanks: validation, meshed volume against the closed form, frequencies."""

import math

from gear_twin.fe import sensitivity as sens
from gear_twin.fe.mesh import mesh_single_gear, MeshSize
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.iso6336 import rate_gearset
from gear_twin.model.params import (ConfigError, Gear, GearSet, gearset_from_dict,
                                    load_gearset, Web)
import numpy as np
import pytest
from test_fe_mesh import _outline_area, _volumes
import yaml

WHEEL = Gear(teeth=31, module=0.002, face_width=0.016, bore_radius=0.01)


def _pinion(**web):
    kw = {'hub_radius': 0.008, 'rim_radius': 0.013, 'thickness': 0.006}
    kw.update(web)
    return Gear(teeth=19, module=0.002, face_width=0.016, bore_radius=0.005, web=Web(**kw))


def _closed_form_volume(g):
    """Volume of the blank + teeth: full-width gear, minus web recesses, plus/minus the hub."""
    w, b = g.web, g.face_width
    v = b * (_outline_area(g) - math.pi * g.bore_radius ** 2)
    v -= (b - w.thickness) * math.pi * (w.rim_radius ** 2 - w.hub_radius ** 2)
    v += (g.hub_width - b) * math.pi * (w.hub_radius ** 2 - g.bore_radius ** 2)
    return v


@pytest.mark.parametrize('web', [{'offset': 0.002, 'hub_width': 0.024},
                                 {'offset': -0.003, 'hub_width': 0.012}])
def test_blank_volume_and_faces(web):
    g = _pinion(**web)
    gs = GearSet(pinion=g, wheel=WHEEL)
    m = mesh_single_gear(gs, 'pinion', 'coarse', order=2)
    exact = _closed_form_volume(g)
    # coarse mesh of a small gear: fillet elements straightened to stay valid add ~1 % volume
    assert _volumes(m).sum() == pytest.approx(exact, rel=1.5e-2)
    # the geometry module's mass (its own blank formula): the blank's share against the
    # closed form here, i.e. webbed minus solid gear (the teeth cancel)
    rho = gs.material.density
    solid = GearSet(pinion=Gear(teeth=19, module=0.002, face_width=0.016, bore_radius=0.005),
                    wheel=WHEEL)
    w, b = g.web, g.face_width
    blank = -(b - w.thickness) * math.pi * (w.rim_radius ** 2 - w.hub_radius ** 2) \
        + (g.hub_width - b) * math.pi * (w.hub_radius ** 2 - g.bore_radius ** 2)
    assert pair_geometry(gs).pinion.mass - pair_geometry(solid).pinion.mass == \
        pytest.approx(rho * blank, rel=1e-12)
    x = m.nodes[np.unique(m.elements[:, :4])]
    r = np.hypot(x[:, 0], x[:, 1])
    w = g.web
    web_ring = (r > w.hub_radius * (1 + 1e-9)) & (r < w.rim_radius * (1 - 1e-9))
    lo, hi = w.offset - 0.5 * w.thickness, w.offset + 0.5 * w.thickness
    assert x[web_ring, 2].min() >= lo - 1e-9 and x[web_ring, 2].max() <= hi + 1e-9
    on_web = (r >= w.hub_radius * (1 - 1e-9)) & (r <= w.rim_radius * (1 + 1e-9))
    for face in (lo, hi):      # both web faces are there, at their offset positions
        assert np.sum(on_web & (np.abs(x[:, 2] - face) < 1e-9)) >= 10
    hub = r < w.hub_radius * (1 - 1e-9)
    np.testing.assert_allclose([x[hub, 2].min(), x[hub, 2].max()],
                               [-0.5 * g.hub_width, 0.5 * g.hub_width], atol=1e-9)
    zb = m.nodes[m.node_sets['pinion_bore'], 2]
    np.testing.assert_allclose([zb.min(), zb.max()], [-0.5 * g.hub_width, 0.5 * g.hub_width],
                               atol=1e-9)
    rb = np.hypot(*m.nodes[m.node_sets['pinion_bore'], :2].T)
    np.testing.assert_allclose(rb, g.bore_radius, rtol=1e-9)


def test_blank_validation_messages():
    g = _pinion()
    h_t = g.tooth_depth
    assert h_t == pytest.approx(2.25 * 0.002)
    # ISO 6336-3 rim limit s_R >= 0.5 h_t: refused below, with the limit and the fix named
    r_lim = g.root_radius - 0.5 * h_t
    with pytest.raises(ConfigError, match=r'web.rim_radius = .*ISO 6336-3 limit s_R >= 0.5 h_t'
                       r'.*web mapping'):
        _pinion(rim_radius=r_lim + 1e-5)
    ok = _pinion(rim_radius=r_lim - 1e-6)
    # between 0.5 and 1.2 h_t: accepted, with the ISO 6336-3 rim factor Y_B > 1 in the rating
    s_r = ok.rim_thickness
    assert ok.rim_factor == pytest.approx(1.6 * math.log(2.242 * h_t / s_r))
    assert ok.rim_factor > 1.0 and g.rim_factor >= 1.0
    assert Gear(teeth=19, module=0.002, face_width=0.016, bore_radius=0.005).rim_factor == 1.0
    solid = GearSet(pinion=Gear(teeth=19, module=0.002, face_width=0.016, bore_radius=0.005),
                    wheel=WHEEL)
    thin = GearSet(pinion=ok, wheel=WHEEL)
    ratio = rate_gearset(thin).sigma_f0[0] / rate_gearset(solid).sigma_f0[0]
    assert ratio == pytest.approx(ok.rim_factor, rel=1e-12)
    with pytest.raises(ConfigError,
                       match=r'web.offset = 0.006: allowed range \[-0.005, 0.005\] m'):
        _pinion(offset=0.006)
    with pytest.raises(ConfigError, match=r'web.hub_width = 0.007: allowed range \[0.01, 0.064\]'):
        _pinion(offset=0.002, hub_width=0.007)
    # the YAML edge names the gear
    data = yaml.safe_load(open('config/paper_gearset.yaml'))
    data['wheel']['web'] = {'hub_radius': 0.03, 'rim_radius': 0.091, 'thickness': 0.008}
    with pytest.raises(ConfigError, match=r'^wheel.web.rim_radius = 0.091: allowed range'):
        gearset_from_dict(data)
    data['wheel']['web'] = {'hub_radius': 0.03, 'rim_radius': 0.08, 'thickness': 0.008,
                            'offset': 0.01}
    with pytest.raises(ConfigError, match=r'^wheel.web.offset = 0.01: allowed range'):
        gearset_from_dict(data)


def _first_frequencies(gs, sizes, n=3):
    m = mesh_single_gear(gs, 'pinion', sizes=sizes, order=2)
    r = sens.solve_morphed(m, gs, gs, [], n, gears=('pinion',), derivatives=False)
    return r.frequencies


@pytest.mark.slow
def test_web_frequencies_converge_and_drop():
    """Refining the mesh of a rim + web gear converges its modes; a thinner web lowers them."""
    g = _pinion(thickness=0.006)
    gs = GearSet(pinion=g, wheel=WHEEL)
    coarse = MeshSize(tooth=2.5, body=6.0, fine=1.6, n_fillet=6, n_flank=8)
    f = [_first_frequencies(gs, MeshSize(tooth=t, body=2.4 * t, fine=0.64 * t, n_fillet=6,
                                         n_flank=8)) for t in (2.5, 1.8, 1.3)]
    err = [np.abs(fi / f[-1] - 1.0).max() for fi in f[:-1]]
    assert err[1] < err[0] < 4e-2, err        # the change shrinks as the mesh is refined
    f_c = f[0]
    thin = GearSet(pinion=_pinion(thickness=0.004), wheel=WHEEL)
    solid = GearSet(pinion=Gear(teeth=19, module=0.002, face_width=0.016, bore_radius=0.005),
                    wheel=WHEEL)
    f_thin = _first_frequencies(thin, coarse)
    f_solid = _first_frequencies(solid, coarse)
    assert f_thin[0] < f_c[0] < f_solid[0]


def test_paper_config_loads_unchanged():
    gs = load_gearset('config/paper_gearset.yaml')
    assert gs.wheel.web is None and gs.wheel.hub_width == gs.wheel.face_width
    assert gs.wheel.rim_factor == 1.0
