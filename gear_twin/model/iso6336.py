"""
ISO 6336 load capacity of a spur pair: dynamic factor, contact and tooth-root stress, safety.

Implemented (SI units inside; the standard's N/mm^2 and N/(mm um) appear only in comments):

- ISO 6336-1 method B dynamic factor K_v in all four speed regions (subcritical, main resonance,
  intermediate, supercritical) from the resonance ratio N = n1 / n_E1.
- ISO 6336-2 nominal and working contact stress sigma_H0 / sigma_H with Z_H, Z_E, Z_eps and the
  single pair contact factors Z_B (pinion) / Z_D (wheel).
- ISO 6336-3 nominal and working tooth-root stress sigma_F0 / sigma_F. Form factor Y_F and stress
  correction factor Y_S by method B from the generating basic rack (30 deg tangent at the
  fillet). Method B places the load at the outer point of single pair contact, for which the
  contact ratio factor is Y_eps = 1; the load-at-tip variant (Y_Fa, Y_Sa, Y_eps = 0.25 +
  0.75 / eps_alpha, DIN 3990 method C) is reported beside it as a cross-check. Y_beta = 1 (spur).
  Rim thickness factor Y_B of a rim + web blank (``Gear.rim_factor``; 1 for solid blanks).
- Life factors Z_NT, Y_NT for case-hardened steel, permissible stresses and safety factors.

Stated simplifications: K_Hbeta, K_Fbeta, K_Halpha, K_Falpha are inputs (default 1; K_Fbeta =
K_Hbeta^N_F of ISO 6336-3 when only K_Hbeta is given), Z_L Z_v Z_R Z_W Z_X = 1 and
Y_deltarelT = Y_RrelT = Y_X = 1; the pitch and profile deviations for K_v come from the ISO
1328-1:1995 formulas for the chosen accuracy grade, with the running-in allowances of
case-hardened gears (7.5 %, at most 3 um).
"""

from dataclasses import dataclass
import math

from gear_twin.model.geometry import involute, pair_geometry
from gear_twin.model.mesh_stiffness import iso_mesh_stiffness
import numpy as np

#: Minimum safety factors used for the permissible stresses (ISO 6336 typical values).
S_H_MIN = 1.0
S_F_MIN = 1.4
#: Stress correction factor of the reference test gear (ISO 6336-3).
Y_ST = 2.0


# ---------------------------------------------------------------------------------------------
# Life factors (case-hardened steel: Eh, IF)

def life_factor_root(cycles, optimum=False):
    """
    Return ISO 6336-3 life factor Y_NT of case-hardened steel at N_L load cycles (array-friendly).

    Static region N_L <= 1e3: 2.5; finite life (3e6 / N_L)^0.115 down to the knee at 3e6
    cycles: 1.0; beyond, (3e6 / N_L)^0.02 reaching 0.85 at 1e10 (1.0 with optimum material,
    manufacturing and experience).
    """
    n = np.maximum(np.asarray(cycles, dtype=float), 1.0)
    y = np.where(n <= 3e6, (3e6 / np.maximum(n, 1e3)) ** 0.115,
                 1.0 if optimum else (3e6 / np.minimum(n, 1e10)) ** 0.02)
    return y if y.ndim else float(y)


def life_factor_contact(cycles, optimum=False):
    """
    Return ISO 6336-2 life factor Z_NT of case-hardened steel at N_L load cycles (array-friendly).

    Static region N_L <= 1e5: 1.6; (5e7 / N_L)^0.0756 down to 5e7 cycles: 1.0; beyond,
    (5e7 / N_L)^0.0306 reaching 0.85 at 1e10 (1.0 with optimum conditions).
    """
    n = np.maximum(np.asarray(cycles, dtype=float), 1.0)
    z = np.where(n <= 5e7, (5e7 / np.maximum(n, 1e5)) ** 0.0756,
                 1.0 if optimum else (5e7 / np.minimum(n, 1e10)) ** 0.0306)
    return z if z.ndim else float(z)


# ---------------------------------------------------------------------------------------------
# ISO 6336-3 method B form factors

@dataclass(frozen=True)
class FormFactors:
    """Tooth-root form quantities of method B for one load position (m, rad, -)."""

    y_f: float          # form factor Y_F (-)
    y_s: float          # stress correction factor Y_S (-)
    s_fn: float         # root chord at the 30 deg tangents s_Fn (m)
    h_fe: float         # bending moment arm h_Fe (m)
    rho_f: float        # fillet radius at the critical section rho_F (m)
    alpha_fen: float    # load direction angle alpha_Fen (rad)
    load_diameter: float  # diameter of the load point d_en (m)


