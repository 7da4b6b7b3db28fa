"""
Spur-gear geometry: radii, centre distance, path of contact, contact ratio, inertia.

All lengths in m, angles in rad, inertia in kg m^2. The line of action is parametrised by the
distance s (m) from the start of active contact A (where the wheel tip meets the pinion flank)
towards the end of contact E, s in [0, g_alpha].

Mesh phase convention, used everywhere in gear_twin: the mesh phase phi in [0, 1) is the fraction
of one base pitch p_b travelled since a new tooth pair entered contact at A. At phase phi the tooth
pairs in contact are at s_j = (phi + j) p_b for j = 0, 1, ... while s_j <= g_alpha, so two pairs
carry the load for phi < eps_alpha - 1 and one pair for the rest of the cycle (1 < eps_alpha < 2).
"""

from dataclasses import dataclass
import math

from gear_twin.model.errors import ConfigError
import numpy as np


def involute(alpha):
    """Involute function inv(alpha) = tan(alpha) - alpha (rad)."""
    return np.tan(alpha) - alpha


def inverse_involute(value, tol=1e-15):
    """Pressure angle (rad) whose involute function equals value (Newton iteration)."""
    value = float(value)
    if value < 0.0:
        raise ValueError(f'inverse_involute: value {value!r} must be >= 0')
    a = (3.0 * value) ** (1.0 / 3.0)  # series start, inv(a) ~ a^3 / 3
    for _ in range(60):
        f = math.tan(a) - a - value
        step = f / math.tan(a) ** 2 if a > 0 else 0.0
        a -= step
        if abs(step) < tol:
            break
    return a


@dataclass(frozen=True)
class GearGeometry:
    """Derived geometry of one gear (m, rad, kg, kg m^2)."""

    teeth: int
    pitch_radius: float
    base_radius: float
    tip_radius: float
    root_radius: float
    working_pitch_radius: float
    pitch_thickness: float   # circular tooth thickness on the reference circle (m)
    tip_thickness: float     # circular tooth thickness on the tip circle (m)
    mass: float
    inertia: float           # polar mass moment of inertia of the blank + extra inertia
    reduced_mass: float      # J / r_b^2, paper eq. 16 (kg)

    def tooth_thickness(self, radius):
        """Circular tooth thickness (m) at a radius >= base radius (array-friendly)."""
        r = np.asarray(radius, dtype=float)
        alpha_r = np.arccos(np.clip(self.base_radius / r, -1.0, 1.0))
        alpha = math.acos(self.base_radius / self.pitch_radius)
        return 2.0 * r * (self.pitch_thickness / (2.0 * self.pitch_radius)
                          + involute(alpha) - involute(alpha_r))


@dataclass(frozen=True)
class PairGeometry:
    """Derived geometry of the pair in mesh (m, rad)."""

    pinion: GearGeometry
    wheel: GearGeometry
    centre_distance: float
    working_pressure_angle: float
    base_pitch: float
    path_of_contact: float    # g_alpha, length of the path of contact A..E (m)
    approach_start: float     # T1A: distance from the pinion's tangent point T1 to A (m)
    line_of_action: float     # T1T2 = a sin(alpha_w) (m)
    contact_ratio: float      # transverse contact ratio eps_alpha (-)
    gear_ratio: float         # u = z2 / z1 (-)
    equivalent_mass: float    # m_e = m_r1 m_r2 / (m_r1 + m_r2) (kg)

    @property
    def pitch_point(self):
        """Position s of the pitch point C on the path of contact (m)."""
        return self.pinion.base_radius * math.tan(self.working_pressure_angle) \
            - self.approach_start

    def roll_distance_pinion(self, s):
        """Distance T1-Y (m) of contact point s: the pinion roll length."""
        return self.approach_start + np.asarray(s, dtype=float)

    def roll_distance_wheel(self, s):
        """Distance T2-Y (m) of contact point s: the wheel roll length."""
        return self.line_of_action - self.approach_start - np.asarray(s, dtype=float)

    def contact_radius_pinion(self, s):
        """Radius on the pinion (m) of the contact point at s."""
        return np.hypot(self.pinion.base_radius, self.roll_distance_pinion(s))

    def contact_radius_wheel(self, s):
        """Radius on the wheel (m) of the contact point at s."""
        return np.hypot(self.wheel.base_radius, self.roll_distance_wheel(s))

    def contact_positions(self, phase):
        """
        Positions s (m) of the tooth pairs in contact at mesh phase phase in [0, 1).

        Returns an array of shape (..., 2): pair j = 0 entered last, j = 1 is the one ahead;
        positions beyond the end of contact are NaN (that pair is out of mesh).
        """
        phase = np.mod(np.asarray(phase, dtype=float), 1.0)
        s = (phase[..., None] + np.arange(2.0)) * self.base_pitch
        return np.where(s <= self.path_of_contact * (1.0 + 1e-12), s, np.nan)

    def double_contact(self, phase):
        """Return True where two tooth pairs are in contact at mesh phase phase."""
        return np.mod(np.asarray(phase, dtype=float), 1.0) < self.contact_ratio - 1.0


