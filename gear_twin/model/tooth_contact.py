"""
Loaded tooth contact analysis (LTCA) of a spur pair: per-pair stiffness and unloaded separation.

Every tooth pair that can touch at mesh phase phi (the convention of ``gear_twin.model.geometry``)
is a *slot* j of the ``gear_twin.model.pairs.PairTable``: slot j holds pair number m = n +
offset[j] during mesh cycle n, with offsets (1, 0, -1, -2), so slot j sits at s_j = (phi -
offset[j]) p_b along the line of action from A. Slot 0 is the approach zone (s < 0: the wheel's
tip corner meets the pinion flank before the theoretical start of contact), slots 1 and 2 the
theoretical path (0 <= s <= g_alpha) and its recess extension (s > g_alpha: the pinion's tip
corner), slot 3 the far recess zone.

Per pair:
- **Compliance** c_j(s, F_j) = c_pinion(s) + c_wheel(s) + w(s, F_j) / F_j (m/N): tooth
  bending, shear, axial compression, fillet/foundation and body, from the FE unit loads the
  modal basis holds (``fe_compliance``) or, without a basis, from the potential-energy method
  (``analytic_compliance``: Yang-Lin / Tian beam energies over the generated tooth outline,
  Sainsot's fillet foundation, the blank twist), both the deflection of the tooth centre-line
  points on the line of action; plus the flank contact ``LineContact``, Weber's flattening of
  both teeth between the contact and those centre lines under the Hertzian pressure of the
  pair's own load (logarithmic in F_j), which both routes share. The FE unit loads are
  evaluated at the centre line, 1.2-3.1 mm from the load, outside its near field: halving the
  slab basis's element size changes them by < 1 % (measured, bench/ltca.py's slab), so they
  carry no mesh-dependent indentation to remove. Neighbouring pairs are coupled by the body
  (``cross_compliance`` of the basis; the blank twist of the analytic route).
  Outside the theoretical path the corner-loaded tooth keeps its tip value and the flank-loaded
  tooth its value at the end of the path (the basis has no load positions beyond it).
- **Unloaded separation** r_j(phi) (m, along the line of action, positive = the flanks must
  approach by r_j before the pair touches): the tip-corner gap outside the theoretical path
  (``corner_gap``, exact involute geometry), the tip and root relief of both gears
  (``relief``) and the ISO 1328 pitch and profile deviations of the two teeth of the pair
  (``tooth_deviations``; per tooth, so a table with deviations holds lcm(z1, z2) mesh cycles).

The static solve (``solve_loaded``) finds the mesh deflection delta and the pair loads F_j >= 0
with sum F_j = W and (C F)_j + w_j(F_j) + r_j = delta where F_j > 0, >= delta where F_j = 0:
a fixed point on the contact secant around the exact linear complementarity solve
(``solve_contact``, all active sets of the <= 4 slots), converged to 1e-10.
delta over the mesh cycle is the loaded static transmission error (LSTE) along the line of action;
W / (delta - min_j r_j) the secant and 1^T C_A^-1 1 (with dw/dF) the tangent mesh stiffness.

``pair_table`` gives the ``PairTable`` the dynamics integrate: F = sum k_j max(0, delta - c_s F
- r_j), the coupling being a body compliance c_s common to all pairs (``series_compliance``, the
blank twist between bore and rim) in series with the pair stiffnesses k_j = 1 / (c_jj - c_s),
the contact term linearised at each pair's load at the table's design torque.

All SI (m, N, rad). No ROS imports.
"""

from dataclasses import dataclass, replace
import itertools
import math

from gear_twin.model.geometry import pair_geometry
from gear_twin.model.profile import tooth_profile
import numpy as np

SLOT_OFFSETS = (1, 0, -1, -2)       # pair number m = cycle + offset; slot s = (phi - offset) p_b
MAX_CORNER_GAP = 100e-6             # pairs farther apart than this (m) cannot touch (inf)
# Adaptive cells of the pair table (see adaptive_cells): k and r are quadratic in phase inside a
# cell (through their values at its start, middle and end); the pair stiffness within 0.1 % of
# that quadratic and the separation within 2 nm of it up to 2 um of separation, then within
# 0.1 % of it (a corner 50 um away needs no nm accuracy). At these tolerances the static LSTE
# and the pair loads hold those of a 2000-cell uniform reference table (tested, at 0.5, 1 and
# 2 x the rated load) with 11 cells per base pitch on the paper's pair: the cells a step
# crosses set the dynamics' cost. (The piecewise-constant k and linear r of the tables before
# needed 76 cells for a 1 % k tolerance and the same r tolerance.)
STIFFNESS_TOLERANCE = 1e-3
SEPARATION_TOLERANCE = 2e-9         # m
SEPARATION_REFERENCE = 2e-6         # m
GEARS = ('pinion', 'wheel')

# Sainsot, Velex, Duverger (2004), fillet-foundation coefficients X = A / theta_f^2 + B h_f^2
# + C h_f / theta_f + D / theta_f + E h_f + F for X = L*, M*, P*, Q*.
SAINSOT = {
    'L': (-5.574e-5, -1.9986e-3, -2.3015e-4, 4.7702e-3, 0.0271, 6.8045),
    'M': (60.111e-5, 28.100e-3, -83.431e-4, -9.9256e-3, 0.1624, 0.9086),
    'P': (-50.952e-5, 185.50e-3, 0.0538e-4, 53.300e-3, 0.2895, 0.9236),
    'Q': (-6.2042e-5, 9.0889e-3, -4.0964e-4, 7.8297e-3, -0.1472, 0.6904),
}
SHEAR_FACTOR = 1.2                  # shear energy factor of a rectangular section (-)
CONTACT_TOLERANCE = 1e-10           # relative convergence of the nonlinear contact solve
# Pairs that carry no load take the contact compliance at this fraction of the total load (the
# secant -> inf as F -> 0, logarithmically): the start value of the nonlinear solve and the
# stiffness of unloaded slots in the PairTable (which only matters once they touch).
CONTACT_LOAD_FLOOR = 0.05


# ---------------------------------------------------------------------------------------------
# Line contact of the two flanks (load dependent)

def centreline_depth(gg, roll):
    """
    Distance (m) along the line of action from the contact point to the tooth's centre line.

    The contact point at roll length L = r_b tan(alpha_c) lies half a tooth thickness, the
    angle psi = s(r_c) / (2 r_c), off the centre line; the line of action (tangent to the base
    circle at T) crosses the centre line where the polar angle from T is alpha_c - psi, so
    h = r_b (tan(alpha_c) - tan(alpha_c - psi)). The datum of the FE unit-load deflection
    (``fe.static.probe_points``) and of the beam of ``tooth_compliance``.
    """
    roll = np.asarray(roll, dtype=float)
    rb = gg.base_radius
    rc = np.hypot(rb, roll)
    alpha_c = np.arctan2(roll, rb)
    psi = 0.5 * gg.tooth_thickness(rc) / rc
    return rb * (np.tan(alpha_c) - np.tan(alpha_c - psi))


