# noqa: A005 (the module name profile is the FE tooth profile, not the stdlib profiler)
"""
Transverse tooth profile of a spur gear cut by the standard basic rack.

The profile is generated, not drawn: the rack of ``params.Gear`` (pressure angle alpha, tool
addendum h_fP* m, tip radius rho_fP* m, profile shift x m) rolls on the pitch circle, and the gear
outline is the envelope of the rack. The straight rack flank envelopes the involute of the base
circle; the rack tip radius envelopes the root fillet, an offset (by rho) of the trochoid traced
by the centre of the rack tip radius; the rack tip line cuts the root circle.

Frames and sides (used by the mesher and everything downstream):

- Tooth frame: gear centre at the origin, tooth centre line on +x, angles counter-clockwise.
- The *drive* flank is the +y side (the flank that leads when the gear turns counter-clockwise;
  for the pair placement of ``gear_twin.fe.mesh`` it is the loaded flank of both gears when the
  pinion drives counter-clockwise). The *coast* flank is its mirror image (y -> -y).

Generation (space-centred rack frame, fixed frame X radial, Y tangential): a rack point (u, v),
u along the rack pitch line, v outward from the rack reference line, sits at
(r + x m + v, u + r phi) when the gear has turned by phi; the gear-frame point is that rotated by
-phi. The rack tooth that cuts the space centred on the gear's +X axis has its flank at
u = pi m / 4 + v tan(alpha) and its tip-radius centre at
v_c = -h_fP m + rho, u_c = pi m / 4 + v_c tan(alpha) - rho / cos(alpha).
A point of the rack touches the gear where the common normal passes through the pitch point
I = (r, 0) (the instantaneous centre of the rolling).

All lengths in m, angles in rad.
"""

from dataclasses import dataclass
import math

import numpy as np


@dataclass(frozen=True)
class RackCutter:
    """The basic rack of one gear, in the rack frame (m)."""

    pitch_radius: float      # r = z m / 2
    shift: float             # x m, rack reference line at r + x m from the gear centre
    pressure_angle: float    # alpha (rad)
    module: float            # m
    tip_depth: float         # h_fP m: rack tip line below its reference line
    tip_radius: float        # rho_fP m
    centre_u: float          # u_c of the tip-radius centre (drive-generating flank side)
    centre_v: float          # v_c of the tip-radius centre


def rack_cutter(gear):
    """
    Return the basic rack that cuts gear (a params.Gear).

    Raises ValueError when the rack tip radius does not fit on the rack tooth tip (the two tip
    radii would overlap: u_c < 0).
    """
    m, alpha = gear.module, gear.pressure_angle
    rho = gear.root_fillet_coefficient * m
    v_c = -gear.dedendum_coefficient * m + rho
    u_c = 0.25 * math.pi * m + v_c * math.tan(alpha) - rho / math.cos(alpha)
    if u_c < 0.0:
        raise ValueError(
            f'root_fillet_coefficient = {gear.root_fillet_coefficient:g}: the rack tip radius'
            f' does not fit on the rack tooth tip for dedendum {gear.dedendum_coefficient:g}'
            f' and pressure angle {math.degrees(alpha):g} deg')
    return RackCutter(pitch_radius=0.5 * gear.teeth * m, shift=gear.profile_shift * m,
                      pressure_angle=alpha, module=m, tip_depth=gear.dedendum_coefficient * m,
                      tip_radius=rho, centre_u=u_c, centre_v=v_c)


def _to_tooth_frame(rack, teeth, phi, x_fixed, y_fixed, side):
    """Rotate fixed-frame points by -phi, then into the tooth frame on the given side."""
    c, s = np.cos(phi), np.sin(phi)
    xg = x_fixed * c + y_fixed * s
    yg = -x_fixed * s + y_fixed * c
    # Space-centred gear frame -> tooth frame: rotate by -pi/z (the generated flank is the
    # coast flank of the tooth centred on +x); mirror for the drive flank.
    b = -math.pi / teeth
    xt = xg * math.cos(b) - yg * math.sin(b)
    yt = xg * math.sin(b) + yg * math.cos(b)
    if side == 'drive':
        yt = -yt
    elif side != 'coast':
        raise ValueError(f'side = {side!r}: allowed drive, coast')
    return np.stack([xt, yt], axis=-1)


