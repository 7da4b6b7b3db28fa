"""Rack-generated tooth profile against the involute, the rack itself and the trochoid."""

import dataclasses
import math

from gear_twin.model import profile as prof
from gear_twin.model.geometry import gear_geometry, involute
from gear_twin.model.params import ConfigError, Gear
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

GEARS = {
    'paper_pinion': Gear(teeth=38, module=0.003, face_width=0.02, bore_radius=0.015),
    'paper_wheel': Gear(teeth=65, module=0.003, face_width=0.02, bore_radius=0.02),
    'shifted_17': Gear(teeth=17, module=0.002, face_width=0.02, bore_radius=0.005,
                       profile_shift=0.5),
    'neg_shift_25deg': Gear(teeth=60, module=0.005, face_width=0.05, bore_radius=0.05,
                            profile_shift=-0.3, pressure_angle=math.radians(25.0),
                            root_fillet_coefficient=0.25),
    'small_rho_14deg': Gear(teeth=60, module=0.001, face_width=0.01, bore_radius=0.005,
                            pressure_angle=math.radians(14.5), root_fillet_coefficient=0.1,
                            dedendum_coefficient=1.4),
}


def _geom(gear):
    return gear_geometry(gear, gear.pressure_angle, 7850.0)


def _rack_signed_distance(gear, u, v):
    """
    Signed distance of rack-frame points (u, v) to the rack tooth (negative inside).

    Independent model of the basic rack: tooth |u| <= pi m / 4 + v tan(alpha) above its tip line
    v >= -h_fP m, corners rounded with radius rho. The rounded tooth is the sharp one eroded by
    rho then dilated by rho, so its distance is that of the eroded (convex) tooth minus rho.
    """
    m, a = gear.module, gear.pressure_angle
    rho = gear.root_fillet_coefficient * m
    # eroded tooth: tip line v >= v_c, flanks |u| <= u_c + (v - v_c) tan(a); corners (+-u_c, v_c)
    v_c = -gear.dedendum_coefficient * m + rho
    u_c = 0.25 * math.pi * m + v_c * math.tan(a) - rho / math.cos(a)
    au = np.abs(u)
    # half-plane distances (positive outside)
    d_tip = v_c - v
    d_flank = (au - u_c - (v - v_c) * math.tan(a)) * math.cos(a)
    inside = np.maximum(d_tip, d_flank)
    # outside distance to the eroded region: nearest of bottom segment and flank ray
    t = np.clip(au, 0.0, u_c)
    d_seg = np.hypot(au - t, v - v_c)
    e = np.array([math.sin(a), math.cos(a)])      # flank ray direction from (u_c, v_c)
    s = np.clip((au - u_c) * e[0] + (v - v_c) * e[1], 0.0, None)
    d_ray = np.hypot(au - u_c - s * e[0], v - v_c - s * e[1])
    outside = np.minimum(d_seg, d_ray)
    return np.where(inside <= 0.0, inside, outside) - rho


def _rack_distance_at_roll(gear, points, phi):
    """Rack-frame signed distance of tooth-frame points (drive side) when the gear turned phi."""
    z, m = gear.teeth, gear.module
    r = 0.5 * z * m
    ang = np.asarray(phi)[..., None] - math.pi / z    # space centred at +pi / z
    x = points[:, 0] * np.cos(ang) - points[:, 1] * np.sin(ang)
    y = points[:, 0] * np.sin(ang) + points[:, 1] * np.cos(ang)
    # Mirror the drive side onto the rack's +u flank convention (|u| makes it symmetric).
    return _rack_signed_distance(gear, y - r * np.asarray(phi)[..., None],
                                 x - (r + gear.profile_shift * m))