@dataclass(frozen=True)
class LineContact:
    """
    Load-dependent approach of the two flanks of a pair, from the contact to the centre lines.

    Both teeth are loaded by the Hertzian pressure of the line contact (Hertz half-width
    a = sqrt(8 F R (1 - nu^2) / (pi E b)), 1 / R = 1 / rho1 + 1 / rho2 with rho the roll
    lengths at s, same material both gears). The flattening of one tooth between its surface
    and a point at depth h on the load axis is Weber's (1949) formula for a half-plane under
    that pressure, the integral of the strain eps_z on the axis (Johnson, Contact Mechanics,
    eq. 4.49 for the stresses), plane strain:

        w(F, h) = 2 F (1 - nu^2) / (pi E b) [asinh(h / a) - nu / (1 - nu) m(h / a)],
        m(x) = x (sqrt(1 + x^2) - x) = x / (sqrt(1 + x^2) + x)

    (-> 2 F (1 - nu^2) / (pi E b) [ln(2 h / a) - nu / (2 (1 - nu))] for h >> a, Johnson 5.39,
    Weber-Banaschek). Plane stress (``plane_strain`` False, a slab thin against h, no normal
    stress across the face width): E, nu in place of E / (1 - nu^2), nu / (1 - nu), in a too.
    h is the depth of the centre line (``centreline_depth``), where the FE unit loads
    (``fe.static.probe_points``) and the beam of ``tooth_compliance`` take the tooth
    deflection: the pair compliance is the bulk (FE or beam) deflection of the two centre-line
    points plus (w1 + w2) / F, nothing counted twice. The FE unit load is a concentrated line
    load; its own field at the centre line differs from that of the Hertzian pressure by
    O((a / h)^2), < 0.3 % of w (a <= 0.12 mm, h >= 1.2 mm at the rated load).
    Outside the path the positions are clamped to its ends (the corner keeps the tip value).
    """

    youngs_modulus: float      # E (Pa)
    poisson_ratio: float       # nu (-)
    face_width: float          # b (m)
    geom: object               # gear_twin.model.geometry.PairGeometry of the pair
    plane_strain: bool = True  # False: plane stress (a slab thin against the depth h)

    def __post_init__(self):
        for name, v, lo, hi in (('youngs_modulus', self.youngs_modulus, 1e9, 1e12),
                                ('poisson_ratio', self.poisson_ratio, 0.0, 0.5),
                                ('face_width', self.face_width, 1e-5, 10.0)):
            if not (math.isfinite(v) and lo <= v < hi):
                raise ValueError(f'LineContact.{name} = {v!r}: allowed [{lo:g}, {hi:g})')

    @classmethod
    def of(cls, gearset, geom, plane_strain=True):
        """Return the LineContact of a gear set (its material, the narrower face width)."""
        mat = gearset.material
        b = min(gearset.pinion.face_width, gearset.wheel.face_width)
        return cls(youngs_modulus=mat.youngs_modulus, poisson_ratio=mat.poisson_ratio,
                   face_width=b, geom=geom, plane_strain=bool(plane_strain))

    def _elastic(self):
        """Return (E', nu'): plane strain E / (1 - nu^2), nu / (1 - nu); plane stress E, nu."""
        e, nu = self.youngs_modulus, self.poisson_ratio
        if self.plane_strain:
            return e / (1.0 - nu ** 2), nu / (1.0 - nu)
        return e, nu

    def _at(self, s):
        """Return (R (m), [h1, h2] (m)) at positions s clamped to the path."""
        g = self.geom
        x = np.clip(np.asarray(s, dtype=float), 0.0, g.path_of_contact)
        l1, l2 = roll_lengths(g, x)
        return (l1 * l2 / (l1 + l2),
                [centreline_depth(g.pinion, l1), centreline_depth(g.wheel, l2)])

    def half_width(self, s, force):
        """Hertz half-width a (m) of the line contact at s under the pair force (N)."""
        r_eq, _ = self._at(s)
        e1, _ = self._elastic()
        f = np.maximum(np.asarray(force, dtype=float), 0.0)
        return np.sqrt(8.0 * f * r_eq / (math.pi * e1 * self.face_width))

    def _terms(self, s, force):
        """Return (2 / (pi E' b), nu', [x_i = h_i / a]) with the force floored > 0."""
        e1, q = self._elastic()
        f = np.maximum(np.asarray(force, dtype=float), 1e-300)
        _, h = self._at(s)
        a = self.half_width(s, f)
        return 2.0 / (math.pi * e1 * self.face_width), q, [hi / a for hi in h]

    def compliance(self, s, force):
        """Secant contact compliance w(F) / F (m/N) of the pair at s under force F (N)."""
        k, q, xs = self._terms(s, force)
        return k * sum(np.arcsinh(x) - q * x / (np.sqrt(1.0 + x * x) + x) for x in xs)

    def approach(self, s, force):
        """Approach w1 + w2 (m) of the two centre-line points under force F (N), 0 at F = 0."""
        f = np.maximum(np.asarray(force, dtype=float), 0.0)
        return np.where(f > 0.0, self.compliance(s, f) * f, 0.0)

    def tangent(self, s, force):
        """Tangent contact compliance dw / dF (m/N): with x = h / a ~ F^-1/2, g - x g' / 2."""
        k, q, xs = self._terms(s, force)
        out = 0.0
        for x in xs:
            root = np.sqrt(1.0 + x * x)
            g = np.arcsinh(x) - q * x / (root + x)
            dg = 1.0 / root - q / (root * (root + x) ** 2)
            out = out + g - 0.5 * x * dg
        return k * out


# ---------------------------------------------------------------------------------------------
# Geometry along the line of action

@dataclass(frozen=True)
class LineFrame:
    """The pair in the FE mesh frame: pinion at the origin, wheel at (a, 0), line T1 -> T2."""

    t1: np.ndarray          # (2,) pinion tangent point T1 (m)
    t2: np.ndarray          # (2,) wheel tangent point T2 (m)
    o2: np.ndarray          # (2,) wheel centre (m)
    u: np.ndarray           # (2,) unit vector T1 -> T2
    sigma1: float           # +-1: sense of the polar angle along the line from T1
    sigma2: float           # +-1: the same about the wheel centre from T2 towards T1


def line_frame(geom):
    """Return the LineFrame of a PairGeometry."""
    aw = geom.working_pressure_angle
    t1 = geom.pinion.base_radius * np.array([math.cos(aw), -math.sin(aw)])
    o2 = np.array([geom.centre_distance, 0.0])
    t2 = o2 + geom.wheel.base_radius * np.array([-math.cos(aw), math.sin(aw)])
    u = (t2 - t1) / np.linalg.norm(t2 - t1)
    s1 = float(np.sign(t1[0] * u[1] - t1[1] * u[0]))
    d2 = t2 - o2
    s2 = float(np.sign(d2[0] * (-u[1]) - d2[1] * (-u[0])))
    return LineFrame(t1=t1, t2=t2, o2=o2, u=u, sigma1=s1, sigma2=s2)


def _involute_parameter(points, centre, tangent, base_radius, sigma):
    """
    Involute parameter w (m) of points (..., 2) for the family of base circle (centre, r_b).

    w = r_b (polar angle - sigma atan(L / r_b)) + L, L = sqrt(R^2 - r_b^2): constant on each
    involute of the family, increasing by r_b dtheta when the gear turns by dtheta in the sense
    that moves the contact along the line away from its tangent point. NaN inside the base
    circle. Angles are unwrapped around the tangent point's angle.
    """
    d = np.asarray(points, dtype=float) - centre
    rr = np.hypot(d[..., 0], d[..., 1])
    with np.errstate(invalid='ignore'):
        roll = np.sqrt(rr ** 2 - base_radius ** 2)
    ref = math.atan2(tangent[1] - centre[1], tangent[0] - centre[0])
    ang = ref + np.angle(np.exp(1j * (np.arctan2(d[..., 1], d[..., 0]) - ref)))
    return base_radius * (ang - sigma * np.arctan2(roll, base_radius)) + roll