def involute_flank(gear, radius, side='drive'):
    """
    Points (n, 2) of the rack-generated flank at the given radii (m), tooth frame.

    Each point is where the straight rack flank touches the gear: the foot of the normal from the
    pitch point onto the flank, at signed distance t = r sin(alpha) - sqrt(R^2 - r_b^2) from it.
    """
    rack = rack_cutter(gear)
    r, a, xm = rack.pitch_radius, rack.pressure_angle, rack.shift
    rb = r * math.cos(a)
    radius = np.atleast_1d(np.asarray(radius, dtype=float))
    if np.any(radius < rb * (1.0 - 1e-12)):
        raise ValueError(f'involute_flank: radius below the base radius {rb:g} m')
    t = r * math.sin(a) - np.sqrt(np.clip(radius ** 2 - rb ** 2, 0.0, None))
    phi = (t / math.cos(a) + xm * math.tan(a) - 0.25 * math.pi * rack.module) / r
    return _to_tooth_frame(rack, gear.teeth, phi, r - t * math.sin(a), t * math.cos(a), side)


def fillet_parameter_range(gear):
    """Range [0, pi/2 - alpha] of the rack tip-radius angle theta that generates the fillet."""
    return 0.0, 0.5 * math.pi - gear.pressure_angle


def root_fillet(gear, theta, side='drive'):
    """
    Points (n, 2) of the rack-generated root fillet, tooth frame.

    theta is the angle on the rack tip radius measured from the tip line (0: the point on the
    root circle) towards the flank (pi/2 - alpha: tangent to the flank, the form point). The
    contact normal through the pitch point I gives the roll: C - I = lam (-cos theta, sin theta)
    with C the tip-radius centre, and the gear point is I + (lam + rho) (-cos theta, sin theta).
    """
    rack = rack_cutter(gear)
    r, xm, rho = rack.pitch_radius, rack.shift, rack.tip_radius
    theta = np.atleast_1d(np.asarray(theta, dtype=float))
    lam = -(xm + rack.centre_v) / np.cos(theta)
    phi = (lam * np.sin(theta) - rack.centre_u) / r
    d = lam + rho
    return _to_tooth_frame(rack, gear.teeth, phi, r - d * np.cos(theta), d * np.sin(theta), side)


def trochoid(gear, phi, side='drive'):
    """Path (n, 2) of the rack tip-radius centre in the tooth frame at roll angles phi (rad)."""
    rack = rack_cutter(gear)
    phi = np.atleast_1d(np.asarray(phi, dtype=float))
    x = np.full_like(phi, rack.pitch_radius + rack.shift + rack.centre_v)
    y = rack.centre_u + rack.pitch_radius * phi
    return _to_tooth_frame(rack, gear.teeth, phi, x, y, side)


def is_undercut(gear):
    """Return True when the rack tip radius cuts into the involute (undercut, roll t > r sin a)."""
    rack = rack_cutter(gear)
    a = rack.pressure_angle
    t_form = rack.tip_radius - (rack.shift + rack.centre_v) / math.sin(a)
    return t_form > rack.pitch_radius * math.sin(a)


def fillet_end_parameter(gear):
    """
    Rack tip-radius angle theta (rad) where the fillet meets the involute: pi/2 - alpha.

    Raises ValueError for an undercut gear (the rack flank runs below the interference point
    and cuts the involute near the base circle): the FE profile does not model undercut.
    """
    if is_undercut(gear):
        rack = rack_cutter(gear)
        a = rack.pressure_angle
        x_min = (gear.dedendum_coefficient - gear.root_fillet_coefficient * (1.0 - math.sin(a))
                 - 0.5 * gear.teeth * math.sin(a) ** 2)
        raise ValueError(f'teeth = {gear.teeth}, profile_shift = {gear.profile_shift:g}: the'
                         ' basic rack undercuts this gear (its straight flank reaches below the'
                         ' interference point); the FE profile needs profile_shift >='
                         f' {x_min:.4f}')
    return fillet_parameter_range(gear)[1]