def _root_section(gear):
    """Return (theta, s_Fn/m, rho_F/m, G) of ISO 6336-3 method B for an external spur gear."""
    m, z, alpha = gear.module, gear.teeth, gear.pressure_angle
    h_fp = gear.dedendum_coefficient * m
    rho_fp = gear.root_fillet_coefficient * m
    e = 0.25 * math.pi * m - h_fp * math.tan(alpha) - (1.0 - math.sin(alpha)) * rho_fp \
        / math.cos(alpha)
    g = rho_fp / m - h_fp / m + gear.profile_shift
    h = 2.0 / z * (0.5 * math.pi - e / m) - math.pi / 3.0
    theta = math.pi / 6.0
    for _ in range(100):
        new = 2.0 * g / z * math.tan(theta) - h
        if abs(new - theta) < 1e-14:
            theta = new
            break
        theta = new
    s_fn = z * math.sin(math.pi / 3.0 - theta) \
        + math.sqrt(3.0) * (g / math.cos(theta) - rho_fp / m)
    rho_f = rho_fp / m + 2.0 * g * g / (math.cos(theta) * (z * math.cos(theta) ** 2 - 2.0 * g))
    return theta, s_fn, rho_f, g


def form_factors(gear, load_diameter):
    """
    Return ISO 6336-3 method B Y_F and Y_S of a gear loaded at the diameter load_diameter (m).

    The standard evaluates this at the outer point of single pair contact d_en (method B) or
    at the tip diameter (Y_Fa, Y_Sa); any diameter between base and tip circle is accepted,
    which is what the stress fallback of the twin uses along the path of contact.
    """
    m, z, alpha = gear.module, gear.teeth, gear.pressure_angle
    theta, s_fn, rho_f, g = _root_section(gear)
    d_b = z * m * math.cos(alpha)
    d_en = float(load_diameter)
    alpha_en = math.acos(min(1.0, d_b / d_en))
    gamma_e = (0.5 * math.pi + 2.0 * gear.profile_shift * math.tan(alpha)) / z \
        + involute(alpha) - involute(alpha_en)
    alpha_fen = alpha_en - gamma_e
    h_fe = 0.5 * ((math.cos(gamma_e) - math.sin(gamma_e) * math.tan(alpha_fen)) * d_en / m
                  - z * math.cos(math.pi / 3.0 - theta) - g / math.cos(theta)
                  + gear.root_fillet_coefficient)
    y_f = 6.0 * h_fe * math.cos(alpha_fen) / (s_fn ** 2 * math.cos(alpha))
    big_l = s_fn / h_fe
    q_s = s_fn / (2.0 * rho_f)
    y_s = (1.2 + 0.13 * big_l) * q_s ** (1.0 / (1.21 + 2.3 / big_l))
    return FormFactors(y_f=float(y_f), y_s=float(y_s), s_fn=s_fn * m, h_fe=h_fe * m,
                       rho_f=rho_f * m, alpha_fen=float(alpha_fen), load_diameter=d_en)


def single_contact_diameters(gearset, geom=None):
    """Return the diameters (m) of the outer points of single pair contact, pinion and wheel."""
    geom = geom or pair_geometry(gearset)
    out = []
    for gg in (geom.pinion, geom.wheel):
        e = math.sqrt(gg.tip_radius ** 2 - gg.base_radius ** 2) \
            - geom.base_pitch * (geom.contact_ratio - 1.0)
        out.append(2.0 * math.hypot(e, gg.base_radius))
    return tuple(out)


def root_stress_per_newton(gearset, s, geom=None):
    """
    Return the nominal root stress (Pa) per newton of normal tooth force at path positions s.

    sigma = F_n / (b m) Y_F(d) Y_S(d) cos(alpha), with Y_F, Y_S of method B evaluated with the
    load at the diameter d of the contact point s on each gear (array of shape (..., 2)). At the
    outer point of single contact this is exactly ISO sigma_F0 per newton of F_bn.
    """
    geom = geom or pair_geometry(gearset)
    s = np.asarray(s, dtype=float)
    out = np.empty(s.shape + (2,))
    radius = (geom.contact_radius_pinion, geom.contact_radius_wheel)
    for g, gear in enumerate((gearset.pinion, gearset.wheel)):
        d = 2.0 * np.asarray(radius[g](s), dtype=float)
        flat = [form_factors(gear, di) for di in d.ravel()]
        yy = np.array([f.y_f * f.y_s for f in flat]).reshape(d.shape)
        out[..., g] = yy * math.cos(gear.pressure_angle) / (gear.face_width * gear.module)
    return out