def _point_on_involute(w, radius, centre, tangent, base_radius, sigma):
    """Point (..., 2) at radius on the involute with parameter w (inverse of the above)."""
    roll = math.sqrt(radius ** 2 - base_radius ** 2)
    ang = (np.asarray(w, dtype=float) - roll) / base_radius + sigma * math.atan2(roll, base_radius)
    return centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def corner_gap(geom, s):
    """
    Unloaded gap (m) along the line of action of a pair at position s, outside the path.

    s < 0: the wheel's tip corner has not reached A; the gap is the pinion rotation (times r_b1)
    that brings the pinion flank onto the corner, the wheel held. s > g_alpha: the pinion's tip
    corner against the wheel flank. 0 on the path. inf where the corner is inside the other
    gear's base circle (it cannot reach its involute).
    """
    s = np.asarray(s, dtype=float)
    f = line_frame(geom)
    o1 = np.zeros(2)
    rb1, rb2 = geom.pinion.base_radius, geom.wheel.base_radius
    t1a, line = geom.approach_start, geom.line_of_action
    y = t1a + s                                   # pinion roll length of the virtual contact
    w1_flank = _involute_parameter(f.t1, o1, f.t1, rb1, f.sigma1) + y
    w2_flank = _involute_parameter(f.t2, f.o2, f.t2, rb2, f.sigma2) + (line - y)
    gap = np.zeros_like(s)
    lo = s < 0.0
    if np.any(lo):
        q = _point_on_involute(w2_flank[lo], geom.wheel.tip_radius, f.o2, f.t2, rb2, f.sigma2)
        gap[lo] = _involute_parameter(q, o1, f.t1, rb1, f.sigma1) - w1_flank[lo]
    hi = s > geom.path_of_contact
    if np.any(hi):
        q = _point_on_involute(w1_flank[hi], geom.pinion.tip_radius, o1, f.t1, rb1, f.sigma1)
        gap[hi] = _involute_parameter(q, f.o2, f.t2, rb2, f.sigma2) - w2_flank[hi]
    return np.where(np.isnan(gap), np.inf, np.maximum(gap, 0.0))


# ---------------------------------------------------------------------------------------------
# Profile modification and ISO 1328 deviations

def roll_lengths(geom, s):
    """Return (L1, L2): the pinion and wheel roll lengths (m) of contact position s."""
    s = np.asarray(s, dtype=float)
    return geom.approach_start + s, geom.line_of_action - geom.approach_start - s


def _gear_roll_limits(geom, which):
    """Roll lengths (m) of the start of the active profile (SAP) and of the tip of one gear."""
    if which == 0:
        return geom.approach_start, geom.approach_start + geom.path_of_contact
    sap = geom.line_of_action - geom.approach_start - geom.path_of_contact
    return sap, geom.line_of_action - geom.approach_start


def relief(gear, geom, which, roll):
    """
    Return the tip + root relief in m of gear ``which``, 0 pinion or 1 wheel, at roll lengths.

    Tip relief C_a ((L - L_s) / (L_a - L_s))^e above the start L_s, capped at C_a beyond the tip
    (the tip corner); root relief C_f ((L_r - L) / (L_r - L_sap))^e below its start L_r (the
    curve continues below the SAP). Starts from the diameters, lengths, or the long relief
    (single-contact points, length (eps_alpha - 1) p_b). See params.ProfileModification.
    """
    pm = gear.profile_modification
    roll = np.asarray(roll, dtype=float)
    gg = geom.pinion if which == 0 else geom.wheel
    sap, tip = _gear_roll_limits(geom, which)
    long = (geom.contact_ratio - 1.0) * geom.base_pitch
    out = np.zeros_like(roll)
    e = pm.exponent
    if pm.tip_relief > 0.0:
        if pm.tip_relief_diameter is not None:
            start = math.sqrt((0.5 * pm.tip_relief_diameter) ** 2 - gg.base_radius ** 2)
        else:
            start = tip - (pm.tip_relief_length if pm.tip_relief_length is not None else long)
        x = np.clip((roll - start) / (tip - start), 0.0, 1.0)
        out = out + pm.tip_relief * x ** e
    if pm.root_relief > 0.0:
        if pm.root_relief_diameter is not None:
            start = math.sqrt((0.5 * pm.root_relief_diameter) ** 2 - gg.base_radius ** 2)
        else:
            start = sap + (pm.root_relief_length if pm.root_relief_length is not None else long)
        x = np.maximum((start - roll) / (start - sap), 0.0)
        out = out + pm.root_relief * x ** e
    return out


def iso1328_tolerances(gear, grade):
    """
    Return (f_pt, f_Halpha, f_falpha) in m: ISO 1328-1:1995 tolerances of an accuracy grade.

    f_pt = 0.3 (m + 0.4 sqrt d) + 4, f_Halpha = 2 sqrt m + 0.14 sqrt d + 0.5,
    f_falpha = 2.5 sqrt m + 0.17 sqrt d + 0.5 (um, m and d in mm) at grade 5, times
    2^((Q - 5) / 2); unrounded (the same formulas iso6336.iso1328_deviations uses for K_v).
    """
    m = gear.module * 1e3
    d = gear.teeth * gear.module * 1e3
    scale = 2.0 ** (0.5 * (grade - 5))
    f_pt = (0.3 * (m + 0.4 * math.sqrt(d)) + 4.0) * scale
    f_ha = (2.0 * math.sqrt(m) + 0.14 * math.sqrt(d) + 0.5) * scale
    f_fa = (2.5 * math.sqrt(m) + 0.17 * math.sqrt(d) + 0.5) * scale
    return f_pt * 1e-6, f_ha * 1e-6, f_fa * 1e-6


@dataclass(frozen=True)
class ToothDeviations:
    """Per-tooth deviations of one gear's drive flanks (m, positive = material missing)."""

    pitch: np.ndarray       # (z,) flank position deviation along the line of action
    slope: np.ndarray       # (z,) profile slope deviation: tip minus SAP value
    form: np.ndarray        # (z,) amplitude of a one-wave form deviation (band = 2 |form|)

    def at(self, tooth, roll, sap, tip):
        """Deviation (m) of tooth (array) at roll length (array) on an active profile sap..tip."""
        x = (np.asarray(roll, dtype=float) - sap) / (tip - sap)
        t = np.asarray(tooth)
        return (self.pitch[t] + self.slope[t] * (np.clip(x, 0.0, 1.0) - 0.5)
                + self.form[t] * np.sin(2.0 * math.pi * np.clip(x, 0.0, 1.0)))


def tooth_deviations(gear):
    """
    Return the ToothDeviations of a gear from its params.Quality, or None for pattern 'none'.

    'worst': pitch deviation +-f_pt / 2 on alternate teeth (single pitch deviation f_pt between
    neighbours), slope -f_Halpha on every tooth (material added at the tip: the pair takes load
    early, the case tip relief is for), form f_falpha / 2. 'random' (seeded): uniform per tooth
    in +-f_pt / 2, +-f_Halpha, +-f_falpha / 2, so every tooth is within its tolerance.
    """
    q = gear.quality
    if q.pattern == 'none':
        return None
    f_pt, f_ha, f_fa = iso1328_tolerances(gear, q.grade)
    f_pt = f_pt if q.pitch_deviation is None else q.pitch_deviation
    f_ha = f_ha if q.profile_slope_deviation is None else q.profile_slope_deviation
    f_fa = f_fa if q.profile_form_deviation is None else q.profile_form_deviation
    z = gear.teeth
    if q.pattern == 'worst':
        sign = np.where(np.arange(z) % 2 == 0, 1.0, -1.0)
        return ToothDeviations(pitch=0.5 * f_pt * sign, slope=np.full(z, -f_ha),
                               form=np.full(z, 0.5 * f_fa))
    rng = np.random.default_rng(q.seed)
    return ToothDeviations(pitch=rng.uniform(-0.5, 0.5, z) * f_pt,
                           slope=rng.uniform(-1.0, 1.0, z) * f_ha,
                           form=rng.uniform(-0.5, 0.5, z) * f_fa)


# ---------------------------------------------------------------------------------------------
# Compliance of one pair