def _blank_mass_properties(gear, geom_radii, density):
    """
    Mass (kg) and polar inertia (kg m^2) of a gear blank with its teeth.

    Rim + body: annulus bore..root at full face width, minus a web recess if any, plus (minus)
    the hub standing proud of (recessed into) the faces. Teeth: z times
    the integral over the tooth of r^2 dA, using the involute tooth thickness above the base
    circle and the base-circle thickness below it (the fillet region), integrated numerically.
    """
    r_bore = gear.bore_radius
    r_f, r_a, r_b, thickness_at = geom_radii
    b = gear.face_width
    mass = density * b * math.pi * (r_f ** 2 - r_bore ** 2)
    inertia = density * b * 0.5 * math.pi * (r_f ** 4 - r_bore ** 4)
    if gear.web is not None:
        w = gear.web
        recess = b - w.thickness          # both faces together, whatever the web offset
        mass -= density * recess * math.pi * (w.rim_radius ** 2 - w.hub_radius ** 2)
        inertia -= density * recess * 0.5 * math.pi * (w.rim_radius ** 4 - w.hub_radius ** 4)
        proud = gear.hub_width - b        # hub wider (> 0) or narrower (< 0) than the rim
        mass += density * proud * math.pi * (w.hub_radius ** 2 - r_bore ** 2)
        inertia += density * proud * 0.5 * math.pi * (w.hub_radius ** 4 - r_bore ** 4)
    r = np.linspace(r_f, r_a, 2001)
    s = thickness_at(np.maximum(r, r_b))
    s = np.clip(s, 0.0, None)
    mass += density * b * gear.teeth * np.trapezoid(s, r)
    inertia += density * b * gear.teeth * np.trapezoid(s * r ** 2, r)
    return mass, inertia


def gear_geometry(gear, working_pressure_angle, density):
    """Compute the geometry of one gear at the pair's working pressure angle."""
    m, z, alpha, x = gear.module, gear.teeth, gear.pressure_angle, gear.profile_shift
    r = 0.5 * z * m
    r_b = r * math.cos(alpha)
    r_a = r + m * (gear.addendum_coefficient + x)
    r_f = r - m * (gear.dedendum_coefficient - x)
    s_p = m * (0.5 * math.pi + 2.0 * x * math.tan(alpha))

    def thickness_at(radius):
        radius = np.asarray(radius, dtype=float)
        a_r = np.arccos(np.clip(r_b / radius, -1.0, 1.0))
        return 2.0 * radius * (s_p / (2.0 * r) + involute(alpha) - involute(a_r))

    mass, inertia = _blank_mass_properties(gear, (r_f, r_a, r_b, thickness_at), density)
    inertia += gear.extra_inertia
    return GearGeometry(
        teeth=z, pitch_radius=r, base_radius=r_b, tip_radius=r_a, root_radius=r_f,
        working_pitch_radius=r_b / math.cos(working_pressure_angle),
        pitch_thickness=s_p, tip_thickness=float(thickness_at(r_a)),
        mass=mass, inertia=inertia, reduced_mass=inertia / r_b ** 2)


def working_pressure_angle(pinion, wheel, centre_distance=None):
    """
    Working pressure angle alpha_w (rad) and centre distance a (m) of a pair.

    With a given centre distance, cos(alpha_w) = a0 cos(alpha) / a; otherwise alpha_w follows
    from the profile-shift sum, inv(alpha_w) = inv(alpha) + 2 tan(alpha) (x1 + x2) / (z1 + z2).
    """
    alpha = pinion.pressure_angle
    a0 = 0.5 * pinion.module * (pinion.teeth + wheel.teeth)
    if centre_distance is not None:
        return math.acos(a0 * math.cos(alpha) / centre_distance), float(centre_distance)
    shift_sum = pinion.profile_shift + wheel.profile_shift
    inv_w = involute(alpha) + 2.0 * math.tan(alpha) * shift_sum / (pinion.teeth + wheel.teeth)
    alpha_w = inverse_involute(inv_w)
    return alpha_w, a0 * math.cos(alpha) / math.cos(alpha_w)


def pair_geometry(gearset):
    """Compute the geometry of the gear set's pair in mesh (rigid supports)."""
    alpha_w, a = working_pressure_angle(gearset.pinion, gearset.wheel, gearset.centre_distance)
    g1 = gear_geometry(gearset.pinion, alpha_w, gearset.material.density)
    g2 = gear_geometry(gearset.wheel, alpha_w, gearset.material.density)
    line = a * math.sin(alpha_w)
    e1 = math.sqrt(g1.tip_radius ** 2 - g1.base_radius ** 2)
    e2 = math.sqrt(g2.tip_radius ** 2 - g2.base_radius ** 2)
    t1a = line - e2
    if t1a <= 0.0:
        raise ConfigError(f'wheel.teeth = {gearset.wheel.teeth}: the wheel tip passes the pinion'
                          f' base circle (involute interference, T1A = {t1a * 1e3:.3f} mm);'
                          ' reduce the wheel addendum or shift the pinion profile')
    if line - e1 <= 0.0:
        raise ConfigError(f'pinion.teeth = {gearset.pinion.teeth}: the pinion tip passes the wheel'
                          ' base circle (involute interference)')
    g_alpha = e1 + e2 - line
    p_b = math.pi * gearset.pinion.module * math.cos(gearset.pinion.pressure_angle)
    m1, m2 = g1.reduced_mass, g2.reduced_mass
    return PairGeometry(
        pinion=g1, wheel=g2, centre_distance=a, working_pressure_angle=alpha_w,
        base_pitch=p_b, path_of_contact=g_alpha, approach_start=t1a, line_of_action=line,
        contact_ratio=g_alpha / p_b, gear_ratio=gearset.wheel.teeth / gearset.pinion.teeth,
        equivalent_mass=m1 * m2 / (m1 + m2))