# ---------------------------------------------------------------------------------------------
# ISO 6336-2 contact factors and Hertz

def elasticity_factor(material):
    """Return Z_E (sqrt(Pa)) for two gears of the same material."""
    e, nu = material.youngs_modulus, material.poisson_ratio
    return math.sqrt(1.0 / (math.pi * 2.0 * (1.0 - nu * nu) / e))


def zone_factor(geom, pressure_angle):
    """Return Z_H (-) of a spur pair: sqrt(2 cos(alpha_w) / (cos^2(alpha) sin(alpha_w)))."""
    aw = geom.working_pressure_angle
    return math.sqrt(2.0 * math.cos(aw) / (math.cos(pressure_angle) ** 2 * math.sin(aw)))


def single_pair_factors(geom):
    """Return (Z_B, Z_D) of ISO 6336-2 for a spur pair (eps_beta = 0)."""
    g1, g2 = geom.pinion, geom.wheel
    z1, z2 = g1.teeth, g2.teeth
    ra1 = math.sqrt((g1.tip_radius / g1.base_radius) ** 2 - 1.0)
    ra2 = math.sqrt((g2.tip_radius / g2.base_radius) ** 2 - 1.0)
    eps = geom.contact_ratio
    tw = math.tan(geom.working_pressure_angle)
    m1 = tw / math.sqrt((ra1 - 2.0 * math.pi / z1) * (ra2 - (eps - 1.0) * 2.0 * math.pi / z2))
    m2 = tw / math.sqrt((ra2 - 2.0 * math.pi / z2) * (ra1 - (eps - 1.0) * 2.0 * math.pi / z1))
    return max(1.0, m1), max(1.0, m2)


def hertz_line_contact(force_per_length, radius_1, radius_2, material):
    """
    Return the Hertz peak pressure (Pa) of two parallel cylinders in line contact.

    p0 = sqrt(F' E* / (pi R)), 1/R = 1/R1 + 1/R2, 1/E* = 2 (1 - nu^2) / E (same material);
    F' in N/m, radii in m (array-friendly; a negative force gives 0).
    """
    e, nu = material.youngs_modulus, material.poisson_ratio
    e_star = e / (2.0 * (1.0 - nu * nu))
    r1 = np.asarray(radius_1, dtype=float)
    r2 = np.asarray(radius_2, dtype=float)
    red = r1 * r2 / (r1 + r2)
    return np.sqrt(np.maximum(np.asarray(force_per_length, dtype=float), 0.0) * e_star
                   / (math.pi * red))


# ---------------------------------------------------------------------------------------------
# ISO 6336-1 dynamic factor, method B

@dataclass(frozen=True)
class DynamicFactor:
    """Result of ISO 6336-1 method B (speeds in rad/s of the pinion)."""

    k_v: float
    resonance_ratio: float     # N = n1 / n_E1 (-)
    resonance_speed: float     # n_E1 (rad/s)
    region: str                # subcritical | main resonance | intermediate | supercritical
    n_s: float                 # lower bound of the main resonance region N_S (-)
    b_p: float
    b_f: float
    b_k: float


def _cv_factors(eps_gamma):
    """Return C_v1 .. C_v7 of ISO 6336-1 Table 8 for the total contact ratio eps_gamma."""
    if eps_gamma <= 2.0:
        c2, c3, c4, c6 = 0.34, 0.23, 0.90, 0.47
    else:
        c2 = 0.57 / (eps_gamma - 0.3)
        c3 = 0.096 / (eps_gamma - 1.56)
        c4 = (0.57 - 0.05 * eps_gamma) / (eps_gamma - 1.44)
        c6 = 0.12 / (eps_gamma - 1.74)
    if eps_gamma <= 1.5:
        c7 = 0.75
    elif eps_gamma <= 2.5:
        c7 = 0.125 * math.sin(math.pi * (eps_gamma - 2.0)) + 0.875
    else:
        c7 = 1.0
    return 0.32, c2, c3, c4, 0.47, c6, c7