@pytest.mark.parametrize('name', sorted(GEARS))
def test_flank_is_the_involute(name):
    gear = GEARS[name]
    g = _geom(gear)
    tp = prof.tooth_profile(gear, n_fillet=20, n_flank=40)
    radius = np.hypot(tp.flank[:, 0], tp.flank[:, 1])
    psi = np.arctan2(tp.flank[:, 1], tp.flank[:, 0])
    alpha = gear.pressure_angle
    a_r = np.arccos(np.clip(g.base_radius / radius, -1.0, 1.0))
    psi_ref = g.pitch_thickness / (2.0 * g.pitch_radius) + involute(alpha) - involute(a_r)
    assert np.max(np.abs(psi - psi_ref) * radius) < 1e-9 * gear.module
    assert radius[0] == pytest.approx(tp.form_radius, rel=1e-12)
    assert radius[-1] == pytest.approx(g.tip_radius, rel=1e-12)
    # coast side is the mirror image
    coast = prof.involute_flank(gear, radius, side='coast')
    np.testing.assert_allclose(coast, tp.flank * [1.0, -1.0], atol=1e-15)


@pytest.mark.parametrize('name', sorted(GEARS))
def test_pitch_thickness_matches_geometry(name):
    gear = GEARS[name]
    g = _geom(gear)
    p = prof.involute_flank(gear, g.pitch_radius)[0]
    thickness = 2.0 * g.pitch_radius * math.atan2(p[1], p[0])   # arc, both flanks symmetric
    assert thickness == pytest.approx(g.pitch_thickness, rel=1e-12)
    # textbook: s = m (pi / 2 + 2 x tan(alpha))
    ref = gear.module * (0.5 * math.pi + 2.0 * gear.profile_shift * math.tan(gear.pressure_angle))
    assert thickness == pytest.approx(ref, rel=1e-12)


@pytest.mark.parametrize('name', sorted(GEARS))
def test_profile_is_the_rack_envelope(name):
    """Every profile point touches the rack at some roll angle and is never cut into."""
    gear = GEARS[name]
    tp = prof.tooth_profile(gear, n_fillet=15, n_flank=15)
    pts = np.concatenate([tp.fillet, tp.flank[1:-1]])
    phi = np.linspace(-0.9, 0.9, 36001) * (38.0 / gear.teeth) ** 0.5
    d = _rack_distance_at_roll(gear, pts, phi)   # (phi, points)
    tol = 1e-9 * gear.module
    assert d.min() > -tol                  # the rack never penetrates the generated profile
    for j in range(pts.shape[0]):
        i = int(np.argmin(d[:, j]))
        res = minimize_scalar(lambda f: float(_rack_distance_at_roll(gear, pts[j:j + 1],
                                                                     np.array([f]))[0, 0]),
                              bounds=(phi[max(i - 2, 0)], phi[min(i + 2, phi.size - 1)]),
                              method='bounded', options={'xatol': 1e-14})
        assert abs(res.fun) < tol, (j, res.fun)


@pytest.mark.parametrize('name', sorted(GEARS))
def test_fillet_is_offset_of_the_trochoid(name):
    gear = GEARS[name]
    m, z, a = gear.module, gear.teeth, gear.pressure_angle
    r = 0.5 * z * m
    rho = gear.root_fillet_coefficient * m
    # Textbook trochoid of the tip-radius centre (rack offset e = x m + v_c from the rolling
    # line, tangential position u_c): in the space-centred gear frame
    # X = (r + e) cos(phi) + (u_c + r phi) sin(phi), Y = -(r + e) sin(phi) + (u_c + r phi) cos(phi)
    v_c = -gear.dedendum_coefficient * m + rho
    u_c = 0.25 * math.pi * m + v_c * math.tan(a) - rho / math.cos(a)
    e = gear.profile_shift * m + v_c
    phi = np.linspace(-0.8, 0.8, 20001) * (38.0 / z) ** 0.5
    xx = (r + e) * np.cos(phi) + (u_c + r * phi) * np.sin(phi)
    yy = -(r + e) * np.sin(phi) + (u_c + r * phi) * np.cos(phi)
    b = math.pi / z   # to the tooth frame (drive side = mirror of the coast side)
    ref = np.stack([xx * math.cos(b) + yy * math.sin(b),
                    xx * math.sin(b) - yy * math.cos(b)], axis=-1)
    np.testing.assert_allclose(prof.trochoid(gear, phi), ref, atol=1e-15)
    theta = np.linspace(0.0, prof.fillet_end_parameter(gear), 25)
    fil = prof.root_fillet(gear, theta)
    dist = np.hypot(fil[:, None, 0] - ref[None, :, 0], fil[:, None, 1] - ref[None, :, 1])
    # sampled minimum distance: the true one is below it by at most the chord sag
    step = np.max(np.hypot(*np.diff(ref, axis=0).T))
    dmin = dist.min(axis=1)
    assert np.all(dmin >= rho - 1e-9 * m)
    assert np.all(dmin - rho < step ** 2 / rho + 1e-9 * m)
    # root point on the root circle, form point on the involute and tangent to it
    g = _geom(gear)
    assert np.hypot(*fil[0]) == pytest.approx(g.root_radius, rel=1e-12)
    f2 = prof.root_fillet(gear, theta[-1] - np.array([1e-6, 0.0]))
    r_form = prof.form_radius(gear)
    i2 = prof.involute_flank(gear, [r_form, r_form * (1.0 + 1e-7)])
    np.testing.assert_allclose(f2[1], i2[0], atol=1e-11 * m)
    t1 = (f2[1] - f2[0]) / np.linalg.norm(f2[1] - f2[0])
    t2 = (i2[1] - i2[0]) / np.linalg.norm(i2[1] - i2[0])
    assert r_form > g.base_radius * (1.0 - 1e-12)
    assert np.dot(t1, t2) > 1.0 - 1e-8