def form_radius(gear):
    """Radius (m) where the fillet meets the involute (the form circle)."""
    p = root_fillet(gear, fillet_end_parameter(gear))[0]
    return float(np.hypot(p[0], p[1]))


def root_radius(gear):
    """Root-circle radius (m) cut by the rack tip line."""
    return 0.5 * gear.teeth * gear.module - gear.module * (
        gear.dedendum_coefficient - gear.profile_shift)


def tip_radius(gear):
    """Tip-circle radius (m)."""
    return 0.5 * gear.teeth * gear.module + gear.module * (
        gear.addendum_coefficient + gear.profile_shift)


@dataclass(frozen=True)
class ToothProfile:
    """
    One tooth outline in the tooth frame (m), drive side; the coast side is its mirror (y -> -y).

    ``fillet`` runs from the root circle to the form circle, ``flank`` from the form circle to the
    tip circle; both include their end points (shared with the neighbouring segment). The root
    arc of the space runs from ``fillet[0]`` to the space centre line at angle pi / z, the tip arc
    from ``flank[-1]`` to the tooth centre line.
    """

    teeth: int
    root_radius: float
    form_radius: float
    tip_radius: float
    fillet: np.ndarray       # (nf, 2)
    flank: np.ndarray        # (ni, 2)

    def mirrored(self, points):
        """Return the coast-side image of drive-side points."""
        return np.asarray(points) * np.array([1.0, -1.0])


def tooth_profile(gear, n_fillet=12, n_flank=16):
    """
    Sample the drive side of one tooth.

    The fillet gets n_fillet points uniform in theta, the involute n_flank points uniform in
    roll length from the form circle to the tip circle. Undercut gears keep the part of the
    involute above the point where the fillet cuts it.

    Raises ValueError when the gear has no involute above the form circle (pointed or undercut).
    """
    if n_fillet < 2 or n_flank < 2:
        raise ValueError('tooth_profile: need at least 2 points per segment')
    t0 = fillet_parameter_range(gear)[0]
    t1 = fillet_end_parameter(gear)
    fillet = root_fillet(gear, np.linspace(t0, t1, n_fillet))
    rb = 0.5 * gear.teeth * gear.module * math.cos(gear.pressure_angle)
    r_form = float(np.hypot(*fillet[-1]))
    r_tip = tip_radius(gear)
    if r_form >= r_tip:
        raise ValueError(f'tooth_profile: form radius {r_form:g} m >= tip radius {r_tip:g} m')
    roll = np.linspace(math.sqrt(max(r_form ** 2 - rb ** 2, 0.0)),
                       math.sqrt(r_tip ** 2 - rb ** 2), n_flank)
    radii = np.sqrt(rb ** 2 + roll ** 2)
    radii[0], radii[-1] = max(r_form, rb), r_tip
    flank = involute_flank(gear, radii)
    flank[0] = fillet[-1]   # the same point to round-off (undercut: to 1e-15 rad); shared
    return ToothProfile(teeth=gear.teeth, root_radius=root_radius(gear), form_radius=r_form,
                        tip_radius=r_tip, fillet=fillet, flank=flank)


def flank_normal(gear, radius, side='drive'):
    """
    Return unit outward normals (n, 2) of the involute flank at the given radii, tooth frame.

    The normal of an involute is tangent to the base circle: on the drive flank at polar angle
    psi and local pressure angle alpha_R it points along angle psi + pi/2 - alpha_R.
    """
    radius = np.atleast_1d(np.asarray(radius, dtype=float))
    p = involute_flank(gear, radius, 'drive')
    psi = np.arctan2(p[:, 1], p[:, 0])
    rb = 0.5 * gear.teeth * gear.module * math.cos(gear.pressure_angle)
    a_r = np.arccos(np.clip(rb / radius, -1.0, 1.0))
    ang = psi + 0.5 * math.pi - a_r
    n = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    if side == 'coast':
        n[:, 1] = -n[:, 1]
    return n