def dynamic_factor_b(speed, resonance_speed, load_per_width, single_stiffness_per_width,
                     f_pb_eff, f_f_eff, tip_relief, eps_gamma):
    """
    Return ISO 6336-1 method B K_v at pinion speed speed (rad/s).

    resonance_speed n_E1 (rad/s); load_per_width K_A F_t / b (N/m);
    single_stiffness_per_width c' (N/m per m); effective pitch and profile deviations and the
    tip relief C_a (m); eps_gamma total contact ratio. Intermediate region: linear between the
    main-resonance value at N = 1.15 and the supercritical value at N = 1.5.
    """
    n = abs(speed) / resonance_speed
    w = load_per_width
    b_p = single_stiffness_per_width * f_pb_eff / w
    b_f = single_stiffness_per_width * f_f_eff / w
    b_k = abs(1.0 - single_stiffness_per_width * tip_relief / w)
    c1, c2, c3, c4, c5, c6, c7 = _cv_factors(eps_gamma)
    n_s = 0.85 if w >= 100e3 else 0.5 + 0.35 * math.sqrt(w / 100e3)
    main = c1 * b_p + c2 * b_f + c4 * b_k + 1.0
    sup = c5 * b_p + c6 * b_f + c7
    if n <= n_s:
        k_v, region = n * (c1 * b_p + c2 * b_f + c3 * b_k) + 1.0, 'subcritical'
    elif n <= 1.15:
        k_v, region = main, 'main resonance'
    elif n < 1.5:
        k_v, region = sup + (main - sup) / 0.35 * (1.5 - n), 'intermediate'
    else:
        k_v, region = sup, 'supercritical'
    return DynamicFactor(k_v=float(k_v), resonance_ratio=float(n),
                         resonance_speed=float(resonance_speed), region=region, n_s=n_s,
                         b_p=b_p, b_f=b_f, b_k=b_k)


def iso1328_deviations(gear, grade):
    """
    Return (f_pt, f_falpha) in m of ISO 1328-1:1995 for accuracy grade grade (1..12).

    f_pt = (0.3 (m + 0.4 sqrt(d)) + 4) 2^((Q-5)/2), f_falpha = (2.5 sqrt(m) + 0.17 sqrt(d)
    + 0.5) 2^((Q-5)/2), with m and d in mm and the results in um (converted to m here).
    """
    m = gear.module * 1e3
    d = gear.teeth * gear.module * 1e3
    scale = 2.0 ** (0.5 * (grade - 5))
    f_pt = (0.3 * (m + 0.4 * math.sqrt(d)) + 4.0) * scale
    f_fa = (2.5 * math.sqrt(m) + 0.17 * math.sqrt(d) + 0.5) * scale
    return f_pt * 1e-6, f_fa * 1e-6


def mesh_stiffness_per_width(gearset):
    """
    Return (c', c_gamma_alpha) in N/m per m of face width.

    From gear_twin.model.mesh_stiffness (ISO 6336-1 method B, the dynamics' own values), so the
    rating and the twin use the same stiffness; its load correction is taken at the gear set's
    rating point.
    """
    s = iso_mesh_stiffness(gearset)
    return float(s.single_per_width), float(s.mesh_per_width)


# ---------------------------------------------------------------------------------------------
# Rating