@dataclass(frozen=True)
class PairCompliance:
    """
    Compliance of a tooth pair along the path (m/N): per gear (bulk) on a grid of s + contact.

    ``gear`` (S, 2) tooth + body compliance of pinion and wheel at s_grid (the deflection of
    the centre-line points, no contact); ``cross`` (S,) the deflection of the pair at s - p_b
    under a unit load at s (sum of both gears; 0 without a basis); ``contact`` the
    load-dependent ``LineContact`` of the flanks; ``source`` 'fe' | 'analytic'.
    """

    s_grid: np.ndarray
    gear: np.ndarray
    cross: np.ndarray
    contact: LineContact
    source: str

    def bulk(self, s):
        """Tooth + body compliance (m/N) of both gears at s, clamped to the grid ends."""
        s = np.asarray(s, dtype=float)
        return sum(np.interp(s, self.s_grid, self.gear[:, g]) for g in range(2))

    def own(self, s, force):
        """Secant pair compliance (m/N) at positions s under pair forces (N): bulk + contact."""
        return self.bulk(s) + self.contact.compliance(s, force)

    def coupling(self, s_ahead):
        """
        Cross compliance (m/N) between the pair at s_ahead and the one a base pitch behind.

        Interpolated over the grid points that have a pair behind (cross > 0, s >= p_b) and
        held constant beyond them, so a pair in the approach zone is coupled like the first
        pair behind on the path (not faded to 0 towards the grid point below p_b).
        """
        ok = self.cross > 0.0
        if not np.any(ok):
            return np.zeros_like(np.asarray(s_ahead, dtype=float))
        return np.interp(np.asarray(s_ahead, dtype=float), self.s_grid[ok], self.cross[ok])


def fe_compliance(basis, gearset, geom=None):
    """Return the PairCompliance of a ModalBasis's FE unit loads (compliance, cross)."""
    geom = geom if geom is not None else pair_geometry(gearset)
    cross = np.nan_to_num(np.asarray(basis.cross_compliance, dtype=float), nan=0.0).sum(axis=1)
    return PairCompliance(s_grid=np.asarray(basis.s_grid, dtype=float),
                          gear=np.asarray(basis.compliance, dtype=float), cross=cross,
                          contact=LineContact.of(gearset, geom), source='fe')


def _sainsot(name, h_f, theta_f):
    a, b, c, d, e, f = SAINSOT[name]
    return a / theta_f ** 2 + b * h_f ** 2 + c * h_f / theta_f + d / theta_f + e * h_f + f


def tooth_compliance(gear, gg, material, radius, n_int=400):
    """
    Potential-energy compliance (m/N) of one tooth + foundation under a normal load at radius.

    The tooth is a cantilever along its centre line from the root circle to the load, with the
    half thickness of the generated outline (trochoidal fillet + involute, fe.profile), loaded
    by the normal force on the drive flank at ``radius`` (>= base radius; the line of action is
    tangent to the base circle, so it crosses the centre line at r_b / cos(alpha_1), alpha_1
    the angle of the force to the tooth's cross direction): bending (E I), shear (1.2, G A) and
    axial compression (E A) energies (Yang & Lin 1987, Tian 2004), plus Sainsot's (2004)
    fillet-foundation deflection with h_f = r_f / r_bore. Plane stress (E), per face width b.
    """
    radius = np.atleast_1d(np.asarray(radius, dtype=float))
    e_mod, g_mod = material.youngs_modulus, material.shear_modulus
    b = gear.face_width
    prof = tooth_profile(gear, n_fillet=40, n_flank=60)
    pts = np.concatenate([prof.fillet, prof.flank[1:]])
    x_out, y_out = pts[:, 0], pts[:, 1]
    r_f = gg.root_radius
    rb = gg.base_radius
    theta_f = math.atan2(prof.fillet[0, 1], prof.fillet[0, 0])
    s_f = 2.0 * r_f * math.sin(theta_f)
    h_f = r_f / gear.bore_radius
    coef = {k: _sainsot(k, h_f, theta_f) for k in SAINSOT}
    out = np.empty(radius.size)
    for i, rc in enumerate(radius):
        rc = min(max(rc, rb * (1.0 + 1e-12)), gg.tip_radius)
        alpha_c = math.acos(rb / rc)
        half = 0.5 * float(gg.tooth_thickness(rc)) / rc        # half angle of the tooth at rc
        alpha_1 = alpha_c - half
        x_c = rc * math.cos(half)
        x_int = rb / math.cos(alpha_1)                         # force line meets the centre line
        x = np.linspace(r_f, x_c, n_int)
        h = np.interp(x, x_out, y_out)                         # half thickness (outline)
        area = 2.0 * h * b
        inertia = (2.0 * h) ** 3 * b / 12.0
        ca, sa = math.cos(alpha_1), math.sin(alpha_1)
        bend = np.trapezoid((ca * (x_int - x)) ** 2 / (e_mod * inertia), x)
        shear = np.trapezoid(SHEAR_FACTOR * ca ** 2 / (g_mod * area), x)
        axial = np.trapezoid(sa ** 2 / (e_mod * area), x)
        u_f = x_int - r_f
        found = ca ** 2 / (e_mod * b) * (coef['L'] * (u_f / s_f) ** 2 + coef['M'] * u_f / s_f
                                         + coef['P'] * (1.0 + coef['Q'] * math.tan(alpha_1) ** 2))
        out[i] = bend + shear + axial + found
    return out


def body_torsion_compliance(gear, gg, material):
    """
    Return the blank twist between bore and root circle as a compliance on the LoA (m/N).

    The deflection along the line of action per newton of mesh force: the part of the tooth +
    body compliance common to all teeth of the gear.

    In-plane torsion of an annular disc (shear stress T / (2 pi r^2 t)): dtheta/dr =
    T / (2 pi G t r^3), so theta = T / (4 pi G) sum (1/r_in^2 - 1/r_out^2) / t over the rings
    (bore..hub, web, rim..root for a webbed blank; one ring of face width b for a solid one);
    deflection r_b theta with T = F r_b.
    """
    g_mod = material.shear_modulus
    r_f = gg.root_radius
    if gear.web is None:
        rings = [(gear.bore_radius, r_f, gear.face_width)]
    else:
        w = gear.web
        rings = [(gear.bore_radius, w.hub_radius, gear.hub_width),
                 (w.hub_radius, w.rim_radius, w.thickness),
                 (w.rim_radius, r_f, gear.face_width)]
    acc = sum((1.0 / a ** 2 - 1.0 / b ** 2) / t for a, b, t in rings)
    return gg.base_radius ** 2 * acc / (4.0 * math.pi * g_mod)


def analytic_compliance(gearset, geom=None, n_s=41):
    """
    Return the PairCompliance of the potential-energy method (no basis).

    Each tooth's own compliance (``tooth_compliance``: tooth + fillet foundation) is that of a
    single loaded tooth; the coupling between neighbouring pairs (``cross``) is the blank twist
    of both gears (``body_torsion_compliance``), the deflection a load on one tooth causes at
    every other tooth of the gear.
    """
    geom = geom if geom is not None else pair_geometry(gearset)
    s = np.linspace(0.0, geom.path_of_contact, n_s)
    r1 = geom.contact_radius_pinion(s)
    r2 = geom.contact_radius_wheel(s)
    c = np.stack([tooth_compliance(gearset.pinion, geom.pinion, gearset.material, r1),
                  tooth_compliance(gearset.wheel, geom.wheel, gearset.material, r2)], axis=1)
    twist = (body_torsion_compliance(gearset.pinion, geom.pinion, gearset.material)
             + body_torsion_compliance(gearset.wheel, geom.wheel, gearset.material))
    return PairCompliance(s_grid=s, gear=c, cross=np.full_like(s, twist),
                          contact=LineContact.of(gearset, geom), source='analytic')


def pair_compliance(gearset, basis=None, geom=None):
    """Return the FE compliance when a basis is given, else the analytic one."""
    if basis is not None:
        return fe_compliance(basis, gearset, geom)
    return analytic_compliance(gearset, geom)


# ---------------------------------------------------------------------------------------------
# Pairs over the mesh cycle

