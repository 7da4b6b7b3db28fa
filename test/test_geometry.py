"""Spur-gear geometry against textbook formulas and the values in physics.md."""

import math

from gear_twin.model.geometry import inverse_involute, involute, pair_geometry
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
import numpy as np
import pytest


@pytest.fixture(scope='module')
def geom():
    return pair_geometry(load_gearset(default_gearset_path()))


def test_radii_and_centre_distance(geom):
    assert geom.pinion.pitch_radius == pytest.approx(0.057, rel=1e-12)
    assert geom.wheel.pitch_radius == pytest.approx(0.0975, rel=1e-12)
    assert geom.pinion.base_radius == pytest.approx(0.053562, abs=1e-6)
    assert geom.wheel.base_radius == pytest.approx(0.091620, abs=1e-6)
    assert geom.pinion.tip_radius == pytest.approx(0.060, rel=1e-12)
    assert geom.pinion.root_radius == pytest.approx(0.05325, rel=1e-12)
    assert geom.centre_distance == pytest.approx(0.1545, rel=1e-12)
    assert geom.working_pressure_angle == pytest.approx(math.radians(20.0), rel=1e-12)


def test_contact_ratio_two_formulas(geom):
    # Second formula: eps = [z1 (tan a_a1 - tan a_w) + z2 (tan a_a2 - tan a_w)] / (2 pi).
    g1, g2 = geom.pinion, geom.wheel
    ta1 = math.tan(math.acos(g1.base_radius / g1.tip_radius))
    ta2 = math.tan(math.acos(g2.base_radius / g2.tip_radius))
    tw = math.tan(geom.working_pressure_angle)
    eps = (38 * (ta1 - tw) + 65 * (ta2 - tw)) / (2.0 * math.pi)
    assert geom.contact_ratio == pytest.approx(eps, rel=1e-12)
    assert geom.contact_ratio == pytest.approx(1.750, abs=5e-4)


def test_pitch_point_and_contact_positions(geom):
    # The contact point at the pitch point lies on the pitch circles of both gears.
    sc = geom.pitch_point
    assert geom.contact_radius_pinion(sc) == pytest.approx(0.057, rel=1e-12)
    assert geom.contact_radius_wheel(sc) == pytest.approx(0.0975, rel=1e-12)
    # Start and end of contact: wheel tip at s = 0, pinion tip at s = g_alpha.
    assert geom.contact_radius_wheel(0.0) == pytest.approx(geom.wheel.tip_radius, rel=1e-12)
    assert geom.contact_radius_pinion(geom.path_of_contact) == pytest.approx(
        geom.pinion.tip_radius, rel=1e-12)
    phase = np.linspace(0.0, 0.999, 1000)
    s = geom.contact_positions(phase)
    double = geom.double_contact(phase)
    assert np.array_equal(np.isfinite(s[:, 1]), double)
    assert np.mean(double) == pytest.approx(geom.contact_ratio - 1.0, abs=2e-3)


def test_inverse_involute_round_trip():
    for a in np.radians([5.0, 14.5, 20.0, 25.0, 32.0]):
        assert inverse_involute(involute(a)) == pytest.approx(a, rel=1e-13)


def test_tooth_thickness_at_pitch_and_tip(geom):
    g = geom.pinion
    assert g.tooth_thickness(g.pitch_radius) == pytest.approx(math.pi * 0.003 / 2, rel=1e-12)
    assert 0.2 * 0.003 < g.tip_thickness < 0.5 * math.pi * 0.003


def test_blank_inertia_between_bounding_annuli(geom):
    gs = load_gearset(default_gearset_path())
    for gear, g in ((gs.pinion, geom.pinion), (gs.wheel, geom.wheel)):
        rho, b, ri = gs.material.density, gear.face_width, gear.bore_radius
        lower = rho * b * math.pi / 2 * (g.root_radius ** 4 - ri ** 4)
        upper = rho * b * math.pi / 2 * (g.tip_radius ** 4 - ri ** 4)
        # The teeth fill roughly half of the annulus root..tip.
        half = 0.5 * (lower + upper)
        assert lower < g.inertia < upper
        assert g.inertia == pytest.approx(half, rel=0.02)
        assert g.reduced_mass == pytest.approx(g.inertia / g.base_radius ** 2, rel=1e-15)