@dataclass(frozen=True)
class IsoRating:
    """ISO 6336 rating of a spur pair at one operating point (SI units; index 0 pinion)."""

    power: float
    speed: float                 # pinion speed (rad/s)
    torque: float                # pinion torque (N m)
    tangential_force: float      # F_t at the reference circle (N)
    normal_force: float          # F_bn along the line of action (N)
    dynamic: DynamicFactor
    k_a: float
    z_h: float
    z_e: float
    z_eps: float
    z_b: float
    z_d: float
    sigma_h0: float              # nominal contact stress at the pitch point (Pa)
    sigma_h: tuple               # working contact stress pinion, wheel (Pa)
    sigma_hp: tuple              # permissible contact stress (Pa)
    safety_h: tuple
    y_f: tuple                   # method B (outer point of single contact)
    y_s: tuple
    y_eps: float                 # 1 for method B
    y_fa: tuple                  # load at the tip (cross-check)
    y_sa: tuple
    y_eps_tip: float             # 0.25 + 0.75 / eps_alpha, goes with y_fa, y_sa
    sigma_f0: tuple              # nominal root stress, method B (Pa)
    sigma_f0_tip: tuple          # nominal root stress, load at tip with Y_eps (Pa)
    sigma_f: tuple               # working root stress (Pa)
    sigma_fp: tuple              # permissible root stress (Pa)
    safety_f: tuple
    life_cycles: tuple           # load cycles of each gear used for the life factors (-)
    y_nt: tuple
    z_nt: tuple
    mesh_stiffness_per_width: float   # c_gamma_alpha (N/m per m)
    single_stiffness_per_width: float  # c' (N/m per m)
    accuracy_grade: int
    k_h_beta: float = 1.0        # face load factors (contact, root) used (-)
    k_f_beta: float = 1.0
    k_h_alpha: float = 1.0       # transverse load factors (contact, root) used (-)
    k_f_alpha: float = 1.0
    tip_relief: float = 0.0      # C_a used by K_v method B (m)
    tip_relief_source: str = ''  # 'given' or 'C_ay, none given' (the running-in amount)

    @property
    def k_v(self):
        """Return the ISO 6336-1 method B dynamic factor K_v (-)."""
        return self.dynamic.k_v

    def table(self):
        """
        Return (key, label, pinion, wheel, unit) rows (MPa where stress; wheel None if one).

        ``key`` is a stable machine name (the JSON key of gear_twin_rate); ``label`` the text,
        which may carry values (region, Y_eps).
        """
        mpa = 1e-6
        return [
            ('k_v', 'K_v (ISO 6336-1 B, ' + self.dynamic.region + ')', self.dynamic.k_v, None,
             '-'),
            ('resonance_ratio', 'N = n1 / n_E1', self.dynamic.resonance_ratio, None, '-'),
            ('tip_relief', f'C_a tip relief ({self.tip_relief_source})',
             self.tip_relief * 1e6, None, 'um'),
            ('k_h_beta', 'K_Hbeta (face load, contact)', self.k_h_beta, None, '-'),
            ('k_f_beta', 'K_Fbeta (face load, root)', self.k_f_beta, None, '-'),
            ('k_h_alpha', 'K_Halpha (transverse load, contact)', self.k_h_alpha, None, '-'),
            ('k_f_alpha', 'K_Falpha (transverse load, root)', self.k_f_alpha, None, '-'),
            ('z_h', 'Z_H (zone factor)', self.z_h, None, '-'),
            ('z_e', 'Z_E (elasticity factor)', self.z_e * 1e-3, None, 'sqrt(MPa)'),
            ('z_eps', 'Z_eps (contact ratio factor)', self.z_eps, None, '-'),
            ('z_b_z_d', 'Z_B / Z_D', self.z_b, self.z_d, '-'),
            ('sigma_h0', 'sigma_H0', self.sigma_h0 * mpa, None, 'MPa'),
            ('sigma_h', 'sigma_H', self.sigma_h[0] * mpa, self.sigma_h[1] * mpa, 'MPa'),
            ('sigma_hp', 'sigma_HP', self.sigma_hp[0] * mpa, self.sigma_hp[1] * mpa, 'MPa'),
            ('s_h', 'S_H', self.safety_h[0], self.safety_h[1], '-'),
            ('y_f', 'Y_F (method B)', self.y_f[0], self.y_f[1], '-'),
            ('y_s', 'Y_S (method B)', self.y_s[0], self.y_s[1], '-'),
            ('y_fa', 'Y_Fa / tip load', self.y_fa[0], self.y_fa[1], '-'),
            ('y_sa', 'Y_Sa / tip load', self.y_sa[0], self.y_sa[1], '-'),
            ('y_eps_tip', 'Y_eps (tip load)', self.y_eps_tip, None, '-'),
            ('sigma_f0', 'sigma_F0 (method B, Y_eps = 1)', self.sigma_f0[0] * mpa,
             self.sigma_f0[1] * mpa, 'MPa'),
            ('sigma_f0_tip', f'sigma_F0 (tip load, Y_eps = {self.y_eps_tip:.3f})',
             self.sigma_f0_tip[0] * mpa, self.sigma_f0_tip[1] * mpa, 'MPa'),
            ('sigma_f', 'sigma_F', self.sigma_f[0] * mpa, self.sigma_f[1] * mpa, 'MPa'),
            ('sigma_fp', 'sigma_FP', self.sigma_fp[0] * mpa, self.sigma_fp[1] * mpa, 'MPa'),
            ('s_f', 'S_F', self.safety_f[0], self.safety_f[1], '-'),
        ]

    def rows(self):
        """Return (label, pinion, wheel, unit) rows for a printed table (see ``table``)."""
        return [(label, a, b, unit) for _, label, a, b, unit in self.table()]