@dataclass(frozen=True)
class PairState:
    """Slots at phases (..., J): positions s (m), separations r (m, inf), compliance matrix."""

    phase: np.ndarray          # (P,)
    position: np.ndarray       # (P, J)
    separation: np.ndarray     # (C, P, J), inf where the pair cannot touch
    compliance: np.ndarray     # (P, J, J) m/N bulk (diagonal: own; off-diagonal: coupling)


def slot_positions(geom, phase):
    """Positions s (m) of the slots (..., J) at mesh phase(s)."""
    ph = np.asarray(phase, dtype=float)[..., None]
    return (ph - np.asarray(SLOT_OFFSETS, dtype=float)) * geom.base_pitch


def n_pattern_cycles(gearset):
    """Mesh cycles after which the tooth pairing (and a deviation pattern) repeats: lcm or 1."""
    if gearset.pinion.quality.pattern == 'none' and gearset.wheel.quality.pattern == 'none':
        return 1
    return math.lcm(gearset.pinion.teeth, gearset.wheel.teeth)


def separations(gearset, geom, phase, cycles=None, max_gap=MAX_CORNER_GAP):
    """
    Unloaded separation r (C, P, J) m of every slot at phases, for mesh cycles ``cycles``.

    corner gap + relief of both gears (+ tooth deviations of the pair in the slot in that cycle);
    inf where the corner gap exceeds max_gap or the pair is outside the zone a corner can reach.
    cycles: iterable of mesh-cycle numbers (default range(n_pattern_cycles(gearset))).
    """
    phase = np.asarray(phase, dtype=float)
    s = slot_positions(geom, phase)                       # (P, J)
    gap = corner_gap(geom, s)
    l1, l2 = roll_lengths(geom, s)
    sap1, tip1 = _gear_roll_limits(geom, 0)
    sap2, tip2 = _gear_roll_limits(geom, 1)
    base = (gap + relief(gearset.pinion, geom, 0, np.minimum(l1, tip1))
            + relief(gearset.wheel, geom, 1, np.minimum(l2, tip2)))
    base = np.where(gap > max_gap, np.inf, base)
    cycles = range(n_pattern_cycles(gearset)) if cycles is None else cycles
    cycles = np.asarray(list(cycles), dtype=np.int64)
    dev1, dev2 = tooth_deviations(gearset.pinion), tooth_deviations(gearset.wheel)
    out = np.broadcast_to(base, (cycles.size,) + base.shape).copy()
    m = cycles[:, None, None] + np.asarray(SLOT_OFFSETS)[None, None, :]
    if dev1 is not None:
        out += dev1.at(np.mod(m, gearset.pinion.teeth), l1[None], sap1, tip1)
    if dev2 is not None:
        out += dev2.at(np.mod(m, gearset.wheel.teeth), l2[None], sap2, tip2)
    return out


def compliance_matrix(comp, geom, phase):
    """Bulk compliance matrices (P, J, J) m/N of the slots at phases (no contact term)."""
    s = slot_positions(geom, phase)
    n_p, n_j = s.shape
    c = np.zeros((n_p, n_j, n_j))
    idx = np.arange(n_j)
    c[:, idx, idx] = comp.bulk(s)
    for j in range(n_j - 1):
        x = comp.coupling(s[:, j + 1])          # slot j + 1 is one base pitch ahead of slot j
        c[:, j, j + 1] = x
        c[:, j + 1, j] = x
    return c


def pair_state(gearset, comp, geom, phase, cycles=None):
    """Return the PairState of the gear set at phases (positions, separations, compliance)."""
    phase = np.asarray(phase, dtype=float)
    return PairState(phase=phase, position=slot_positions(geom, phase),
                     separation=separations(gearset, geom, phase, cycles),
                     compliance=compliance_matrix(comp, geom, phase))


# ---------------------------------------------------------------------------------------------
# Static contact solve

def solve_contact(compliance, separation, load):
    """
    Exact static contact of coupled pairs at many phases (vectorised).

    compliance (P, J, J) m/N symmetric positive definite; separation (P, J) m (inf: cannot touch);
    load W > 0 N (scalar or (P,)). Returns (delta (P,) m, forces (P, J) N): F >= 0, sum F = W,
    (C F)_j + r_j = delta for loaded pairs and >= delta for the others. Every active set of the
    pairs that can touch is tried; the one satisfying all conditions (to 1e-9 relative) is kept.
    Raises ValueError where no pair can touch.
    """
    c = np.asarray(compliance, dtype=float)
    r = np.asarray(separation, dtype=float)
    n_p, n_j = r.shape
    w = np.broadcast_to(np.asarray(load, dtype=float), (n_p,))
    if not np.all(w > 0.0):
        raise ValueError(f'solve_contact: load must be > 0 N (min {np.min(w):g})')
    can = np.isfinite(r)
    if not np.all(np.any(can, axis=1)):
        raise ValueError('solve_contact: no pair can touch at some phase')
    r_fin = np.where(can, r, 0.0)
    best_delta = np.full(n_p, np.nan)
    best_f = np.zeros((n_p, n_j))
    best_err = np.full(n_p, np.inf)
    scale = np.max(np.abs(c[:, np.arange(n_j), np.arange(n_j)]), axis=1) * w
    for size in range(1, n_j + 1):
        for subset in itertools.combinations(range(n_j), size):
            sub = list(subset)
            ok = np.all(can[:, sub], axis=1)
            if not np.any(ok):
                continue
            n = len(sub)
            a = np.zeros((n_p, n + 1, n + 1))
            a[:, :n, :n] = c[:, sub][:, :, sub]
            a[:, :n, n] = -1.0
            a[:, n, :n] = 1.0
            rhs = np.zeros((n_p, n + 1))
            rhs[:, :n] = -r_fin[:, sub]
            rhs[:, n] = w
            a[~ok] = np.eye(n + 1)
            x = np.linalg.solve(a, rhs[..., None])[..., 0]
            f = np.zeros((n_p, n_j))
            f[:, sub] = x[:, :n]
            delta = x[:, n]
            gap = np.einsum('pij,pj->pi', c, f) + r_fin - delta[:, None]
            viol = np.maximum(np.max(-f, axis=1) / w, 0.0)
            inactive = np.ones(n_j, dtype=bool)
            inactive[sub] = False
            g_in = np.where(can[:, inactive], gap[:, inactive], np.inf)
            if g_in.shape[1]:
                viol = np.maximum(viol, np.maximum(-np.min(g_in, axis=1), 0.0) * w / scale)
            viol = np.where(ok, viol, np.inf)
            better = viol < best_err - 1e-15
            best_err = np.where(better, viol, best_err)
            best_delta = np.where(better, delta, best_delta)
            best_f[better] = f[better]
    if np.any(best_err > 1e-9):
        bad = int(np.argmax(best_err))
        raise ValueError(f'solve_contact: no consistent active set at phase index {bad}'
                         f' (violation {best_err[bad]:.3g})')
    return best_delta, np.maximum(best_f, 0.0)