def test_undercut_detection():
    # textbook limit without a tip radius: z_min = 2 (h_fP - x) / sin^2(alpha) = 17.1 (20 deg)
    base = {'module': 0.002, 'face_width': 0.02, 'bore_radius': 0.004,
            'root_fillet_coefficient': 0.0}
    # params.Gear refuses the undercut gear itself; the profile's own test agrees on both sides.
    with pytest.raises(ConfigError, match='undercut'):
        Gear(teeth=16, **base, profile_shift=0.3)   # 2 (1.25 - .3) / .117 = 16.24
    assert prof.is_undercut(_unchecked_gear(teeth=15, **base, profile_shift=0.3))
    assert not prof.is_undercut(Gear(teeth=17, **base, profile_shift=0.3))
    assert not any(prof.is_undercut(g) for g in GEARS.values())
    # 14.5 deg, h_fP = 1.4, rho = 0.1: z_min = 2 (1.4 - 0.1 (1 - sin a)) / sin^2 a = 42.3
    g14 = {**GEARS['small_rho_14deg'].__dict__}
    assert prof.is_undercut(_unchecked_gear(**{**g14, 'teeth': 42}))
    assert not prof.is_undercut(Gear(**{**g14, 'teeth': 43}))
    with pytest.raises(ValueError, match='undercuts this gear'):
        prof.tooth_profile(_unchecked_gear(**{**g14, 'teeth': 40}))


def _unchecked_gear(**fields):
    """Build a Gear without its validation (to probe the profile's own undercut test)."""
    gear = object.__new__(Gear)
    defaults = {f.name: f.default for f in dataclasses.fields(Gear)
                if f.default is not dataclasses.MISSING}
    for name, value in {**defaults, **fields}.items():
        object.__setattr__(gear, name, value)
    return gear


def test_flank_normal_is_tangent_to_base_circle():
    gear = GEARS['paper_pinion']
    g = _geom(gear)
    radius = np.linspace(prof.form_radius(gear), g.tip_radius, 7)
    p = prof.involute_flank(gear, radius)
    n = prof.flank_normal(gear, radius)
    # distance of the normal line from the centre equals the base radius
    dist = np.abs(p[:, 0] * n[:, 1] - p[:, 1] * n[:, 0])
    np.testing.assert_allclose(dist, g.base_radius, rtol=1e-12)
    # outward: normal has a positive component along the tangential (+y) side of the tooth
    dp = prof.involute_flank(gear, radius * (1.0 + 1e-7)) - p
    np.testing.assert_allclose(np.einsum('ij,ij->i', n, dp) / np.hypot(*dp.T), 0.0, atol=1e-6)
    assert np.all(n[:, 1] > 0.0)


def test_rack_tip_radius_too_large_rejected():
    gear = Gear(teeth=40, module=0.002, face_width=0.02, bore_radius=0.01,
                root_fillet_coefficient=0.5)
    with pytest.raises(ValueError, match='rack tip radius does not fit'):
        prof.tooth_profile(gear)