def face_load_factor_root(k_h_beta, gear, face_width):
    """
    Return ISO 6336-3 K_Fbeta = K_Hbeta^N_F, N_F = (b/h)^2 / (1 + b/h + (b/h)^2).

    h = (h_aP* + h_fP*) m, the tooth depth of the gear cut by the basic rack.
    """
    bh = face_width / ((gear.addendum_coefficient + gear.dedendum_coefficient) * gear.module)
    return float(k_h_beta) ** (bh * bh / (1.0 + bh + bh * bh))


def rate_gearset(gearset, power=None, speed=None, accuracy_grade=6, life_cycles=None,
                 tip_relief=None, k_beta=1.0, k_alpha=1.0, optimum=False, k_h_beta=None,
                 k_f_beta=None, k_h_alpha=None, k_f_alpha=None):
    """
    Rate a spur gear set by ISO 6336 at power (W) and pinion speed (rad/s); no ROS needed.

    Defaults: the gear set's rating point, ISO 1328 grade 6, design life
    gearset.rating.required_life_cycles load cycles on the pinion (the wheel sees 1/u of them),
    no tip relief (C_a = the running-in amount C_ay). Returns an IsoRating.
    Load factors: ``k_h_beta`` / ``k_f_beta`` (ISO's K_Hbeta, K_Fbeta; default ``k_beta``;
    with only k_h_beta given, K_Fbeta = K_Hbeta^N_F of ISO 6336-3) and ``k_h_alpha`` /
    ``k_f_alpha`` (default ``k_alpha``), each >= 1. ``tip_relief``: C_a (m) for K_v.
    """
    if k_f_beta is None:
        k_f_beta = (k_beta if k_h_beta is None else face_load_factor_root(
            k_h_beta, gearset.pinion, min(gearset.pinion.face_width, gearset.wheel.face_width)))
    k_h_beta = k_beta if k_h_beta is None else k_h_beta
    k_h_alpha = k_alpha if k_h_alpha is None else k_h_alpha
    k_f_alpha = k_alpha if k_f_alpha is None else k_f_alpha
    for name, value in (('K_Hbeta', k_h_beta), ('K_Fbeta', k_f_beta), ('K_Halpha', k_h_alpha),
                        ('K_Falpha', k_f_alpha)):
        if not (math.isfinite(float(value)) and 1.0 <= float(value) <= 10.0):
            raise ValueError(f'rate_gearset: {name} = {value!r}: allowed range [1, 10] (-)')
    if tip_relief is not None and not (math.isfinite(float(tip_relief))
                                       and 0.0 <= float(tip_relief) <= 1e-3):
        raise ValueError(f'rate_gearset: tip relief C_a = {tip_relief!r} m: allowed range '
                         '[0, 1e-3] m')
    power = gearset.rating.power if power is None else float(power)
    speed = gearset.rating.speed if speed is None else float(speed)
    if not (power > 0.0 and speed > 0.0 and math.isfinite(power) and math.isfinite(speed)):
        raise ValueError(f'rate_gearset: power = {power!r} W and speed = {speed!r} rad/s must '
                         'be finite and > 0')
    p, w, mat = gearset.pinion, gearset.wheel, gearset.material
    geom = pair_geometry(gearset)
    alpha = p.pressure_angle
    b = min(p.face_width, w.face_width)
    torque = power / speed
    f_t = torque / geom.pinion.pitch_radius
    f_bn = torque / geom.pinion.base_radius
    k_a = gearset.rating.application_factor
    load = k_a * f_t / b
    u = geom.gear_ratio
    # Dynamic factor.
    c_single, c_mesh = mesh_stiffness_per_width(gearset)
    m_red = geom.equivalent_mass / b            # kg per m of face width, m* of ISO 6336-1
    resonance = math.sqrt(c_mesh / m_red) / p.teeth
    f_pt, f_fa = iso1328_deviations(p, accuracy_grade)
    f_pb = f_pt * math.cos(alpha)
    y_p = min(0.075 * f_pb, 3e-6)
    y_f = min(0.075 * f_fa, 3e-6)
    sig_hlim = mat.sigma_h_lim * 1e-6
    c_ay = (1.0 / 18.0 * (sig_hlim / 97.0 - 18.45) ** 2 + 1.5) * 1e-6
    c_a = c_ay if tip_relief is None else float(tip_relief)
    dyn = dynamic_factor_b(speed, resonance, load, c_single, f_pb - y_p, f_fa - y_f, c_a,
                           geom.contact_ratio)
    k_v = dyn.k_v
    # Contact.
    z_h = zone_factor(geom, alpha)
    z_e = elasticity_factor(mat)
    z_eps = math.sqrt((4.0 - geom.contact_ratio) / 3.0)
    z_b, z_d = single_pair_factors(geom)
    d1 = 2.0 * geom.pinion.pitch_radius
    sigma_h0 = z_h * z_e * z_eps * math.sqrt(f_t / (d1 * b) * (u + 1.0) / u)
    kk = math.sqrt(k_a * k_v * k_h_beta * k_h_alpha)
    sigma_h = (z_b * sigma_h0 * kk, z_d * sigma_h0 * kk)
    n_life = gearset.rating.required_life_cycles if life_cycles is None else float(life_cycles)
    cycles = (n_life, n_life / u)
    z_nt = tuple(life_factor_contact(n, optimum) for n in cycles)
    sigma_hg = tuple(mat.sigma_h_lim * z for z in z_nt)
    sigma_hp = tuple(s / S_H_MIN for s in sigma_hg)
    safety_h = tuple(g / s for g, s in zip(sigma_hg, sigma_h))
    # Tooth root.
    d_en = single_contact_diameters(gearset, geom)
    fb = [form_factors(g, d) for g, d in zip((p, w), d_en)]
    ft = [form_factors(g, 2.0 * gg.tip_radius)
          for g, gg in zip((p, w), (geom.pinion, geom.wheel))]
    y_eps_tip = 0.25 + 0.75 / geom.contact_ratio
    # Y_B: ISO 6336-3 rim thickness factor (1 for solid blanks and rims s_R >= 1.2 h_t)
    sigma_f0 = tuple(f_t / (b * p.module) * f.y_f * f.y_s * g.rim_factor
                     for f, g in zip(fb, (p, w)))
    sigma_f0_tip = tuple(f_t / (b * p.module) * f.y_f * f.y_s * y_eps_tip * g.rim_factor
                         for f, g in zip(ft, (p, w)))
    kf = k_a * k_v * k_f_beta * k_f_alpha
    sigma_f = tuple(s * kf for s in sigma_f0)
    y_nt = tuple(life_factor_root(n, optimum) for n in cycles)
    sigma_fg = tuple(mat.sigma_f_lim * Y_ST * y for y in y_nt)
    sigma_fp = tuple(s / S_F_MIN for s in sigma_fg)
    safety_f = tuple(g / s for g, s in zip(sigma_fg, sigma_f))
    return IsoRating(
        power=power, speed=speed, torque=torque, tangential_force=f_t, normal_force=f_bn,
        dynamic=dyn, k_a=k_a, z_h=z_h, z_e=z_e, z_eps=z_eps, z_b=z_b, z_d=z_d,
        sigma_h0=sigma_h0, sigma_h=sigma_h, sigma_hp=sigma_hp, safety_h=safety_h,
        y_f=tuple(f.y_f for f in fb), y_s=tuple(f.y_s for f in fb), y_eps=1.0,
        y_fa=tuple(f.y_f for f in ft), y_sa=tuple(f.y_s for f in ft), y_eps_tip=y_eps_tip,
        sigma_f0=sigma_f0, sigma_f0_tip=sigma_f0_tip, sigma_f=sigma_f, sigma_fp=sigma_fp,
        safety_f=safety_f, life_cycles=cycles, y_nt=y_nt, z_nt=z_nt,
        mesh_stiffness_per_width=c_mesh, single_stiffness_per_width=c_single,
        accuracy_grade=int(accuracy_grade), k_h_beta=float(k_h_beta), k_f_beta=float(k_f_beta),
        k_h_alpha=float(k_h_alpha), k_f_alpha=float(k_f_alpha), tip_relief=float(c_a),
        tip_relief_source='C_ay, none given' if tip_relief is None else 'given')