def solve_loaded(compliance, separation, load, contact, position, tol=CONTACT_TOLERANCE,
                 max_iter=100):
    """
    Exact static contact with the load-dependent flank contact (``LineContact``).

    compliance (P, J, J) m/N the bulk matrix (``compliance_matrix``), separation (P, J) m,
    load W (scalar or (P,)) N, position (P, J) m. Solves F >= 0, sum F = W,
    (C F)_j + w_j(F_j) + r_j = delta for loaded pairs and >= delta for the others, w_j the
    approach of ``contact`` at the pair's own load (nonlinear in F_j). A fixed point on the
    secant: the linear problem (``solve_contact``) with C + diag(w_j(F_j) / F_j) at the loads
    of the previous iterate (pairs without load at CONTACT_LOAD_FLOOR W) until the loads change by
    less than tol W and delta by less than tol delta; at the fixed point the secant of each
    loaded pair is that of its own load, so the nonlinear conditions hold exactly. w is
    monotone in F (dw/dF > 0), so the solution is unique; the iteration contracts by
    |d ln c / d ln F| ~ 1 / (2 ln(2 h / a)) ~ 0.15 or less (typically 6-10 iterations).
    Returns (delta (P,), forces (P, J), secant contact compliance (P, J) m/N at the loads).
    Raises ValueError if it does not converge in max_iter iterations.
    """
    c = np.asarray(compliance, dtype=float)
    r = np.asarray(separation, dtype=float)
    n_p, n_j = r.shape
    w = np.broadcast_to(np.asarray(load, dtype=float), (n_p,))
    idx = np.arange(n_j)
    f = np.broadcast_to(w[:, None] / n_j, (n_p, n_j))
    delta = np.zeros(n_p)
    floor = CONTACT_LOAD_FLOOR * w[:, None]
    for _ in range(max_iter):
        ch = contact.compliance(position, np.where(f > 0.0, f, floor))
        cc = c.copy()
        cc[:, idx, idx] += ch
        d_new, f_new = solve_contact(cc, r, w)
        done = (np.max(np.abs(f_new - f), axis=1) <= tol * w) & \
            (np.abs(d_new - delta) <= tol * np.abs(d_new))
        f, delta = f_new, d_new
        if np.all(done):
            return delta, f, contact.compliance(position, np.where(f > 0.0, f, floor))
    raise ValueError(f'solve_loaded: no convergence to {tol:g} in {max_iter} iterations')


@dataclass(frozen=True)
class LtcaResult:
    """Static LTCA over one mesh cycle at several loads (arrays over loads L and phases P)."""

    phase: np.ndarray          # (P,)
    loads: np.ndarray          # (L,) N, total normal load
    lste: np.ndarray           # (L, P) m, mesh deflection incl. separations (LSTE along LoA)
    forces: np.ndarray         # (L, P, J) N per slot
    position: np.ndarray       # (P, J) m
    stiffness_tangent: np.ndarray   # (L, P) N/m: dW / d delta = 1^T C_A^-1 1 (loaded pairs)
    stiffness_secant: np.ndarray    # (L, P) N/m: W / (delta - min_j r_j)
    nlte: np.ndarray           # (P,) m: min_j r_j, the unloaded (kinematic) transmission error
    source: str                # 'fe' | 'analytic'

    @property
    def lste_pp(self):
        """Peak-to-peak LSTE (L,) m."""
        return np.max(self.lste, axis=1) - np.min(self.lste, axis=1)

    @property
    def load_share(self):
        """Load share (L, P, J) of each slot (-)."""
        return self.forces / self.loads[:, None, None]

    @property
    def contact_extent(self):
        """(first s, last s) (L, 2) m where a pair carries load: extended contact beyond 0, g_a."""
        on = self.forces > 1e-9 * self.loads[:, None, None]
        s = np.broadcast_to(self.position, self.forces.shape)
        lo = np.min(np.where(on, s, np.inf), axis=(1, 2))
        hi = np.max(np.where(on, s, -np.inf), axis=(1, 2))
        return np.stack([lo, hi], axis=1)


def rated_normal_force(gearset, geom=None):
    """Rated static normal force F_bn = T1 / r_b1 (N)."""
    geom = geom if geom is not None else pair_geometry(gearset)
    return gearset.rating.torque / geom.pinion.base_radius


def tangent_stiffness(compliance, forces, tol=1e-9):
    """1^T C_A^-1 1 (P,) N/m over the pairs with positive load (A)."""
    c = np.asarray(compliance)
    n_p, n_j = forces.shape
    out = np.empty(n_p)
    act = forces > tol * np.max(forces, axis=1, keepdims=True)
    for p in range(n_p):
        a = np.nonzero(act[p])[0]
        out[p] = np.sum(np.linalg.inv(c[p][np.ix_(a, a)]))
    return out


def ltca(gearset, basis=None, loads=None, n_phase=200, cycle=0, geom=None, comp=None):
    """
    Run the static LTCA over one mesh cycle (number ``cycle``) at the given total loads (N).

    loads default: (0.25, 0.5, 1, 1.5, 2) x the rated F_bn. Returns an LtcaResult: the
    nonlinear contact solve (``solve_loaded``) at each load; the tangent stiffness with the
    tangent contact compliance dw/dF of the loaded pairs.
    """
    geom = geom if geom is not None else pair_geometry(gearset)
    comp = comp if comp is not None else pair_compliance(gearset, basis, geom)
    f_rated = rated_normal_force(gearset, geom)
    loads = (np.array([0.25, 0.5, 1.0, 1.5, 2.0]) * f_rated if loads is None
             else np.atleast_1d(np.asarray(loads, dtype=float)))
    phase = np.arange(n_phase) / n_phase
    st = pair_state(gearset, comp, geom, phase, cycles=[cycle])
    r = st.separation[0]
    nlte = np.min(r, axis=1)
    lste, forces, kt, ks = [], [], [], []
    idx = np.arange(st.position.shape[1])
    for w in loads:
        d, f, _ = solve_loaded(st.compliance, r, w, comp.contact, st.position)
        lste.append(d)
        forces.append(f)
        ct = st.compliance.copy()
        f_t = np.maximum(f, CONTACT_LOAD_FLOOR * w)        # unloaded pairs: not used
        ct[:, idx, idx] += comp.contact.tangent(st.position, f_t)
        kt.append(tangent_stiffness(ct, f))
        ks.append(w / (d - nlte))
    return LtcaResult(phase=phase, loads=loads, lste=np.array(lste), forces=np.array(forces),
                      position=st.position, stiffness_tangent=np.array(kt),
                      stiffness_secant=np.array(ks), nlte=nlte, source=comp.source)


def relief_chart(gearset, amounts, basis=None, load=None, n_phase=200, which='both'):
    """
    Peak-to-peak LSTE (m) against tip relief C_a (m), same relief on ``which`` gear(s).

    load default: the rated F_bn. Returns an (n,) array beside ``amounts``.
    """
    geom = pair_geometry(gearset)
    comp = pair_compliance(gearset, basis, geom)
    load = rated_normal_force(gearset, geom) if load is None else float(load)
    out = []
    for ca in np.atleast_1d(amounts):
        gs = gearset
        for name in (('pinion', 'wheel') if which == 'both' else (which,)):
            g = getattr(gs, name)
            g = replace(g, profile_modification=replace(g.profile_modification,
                                                        tip_relief=float(ca)))
            gs = replace(gs, **{name: g})
        out.append(ltca(gs, loads=[load], n_phase=n_phase, geom=geom, comp=comp).lste_pp[0])
    return np.array(out)


# ---------------------------------------------------------------------------------------------
# The PairTable the dynamics integrate

def _gap_limit(geom, side, max_gap):
    """Position s (m) where the corner gap reaches max_gap: side -1 approach, +1 recess."""
    lo, hi = 0.0, geom.base_pitch
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        s = -mid if side < 0 else geom.path_of_contact + mid
        if corner_gap(geom, np.array([s]))[0] > max_gap:
            hi = mid
        else:
            lo = mid
    return -lo if side < 0 else geom.path_of_contact + lo


def _relief_starts(gearset, geom):
    """Positions s (m) of the relief starts of both gears (kinks of the separation)."""
    out = []
    for which, gear in ((0, gearset.pinion), (1, gearset.wheel)):
        pm = gear.profile_modification
        gg = geom.pinion if which == 0 else geom.wheel
        sap, tip = _gear_roll_limits(geom, which)
        long = (geom.contact_ratio - 1.0) * geom.base_pitch
        rolls = []
        if pm.tip_relief > 0.0:
            rolls.append(math.sqrt((0.5 * pm.tip_relief_diameter) ** 2 - gg.base_radius ** 2)
                         if pm.tip_relief_diameter is not None
                         else tip - (pm.tip_relief_length or long))
        if pm.root_relief > 0.0:
            rolls.append(math.sqrt((0.5 * pm.root_relief_diameter) ** 2 - gg.base_radius ** 2)
                         if pm.root_relief_diameter is not None
                         else sap + (pm.root_relief_length or long))
        for roll in rolls:
            out.append(roll - geom.approach_start if which == 0
                       else geom.line_of_action - geom.approach_start - roll)
    return out


def _marks(gearset, geom, max_gap):
    """Return the phases in [0, 1) (with 0) where a slot passes A, E, a relief start or limit."""
    p_b = geom.base_pitch
    marks = [0.0, geom.path_of_contact, _gap_limit(geom, -1, max_gap),
             _gap_limit(geom, +1, max_gap)] + _relief_starts(gearset, geom)
    extra = [s / p_b + off for s in marks for off in SLOT_OFFSETS]
    return _clean_cells(np.concatenate([[0.0], [x for x in extra if 0.0 < x < 1.0]]))


def _clean_cells(cells):
    cells = np.unique(np.round(np.asarray(cells, dtype=float), 12))
    keep = np.concatenate([[True], np.diff(cells) > 1e-9])
    return cells[keep]


def table_cells(gearset, geom, n_cells, max_gap=MAX_CORNER_GAP):
    """
    Return uniform cell starts (P,) in [0, 1) of a pair table, plus the exact breakpoints.

    n_cells uniform cells, plus every phase where a slot passes A, E, a relief start or the end
    of the zone its corner can reach (so those fall on cell boundaries). The reference grid
    the adaptive cells (``adaptive_cells``) are checked against.
    """
    cells = np.concatenate([np.arange(n_cells) / n_cells, _marks(gearset, geom, max_gap)])
    return _clean_cells(cells)


def _interp_error(values, lo, hi):
    """
    Return |values[lo..hi] - their quadratic| (points, ...): the table's interpolation error.

    The quadratic through the first, middle and last point (hi - lo even: the middle is the
    point (lo + hi) / 2), as the PairTable interpolates a cell's separation.
    """
    from gear_twin.model.pairs import quadratic_through
    seg = values[lo:hi + 1]
    w = np.linspace(0.0, 1.0, hi - lo + 1).reshape((-1,) + (1,) * (values.ndim - 1))
    return np.abs(seg - quadratic_through(seg[0], seg[(hi - lo) // 2], seg[-1], w))


def _without_deviations(gearset):
    """Return the gear set with quality pattern 'none' on both gears (no ISO 1328 deviations)."""
    out = gearset
    for name in GEARS:
        g = getattr(out, name)
        if g.quality.pattern != 'none':
            out = replace(out, **{name: replace(g, quality=replace(g.quality, pattern='none'))})
    return out


def design_loads(gearset, geom, comp, phase, load):
    """Pair loads (P, J) N at phases under the total load (N): ``solve_loaded``, mesh cycle 0."""
    st = pair_state(gearset, comp, geom, phase, [0])
    _, f, _ = solve_loaded(st.compliance, st.separation[0], load, comp.contact, st.position)
    return f


def table_stiffness(comp, s, forces, load, c_s):
    """
    Pair stiffness k_j = 1 / (c_bulk(s_j) + w_j(F_j) / F_j - c_s) (N/m) of the PairTable.

    The contact term is the secant of the pair's own load F_j at the design load (floored at
    CONTACT_LOAD_FLOOR x load for pairs that carry none there): at that load the piecewise-
    linear table reproduces the nonlinear LTCA (``solve_loaded``); at other loads it is the
    linearisation of the contact about the design point.
    """
    f = np.maximum(np.asarray(forces, dtype=float), CONTACT_LOAD_FLOOR * float(load))
    return 1.0 / (comp.bulk(s) + comp.contact.compliance(s, f) - c_s)


def adaptive_cells(gearset, geom, comp, stiffness_tolerance=STIFFNESS_TOLERANCE,
                   separation_tolerance=SEPARATION_TOLERANCE, max_gap=MAX_CORNER_GAP,
                   n_fine=4096, load=None):
    """
    Return cell starts (P,) in [0, 1): as few cells as the stated tolerances allow.

    The exact breakpoints (a slot passing A, E, a relief start or the end of its corner zone)
    are always boundaries. Between them a cell is grown greedily over a fine grid of n_fine
    points per base pitch while, for every slot that can touch in it,
    - the pair stiffness k_j (``table_stiffness`` at the pair loads of the design load
      ``load``, default the rated F_bn) stays within stiffness_tolerance (relative) of the
      quadratic through its values at the cell's start, middle and end (what the table
      stores), and
    - the separation r_j stays within separation_tolerance (m) of the quadratic through its
      values at the cell's start, middle and end (the table's interpolation; cells span an even
      number of fine intervals, so the middle is a fine point), the tolerance growing beyond
      SEPARATION_REFERENCE (a corner 50 um away needs no nm accuracy). With ISO 1328
      deviations the form deviation's one-wave shape is bounded with the largest amplitude of
      the teeth, so the cells hold for every tooth pairing (every table cycle).
    One set of boundaries serves all slots (merged). The points between fine-grid points are
    not checked: the fine grid (8.6 um of path at n_fine 1024 for this pair's base pitch /
    4096) is far finer than the curvature of k or r.
    """
    marks = _marks(gearset, geom, max_gap)
    bounds = np.concatenate([marks, [1.0]])
    c_s = series_compliance(comp) if _table_has_series() else 0.0
    lo_s, hi_s = _gap_limit(geom, -1, max_gap), _gap_limit(geom, +1, max_gap)
    load = rated_normal_force(gearset, geom) if load is None else float(load)
    plain = _without_deviations(gearset)
    forms = []
    for which, name in enumerate(GEARS):
        dev = tooth_deviations(getattr(gearset, name))
        if dev is not None and np.any(dev.form != 0.0):
            forms.append((which, float(np.max(np.abs(dev.form)))))
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        n = 2 * max(int(math.ceil(0.5 * (b - a) * n_fine)), 1)       # even
        ph = a + (b - a) * np.arange(n + 1) / n                      # fine points, ends incl.
        s = slot_positions(geom, ph)                                 # (n + 1, J)
        mid_s = slot_positions(geom, 0.5 * (a + b))
        can = (mid_s >= lo_s) & (mid_s <= hi_s)                      # constant in the segment
        f_fine = design_loads(plain, geom, comp, ph, load)           # (n + 1, J)
        k = table_stiffness(comp, s, f_fine, load, c_s)
        r = separations(plain, geom, ph, [0], max_gap=np.inf)[0]     # (n + 1, J)
        r = np.where(can[None, :], r, 0.0)
        r = np.where(np.isfinite(r), r, 0.0)
        shapes = []
        for which, amp in forms:
            l1, l2 = roll_lengths(geom, s)
            sap, tip = _gear_roll_limits(geom, which)
            x = np.clip(((l1 if which == 0 else l2) - sap) / (tip - sap), 0.0, 1.0)
            shapes.append((amp, np.sin(2.0 * math.pi * x)))
        tol_r = separation_tolerance * np.maximum(1.0, np.abs(r) / SEPARATION_REFERENCE)
        i = 0
        out.append(a)
        while i < n:
            # Largest e with every check passing on [i, e] (the checks only get harder as the
            # cell grows): bisection over even e - i between i + 2 (always accepted) and n.
            def ok(e):
                dk = _interp_error(k, i, e) <= stiffness_tolerance * k[i:e + 1]
                if not np.all(dk[:, can]):
                    return False
                err = _interp_error(r, i, e)
                for amp, shape in shapes:
                    err = err + amp * _interp_error(shape, i, e)
                return bool(np.all((err <= tol_r[i:e + 1])[:, can]))
            lo, hi = 1, (n - i) // 2
            if not ok(i + 2 * hi):
                while hi - lo > 1:
                    mid = (lo + hi) // 2
                    if ok(i + 2 * mid):
                        lo = mid
                    else:
                        hi = mid
                hi = lo
            hi = i + 2 * hi
            if hi < n:
                out.append(ph[hi])
            i = hi
    return _clean_cells(out)


def pair_table(gearset, geom=None, iso=None, basis=None, torque=None, n_cells=None,
               max_gap=MAX_CORNER_GAP, comp=None, stiffness_tolerance=STIFFNESS_TOLERANCE,
               separation_tolerance=SEPARATION_TOLERANCE):
    """
    Return the gear_twin.model.pairs.PairTable of the gear set (the ``ltca`` stiffness model).

    Slots SLOT_OFFSETS (approach, path, path/recess, far recess); per cell the pair stiffness
    k_j and the separation r_j at the cell's start, middle and end (both quadratic inside; r:
    corner gap + relief + deviations, inf outside the zone where the corner gap <= max_gap) and
    the position s_j. The body coupling (FE basis: the median cross compliance; analytic: the
    blank twist) is the table's series_compliance c_s, and k_j = 1 / (c_jj - c_s): the table
    is piecewise linear in delta: the contact term of k_j is linearised (secant) at the pair's
    own load share at the design ``torque`` (default the rated one; ``table_stiffness``,
    loads of ``solve_loaded`` without deviations), so at that load the table reproduces the
    nonlinear coupled LTCA up to the variation of the cross compliance along the path, and at
    other loads it keeps the contact compliance of the design load. Deviations: lcm(z1, z2)
    cycles (the stiffness is the same in all). ``iso`` is accepted for the dynamics' call
    signature and not used.
    Cells: ``adaptive_cells`` with the given tolerances (default), or n_cells uniform cells plus
    the exact breakpoints (``table_cells``, the fine reference).
    """
    from gear_twin.model.pairs import PairTable

    geom = geom if geom is not None else pair_geometry(gearset)
    comp = comp if comp is not None else pair_compliance(gearset, basis, geom)
    torque = gearset.rating.torque if torque is None else float(torque)
    if not (math.isfinite(torque) and torque > 0.0):
        raise ValueError(f'pair_table: torque = {torque!r} N m must be finite and > 0')
    load = torque / geom.pinion.base_radius
    cells = (adaptive_cells(gearset, geom, comp, stiffness_tolerance, separation_tolerance,
                            max_gap, load=load) if n_cells is None
             else table_cells(gearset, geom, n_cells, max_gap))
    ends = np.concatenate([cells[1:], [1.0]])
    mids = 0.5 * (cells + ends)
    s_mid = slot_positions(geom, mids)                                   # (P, J)
    lo, hi = _gap_limit(geom, -1, max_gap), _gap_limit(geom, +1, max_gap)
    can = (s_mid >= lo) & (s_mid <= hi)                                  # (P, J)
    n_c = n_pattern_cycles(gearset)
    r0 = separations(gearset, geom, cells, range(n_c), max_gap=np.inf)   # (C, P, J)
    rm = separations(gearset, geom, mids, range(n_c), max_gap=np.inf)
    r1 = separations(gearset, geom, ends, range(n_c), max_gap=np.inf)
    sep = np.stack([r0, rm, r1], axis=-1)                                # (C, P, J, 3)
    sep = np.where(can[None, :, :, None], sep, np.inf)
    if not np.all(np.isfinite(sep[:, can])):
        raise ValueError('pair_table: a separation inside the contact zone is not finite')
    # Pair stiffness at the cell centre, without the body compliance common to all pairs.
    c_s = series_compliance(comp)
    n_p, n_j = s_mid.shape
    series = _table_has_series()
    plain = _without_deviations(gearset)
    k = []
    for at in (cells, mids, ends):
        s_at = slot_positions(geom, at)
        f_at = design_loads(plain, geom, comp, at, load)                 # (P, J)
        k.append(np.where(can, table_stiffness(comp, s_at, f_at, load,
                                               c_s if series else 0.0), 0.0))
    k = np.stack(k, axis=-1)                                             # (P, J, 3)
    stiff = np.broadcast_to(np.moveaxis(k, 0, 1)[None], (n_c, n_j, n_p, 3))
    extra = {'series_compliance': c_s} if series else {}
    pos = np.stack([slot_positions(geom, cells).T, slot_positions(geom, ends).T], axis=-1)
    return PairTable(phase=cells, stiffness=stiff, separation=np.moveaxis(sep, 2, 1),
                     position=pos, tooth_offset=np.asarray(SLOT_OFFSETS),
                     base_pitch=geom.base_pitch, path_of_contact=geom.path_of_contact,
                     pinion_teeth=gearset.pinion.teeth, wheel_teeth=gearset.wheel.teeth,
                     label=f'ltca ({comp.source}, design torque {torque:.4g} N m)', **extra)


def series_compliance(comp):
    """
    Body compliance common to all pairs (m/N): the median FE cross compliance, 0 without one.

    With the bore fixed, a load on one tooth twists the blank under its neighbours by nearly
    the same amount (the basis's cross_compliance is flat along the path): the coupled
    compliance is C = c_s 1 1^T + diag(c_jj - c_s), a body spring in series with the pairs.
    """
    ok = comp.cross > 0.0
    return float(np.median(comp.cross[ok])) if np.any(ok) else 0.0


def _table_has_series():
    """Return True when gear_twin.model.pairs.PairTable carries a series_compliance field."""
    from dataclasses import fields
    from gear_twin.model.pairs import PairTable
    return any(f.name == 'series_compliance' for f in fields(PairTable))


def table_static(table, load, phase, cycle=0):
    """
    Solve a PairTable statically at phases: (delta (P,) m, pair forces (P, J) N).

    delta = c_s W + delta_p with sum_j k_j max(0, delta_p - r_j) = W (the pairs added in order
    of separation), c_s the table's series_compliance (0 if it has none). Written from the
    table's arrays, independent of the PairTable helpers, for the quasi-static checks.
    """
    phase = np.atleast_1d(np.asarray(phase, dtype=float))
    load = float(load)
    c_s = float(getattr(table, 'series_compliance', 0.0))
    k = np.asarray(table.stiffness_at(phase, cycle), dtype=float)
    r = np.asarray(table.separation_at(phase, cycle), dtype=float)
    delta_p = np.empty(phase.size)
    for p in range(phase.size):
        ok = np.isfinite(r[p]) & (k[p] > 0.0)
        order = np.argsort(r[p][ok])
        kk, rr = k[p][ok][order], r[p][ok][order]
        for i in range(kk.size):
            d = (load + np.dot(kk[:i + 1], rr[:i + 1])) / np.sum(kk[:i + 1])
            if i + 1 == kk.size or d <= rr[i + 1]:
                delta_p[p] = d
                break
    with np.errstate(invalid='ignore'):
        f = np.where(np.isfinite(r), k * np.maximum(0.0, delta_p[:, None] - r), 0.0)
    return delta_p + c_s * load, f


def equivalent_curve(gearset, geom=None, basis=None, torque=None, n_phase=200):
    """
    Return the LTCA tangent mesh stiffness at the design torque as a tabulated curve (N/m).

    The linear stand-in of the ``ltca`` model for the code that needs one curve (Campbell
    map, mesh natural frequency, the square-wave kernel).
    """
    from gear_twin.model.mesh_stiffness import tabulated_curve
    geom = geom if geom is not None else pair_geometry(gearset)
    torque = gearset.rating.torque if torque is None else float(torque)
    res = ltca(gearset, basis, loads=[torque / geom.pinion.base_radius], n_phase=n_phase,
               geom=geom)
    return tabulated_curve(res.phase, res.stiffness_tangent[0])
