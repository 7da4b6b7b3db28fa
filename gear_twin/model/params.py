"""
Parameters of a spur-gear stage: frozen dataclasses in SI units, validated on construction.

Every quantity is SI (m, kg, s, N, Pa, rad) inside the code. The YAML edge accepts SI values and a
few names with an explicit unit suffix (``pressure_angle_deg``) which are converted on load.
Each validation error names the field, the value and the allowed range.
"""

from dataclasses import asdict, dataclass, field, fields, replace
import hashlib
import json
import math
from pathlib import Path
from typing import Optional, Tuple

from gear_twin.model.errors import ConfigError
from gear_twin.model.geometry import pair_geometry
import yaml


def _check(name, value, low=None, high=None, low_open=False, high_open=False, unit=None):
    """
    Raise ConfigError unless low <= value <= high (open ends where asked).

    unit: the unit of value and range ('m', 'Pa', ...; '-' dimensionless); default from the
    field name (:data:`UNITS`). Angles (rad) are also shown in degrees.
    """
    unit = _unit_of(name) if unit is None else unit
    try:
        ok = math.isfinite(float(value))
    except (TypeError, ValueError):
        raise ConfigError(f'{name} = {value!r}: must be a number{_in_unit(unit)}') from None
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        shown = f'{value!r} rad ({math.degrees(value):.4g} deg)' if unit == 'rad' else \
            f'{value!r}'
        raise ConfigError(f'{name} = {shown}: allowed range '
                          f'{_range_text(low, high, low_open, high_open, unit)}')


#: Units of the config fields by name (SI; '-' dimensionless), for messages.
UNITS = {
    'teeth': 'teeth', 'module': 'm', 'face_width': 'm', 'bore_radius': 'm',
    'pressure_angle': 'rad', 'profile_shift': '-', 'addendum_coefficient': '-',
    'dedendum_coefficient': '-', 'root_fillet_coefficient': '-', 'extra_inertia': 'kg m^2',
    'hub_radius': 'm', 'rim_radius': 'm', 'thickness': 'm', 'offset': 'm', 'hub_width': 'm',
    'youngs_modulus': 'Pa',
    'poisson_ratio': '-', 'density': 'kg/m^3', 'sigma_h_lim': 'Pa', 'sigma_f_lim': 'Pa',
    'fatigue_exponent_f': '-', 'mesh_damping_ratio': '-', 'mesh_damping_coefficient': 'N s/m',
    'modal_damping_ratio': '-', 'internal_rate': 'Hz', 'backlash': 'm',
    'transmission_error': 'm', 'n_modes': 'modes', 'power': 'W', 'speed': 'rad/s',
    'application_factor': '-', 'max_torque_factor': '-', 'max_speed_factor': '-',
    'required_life_cycles': 'cycles', 'centre_distance': 'm',
}

#: Required fields (no default): what they are, with an example value (the paper's pinion).
REQUIRED = {
    'teeth': ('number of teeth z', '38'),
    'module': ('module m', '0.003'),
    'face_width': ('face width b', '0.02'),
    'bore_radius': ('bore radius', '0.015'),
    'hub_radius': ('outer radius of the hub', '0.025'),
    'rim_radius': ('inner radius of the rim', '0.045'),
    'thickness': ('axial thickness of the web', '0.008'),
}


def _unit_of(name):
    leaf = name.rsplit('.', 1)[-1].split('[', 1)[0]
    return UNITS.get(leaf, '')


def _in_unit(unit):
    return f' in {unit}' if unit and unit != '-' else ''


def _range_text(low, high, low_open=False, high_open=False, unit=''):
    """Return e.g. '(0, 2] m', '[10, 35] deg' style text of a range with its unit."""
    def text(lo, hi):
        a = '-inf' if lo is None else f'{lo:g}'
        b = 'inf' if hi is None else f'{hi:g}'
        return ('(' if low_open or lo is None else '[') + f'{a}, {b}' + (
            ')' if high_open or hi is None else ']')
    out = text(low, high)
    if unit == 'rad':
        deg = text(None if low is None else math.degrees(low),
                   None if high is None else math.degrees(high))
        return f'{out} rad = {deg} deg'
    if unit == '-':
        return f'{out} (dimensionless)'
    return f'{out} {unit}'.rstrip()


@dataclass(frozen=True)
class Material:
    """Linear-elastic, isotropic gear steel with its ISO 6336-5 strength values."""

    name: str = 'C4320'
    youngs_modulus: float = 210e9        # Young's modulus E (Pa)
    poisson_ratio: float = 0.3           # Poisson's ratio nu (-)
    density: float = 7850.0              # density rho (kg/m^3)
    sigma_h_lim: float = 1500e6          # contact endurance limit sigma_Hlim (Pa)
    sigma_f_lim: float = 500e6           # nominal tooth-root endurance limit sigma_Flim (Pa)
    fatigue_exponent_f: float = 0.0      # S-N slope for root stress (0: derived from ISO 6336-3)

    def __post_init__(self):
        _check('material.youngs_modulus', self.youngs_modulus, 1e9, 1e12)
        _check('material.poisson_ratio', self.poisson_ratio, 0.0, 0.5, high_open=True)
        _check('material.density', self.density, 100.0, 30000.0)
        _check('material.sigma_h_lim', self.sigma_h_lim, 1e6, 1e10, low_open=True)
        _check('material.sigma_f_lim', self.sigma_f_lim, 1e6, 1e10, low_open=True)
        _check('material.fatigue_exponent_f', self.fatigue_exponent_f, 0.0, 100.0)

    @property
    def shear_modulus(self):
        """Shear modulus G (Pa)."""
        return self.youngs_modulus / (2.0 * (1.0 + self.poisson_ratio))


@dataclass(frozen=True)
class Web:
    """
    Optional rim + web + hub blank: a web between hub and rim, recessed on both faces.

    The rim (rim_radius .. teeth) has the full face width b. The web (hub_radius .. rim_radius)
    has the axial thickness ``thickness``, its mid-plane at z = ``offset`` from the gear's
    mid-plane (0: symmetric recesses of depth (b - thickness) / 2). The hub (bore ..
    hub_radius) has the axial width ``hub_width`` (default b), symmetric about the gear's
    mid-plane: wider than b it stands proud of both faces, narrower it is recessed. The rim
    thickness under the root circle s_R = r_f - rim_radius must be at least 0.5 h_t (the
    lower end of the ISO 6336-3 rim factor Y_B; ``Gear`` checks it with the tooth depth h_t).
    """

    hub_radius: float       # outer radius of the hub (m)
    rim_radius: float       # inner radius of the rim, full face width (m)
    thickness: float        # axial thickness of the web (m)
    offset: float = 0.0     # axial offset of the web mid-plane from the gear mid-plane (m)
    hub_width: Optional[float] = None   # axial width of the hub (m); None: the face width

    def __post_init__(self):
        _check('web.hub_radius', self.hub_radius, 0.0, None, low_open=True)
        _check('web.rim_radius', self.rim_radius, self.hub_radius, None, low_open=True)
        _check('web.thickness', self.thickness, 0.0, None, low_open=True)
        _check('web.offset', self.offset, -1.0, 1.0)
        if self.hub_width is not None:
            _check('web.hub_width', self.hub_width, 0.0, None, low_open=True)


# ---------------------------------------------------------------------------------------------
# Micro-geometry of a gear: profile modification and ISO 1328 accuracy (issue 19). They do not
# enter the FE model (basis.fe_hash leaves them out), only the loaded tooth contact.

RELIEF_SHAPES = ('linear', 'parabolic')
DEVIATION_PATTERNS = ('none', 'worst', 'random')
MAX_RELIEF = 200e-6      # largest tip / root relief accepted (m)


def _micro_check(name, value, low, high, unit, fix, low_open=False):
    """Raise ConfigError naming field, value, allowed range with its unit and the fix."""
    try:
        _check(name, value, low, high, low_open=low_open)
    except ConfigError as exc:
        raise ConfigError(f'{exc} {unit}; {fix}') from None


@dataclass(frozen=True)
class ProfileModification:
    """
    Tip and root relief of one gear's drive flanks, along the line of action (m).

    Tip relief C_a removes material from the start of relief up to the tip: amount
    C_a ((L - L_s) / (L_a - L_s))^e at roll length L (e = 1 linear, 2 parabolic), L_a the roll
    length of the tip and L_s of the start of relief, given either as a diameter
    (tip_relief_diameter, between base and tip circle) or as a length along the path of contact
    (tip_relief_length, <= g_alpha). Neither: the long relief, starting at the single-contact
    point (relief length (eps_alpha - 1) p_b). Root relief C_f is the same towards the start of
    the active profile (root_relief_diameter / root_relief_length; default the long relief).
    """

    tip_relief: float = 0.0                        # C_a (m)
    tip_relief_diameter: Optional[float] = None    # d_Ca, start of tip relief (m)
    tip_relief_length: Optional[float] = None      # L_Ca along the path of contact (m)
    root_relief: float = 0.0                       # C_f (m)
    root_relief_diameter: Optional[float] = None   # d_Cf, start of root relief (m)
    root_relief_length: Optional[float] = None     # L_Cf along the path of contact (m)
    shape: str = 'linear'                          # linear | parabolic

    def __post_init__(self):
        fix = "set it in the gear's profile_modification mapping"
        for kind in ('tip', 'root'):
            _micro_check(f'profile_modification.{kind}_relief', getattr(self, f'{kind}_relief'),
                         0.0, MAX_RELIEF, 'm', fix)
            d = getattr(self, f'{kind}_relief_diameter')
            n = getattr(self, f'{kind}_relief_length')
            if d is not None and n is not None:
                raise ConfigError(f'profile_modification.{kind}_relief_diameter = {d!r} and'
                                  f' {kind}_relief_length = {n!r}: give at most one of the two'
                                  ' (neither: the long relief from the single-contact point)')
            if d is not None:
                _micro_check(f'profile_modification.{kind}_relief_diameter', d, 0.0, 10.0, 'm',
                             fix, low_open=True)
            if n is not None:
                _micro_check(f'profile_modification.{kind}_relief_length', n, 0.0, 1.0, 'm',
                             fix, low_open=True)
        if self.shape not in RELIEF_SHAPES:
            raise ConfigError(f'profile_modification.shape = {self.shape!r}: allowed'
                              f' {", ".join(RELIEF_SHAPES)}')

    @property
    def exponent(self):
        """Exponent e of the relief curve: 1 linear, 2 parabolic (-)."""
        return 1.0 if self.shape == 'linear' else 2.0


@dataclass(frozen=True)
class Quality:
    """
    ISO 1328-1 accuracy of one gear and the deviation pattern the contact analysis applies.

    grade: ISO 1328-1 accuracy grade (1..12); pattern 'none' (ideal teeth; the grade still rates
    K_v), 'worst' (deterministic: single pitch deviations of +-f_pt on alternate teeth and the
    profile slope deviation f_Halpha on every tooth, tip heavy) or 'random' (seeded: per tooth
    uniform within the tolerances). pitch_deviation / profile_slope_deviation /
    profile_form_deviation (m) override the values from the grade.
    """

    grade: int = 6
    pattern: str = 'none'
    seed: int = 0
    pitch_deviation: Optional[float] = None          # f_pt (m)
    profile_slope_deviation: Optional[float] = None  # f_Halpha (m)
    profile_form_deviation: Optional[float] = None   # f_falpha (m)

    def __post_init__(self):
        fix = "set it in the gear's quality mapping"
        for name in ('grade', 'seed'):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ConfigError(f'quality.{name} = {v!r}: must be an integer; {fix}')
        _micro_check('quality.grade', self.grade, 1, 12, '(ISO 1328-1 grade)', fix)
        _micro_check('quality.seed', self.seed, 0, 2 ** 32 - 1, '(-)', fix)
        if self.pattern not in DEVIATION_PATTERNS:
            raise ConfigError(f'quality.pattern = {self.pattern!r}: allowed'
                              f' {", ".join(DEVIATION_PATTERNS)}')
        for name in ('pitch_deviation', 'profile_slope_deviation', 'profile_form_deviation'):
            v = getattr(self, name)
            if v is not None:
                _micro_check(f'quality.{name}', v, 0.0, 1e-3, 'm', fix)


@dataclass(frozen=True)
class Gear:
    """One external spur gear cut by the standard basic rack (ISO 53 profile A by default)."""

    teeth: int
    module: float                          # module m (m)
    face_width: float                      # face width b (m)
    bore_radius: float                     # bore radius (m)
    pressure_angle: float = math.radians(20.0)   # rack pressure angle alpha (rad)
    profile_shift: float = 0.0             # profile shift coefficient x (-)
    addendum_coefficient: float = 1.0      # h_aP* (-)
    dedendum_coefficient: float = 1.25     # h_fP* (-)
    root_fillet_coefficient: float = 0.38  # rack tip radius rho_fP / m (-)
    extra_inertia: float = 0.0             # shaft/hub/coupling inertia on the blank (kg m^2)
    web: Optional[Web] = None
    profile_modification: ProfileModification = field(default_factory=ProfileModification)
    quality: Quality = field(default_factory=Quality)

    def __post_init__(self):
        if not isinstance(self.teeth, int) or isinstance(self.teeth, bool):
            raise ConfigError(f'gear.teeth = {self.teeth!r}: must be an integer number of '
                              'teeth')
        # The floor of 6 teeth only applies with a large profile shift: the undercut check
        # below names the real limit (17.1 teeth at x = 0 for the ISO 53 A rack) first.
        _check('gear.teeth', self.teeth, 1, 1000)
        _check('gear.module', self.module, 1e-4, 0.1)
        _check('gear.face_width', self.face_width, 0.0, 2.0, low_open=True)
        _check('gear.pressure_angle', self.pressure_angle,
               math.radians(10.0), math.radians(35.0))
        _check('gear.profile_shift', self.profile_shift, -1.0, 1.5)
        _check('gear.addendum_coefficient', self.addendum_coefficient, 0.5, 1.5)
        _check('gear.dedendum_coefficient', self.dedendum_coefficient,
               self.addendum_coefficient, 2.0, low_open=True)
        _check('gear.root_fillet_coefficient', self.root_fillet_coefficient, 0.0, 0.5)
        _check('gear.extra_inertia', self.extra_inertia, 0.0, None)
        _check('gear.bore_radius', self.bore_radius, 0.0, None, low_open=True)
        # The generating rack's addendum is the gear's dedendum h_fP; its straight flank ends
        # rho_fP (1 - sin alpha) below the rack tip.
        z_min = (2.0 * (self.dedendum_coefficient - self.root_fillet_coefficient
                        * (1.0 - math.sin(self.pressure_angle)) - self.profile_shift)
                 / math.sin(self.pressure_angle) ** 2)
        if self.teeth < z_min - 1e-9:
            x_min = (self.dedendum_coefficient - self.root_fillet_coefficient
                     * (1.0 - math.sin(self.pressure_angle))
                     - 0.5 * self.teeth * math.sin(self.pressure_angle) ** 2)
            cure = (f'profile_shift >= {x_min:.3f} (allowed range [-1, 1.5])' if x_min <= 1.5
                    else f'no profile shift in [-1, 1.5] cures it (needs {x_min:.3f})')
            raise ConfigError(
                f'gear.teeth = {self.teeth}: undercut by the basic rack at profile shift'
                f' {self.profile_shift:g} (it undercuts below {z_min:.2f} teeth at this'
                f' shift); allowed: teeth >= {math.ceil(z_min - 1e-9)}, or {cure}')
        _check('gear.teeth', self.teeth, 6, 1000)
        # Geometry checks that need derived radii.
        r = 0.5 * self.teeth * self.module
        r_root = r - self.module * (self.dedendum_coefficient - self.profile_shift)
        if self.bore_radius >= r_root - 1.5 * self.module:
            raise ConfigError(
                f'gear.bore_radius = {self.bore_radius!r}: must leave a rim of at least'
                f' 1.5 modules ({1.5 * self.module * 1e3:g} mm) under the root circle'
                f' (radius {r_root * 1e3:g} mm), allowed range'
                f' (0, {r_root - 1.5 * self.module:g}) m')
        if self.web is not None:
            self._check_web(r_root)

    def _check_web(self, r_root):
        """Validate the rim + web + hub blank against this gear's radii and face width (m)."""
        w, b = self.web, self.face_width
        fix = "change it in the gear's web mapping (or drop web: for a solid blank)"
        if w.hub_radius <= self.bore_radius:
            raise ConfigError(f'web.hub_radius = {w.hub_radius!r}: allowed range'
                              f' ({self.bore_radius:g}, rim_radius) m (above the bore); {fix}')
        s_min = self.rim_thickness_min
        if w.rim_radius > r_root - s_min:
            h_t = self.tooth_depth
            raise ConfigError(
                f'web.rim_radius = {w.rim_radius!r}: allowed range (hub_radius,'
                f' {r_root - s_min:g}] m: the rim under the root circle (radius {r_root:g} m)'
                f' would be s_R = {r_root - w.rim_radius:.4g} m, below the ISO 6336-3 limit'
                f' s_R >= 0.5 h_t = {0.5 * h_t:.4g} m (tooth depth h_t = {h_t:.4g} m, and at'
                f' least 1 module); {fix}')
        if w.thickness > b:
            raise ConfigError(f'web.thickness = {w.thickness!r}: allowed range'
                              f' (0, {b:g}] m (at most the face width); {fix}')
        lim = 0.5 * (b - w.thickness)
        if abs(w.offset) > lim * (1 + 1e-12):
            raise ConfigError(f'web.offset = {w.offset!r}: allowed range [{-lim:g}, {lim:g}] m'
                              f' (the web of thickness {w.thickness:g} m inside the face width'
                              f' {b:g} m); {fix}')
        if w.hub_width is not None:
            lo = w.thickness + 2.0 * abs(w.offset)
            if not (lo * (1 - 1e-12) <= w.hub_width <= 4.0 * b):
                raise ConfigError(f'web.hub_width = {w.hub_width!r}: allowed range [{lo:g},'
                                  f' {4.0 * b:g}] m (the hub holds the web: at least'
                                  f' thickness + 2 |offset|; at most 4 face widths); {fix}')

    @property
    def root_radius(self):
        """Root-circle radius r_f (m)."""
        return 0.5 * self.teeth * self.module - self.module * (
            self.dedendum_coefficient - self.profile_shift)

    @property
    def tooth_depth(self):
        """Tooth depth h_t = (h_aP* + h_fP*) m (m), tip to root circle."""
        return self.module * (self.addendum_coefficient + self.dedendum_coefficient)

    @property
    def rim_thickness_min(self):
        """Smallest rim under the root circle (m): max(0.5 h_t (ISO 6336-3 Y_B), 1 module)."""
        return max(0.5 * self.tooth_depth, self.module)

    @property
    def rim_thickness(self):
        """Rim thickness under the root circle s_R (m); None for a solid blank."""
        return None if self.web is None else self.root_radius - self.web.rim_radius

    @property
    def hub_width(self):
        """Axial width of the hub (m): the web's hub_width, else the face width."""
        if self.web is None or self.web.hub_width is None:
            return self.face_width
        return self.web.hub_width

    @property
    def rim_factor(self):
        """
        ISO 6336-3 rim thickness factor Y_B (-) of an external gear.

        1 for s_R / h_t >= 1.2 (and for a solid blank); 1.6 ln(2.242 h_t / s_R) for
        0.5 < s_R / h_t < 1.2 (thinner rims are refused on construction).
        """
        s_r = self.rim_thickness
        if s_r is None or s_r >= 1.2 * self.tooth_depth:
            return 1.0
        return 1.6 * math.log(2.242 * self.tooth_depth / s_r)


@dataclass(frozen=True)
class Damping:
    """
    Mesh and body damping.

    The mesh damping coefficient (the paper's k, N s/m) is either given directly or follows from a
    damping ratio zeta of the mesh mode: k = 2 zeta sqrt(c0 m_e).
    """

    mesh_damping_ratio: float = 0.05           # zeta of the mesh mode (-)
    mesh_damping_coefficient: Optional[float] = None   # k (N s/m); overrides the ratio
    modal_damping_ratio: float = 0.02           # zeta of each FE body mode (-)

    def __post_init__(self):
        _check('damping.mesh_damping_ratio', self.mesh_damping_ratio, 0.0, 2.0)
        if self.mesh_damping_coefficient is not None:
            _check('damping.mesh_damping_coefficient', self.mesh_damping_coefficient, 0.0, 1e9)
        _check('damping.modal_damping_ratio', self.modal_damping_ratio, 0.0, 1.0)


STIFFNESS_MODELS = ('constant', 'square_wave', 'tabulated', 'ltca')


@dataclass(frozen=True)
class ModelOptions:
    """Which effects the dynamic model includes, and how it is integrated."""

    internal_rate: float = 50000.0        # integration rate (Hz)
    stiffness_model: str = 'square_wave'  # constant (eq. 18) | square_wave | tabulated | ltca
    backlash: float = 0.0                 # total backlash along the line of action (m); 0: none
    transmission_error: Tuple[float, ...] = ()   # STE amplitude per mesh harmonic 1, 2, ... (m)
    n_modes: int = 20                      # FE body modes kept in the twin (-)

    def __post_init__(self):
        _check('model.internal_rate', self.internal_rate, 1000.0, 1e6)
        if self.stiffness_model not in STIFFNESS_MODELS:
            raise ConfigError(f'model.stiffness_model = {self.stiffness_model!r}: allowed'
                              f' {", ".join(STIFFNESS_MODELS)}')
        _check('model.backlash', self.backlash, 0.0, 1e-3)
        for i, a in enumerate(self.transmission_error):
            _check(f'model.transmission_error[{i}]', a, -1e-3, 1e-3)
        if not isinstance(self.n_modes, int) or isinstance(self.n_modes, bool):
            raise ConfigError(f'model.n_modes = {self.n_modes!r}: must be an integer')
        _check('model.n_modes', self.n_modes, 0, 200)


@dataclass(frozen=True)
class Rating:
    """Nominal operating point and the limits that input validation uses."""

    power: float = 7500.0               # nominal power P (W)
    speed: float = 800.0 * math.pi / 30.0   # nominal pinion speed n (rad/s)
    application_factor: float = 1.0     # K_A (-)
    max_torque_factor: float = 5.0      # reject torque beyond this multiple of nominal (-)
    max_speed_factor: float = 3.0       # reject speed beyond this multiple of nominal (-)
    required_life_cycles: float = 1e10  # design life in load cycles for the S-N curve (-)

    def __post_init__(self):
        _check('rating.power', self.power, 0.0, 1e8, low_open=True)
        _check('rating.speed', self.speed, 0.0, 1e5, low_open=True)
        _check('rating.application_factor', self.application_factor, 1.0, 5.0)
        _check('rating.max_torque_factor', self.max_torque_factor, 1.0, 100.0)
        _check('rating.max_speed_factor', self.max_speed_factor, 1.0, 100.0)
        _check('rating.required_life_cycles', self.required_life_cycles, 1e3, 1e13)

    @property
    def torque(self):
        """Nominal pinion torque T1 = P / omega (N m)."""
        return self.power / self.speed


@dataclass(frozen=True)
class GearSet:
    """A complete gear stage: the pair, its material, damping, model options and rating."""

    pinion: Gear
    wheel: Gear
    material: Material = field(default_factory=Material)
    damping: Damping = field(default_factory=Damping)
    model: ModelOptions = field(default_factory=ModelOptions)
    rating: Rating = field(default_factory=Rating)
    centre_distance: Optional[float] = None   # working centre distance a (m); None: from x1 + x2
    name: str = 'gear_set'

    def __post_init__(self):
        p, w = self.pinion, self.wheel
        if not math.isclose(p.module, w.module, rel_tol=1e-12):
            raise ConfigError(f'wheel.module = {w.module!r}: must equal pinion.module'
                              f' = {p.module!r} for a spur pair')
        if not math.isclose(p.pressure_angle, w.pressure_angle, rel_tol=1e-12):
            raise ConfigError(f'wheel.pressure_angle = {w.pressure_angle!r}: must equal'
                              f' pinion.pressure_angle = {p.pressure_angle!r}')
        if self.centre_distance is not None:
            a0 = 0.5 * p.module * (p.teeth + w.teeth)
            _check('centre_distance', self.centre_distance, 0.9 * a0, 1.1 * a0)
        # Contact ratio below 1 means the pair cannot transmit motion continuously.
        g = pair_geometry(self)
        if g.contact_ratio < 1.0:
            raise ConfigError(f'contact ratio = {g.contact_ratio:.4f} (from the teeth, shifts and'
                              ' centre distance): allowed range [1, inf)')
        _check_profile_modifications(self, g)
        for name, gear, gg in (('pinion', p, g.pinion), ('wheel', w, g.wheel)):
            thickness, rt = gg.tip_thickness, gg.tip_radius
            if thickness < 0.2 * gear.module:
                raise ConfigError(f'{name}.profile_shift = {gear.profile_shift!r}: pointed tooth'
                                  f' (tip thickness {thickness * 1e3:.3f} mm at tip radius'
                                  f' {rt * 1e3:.3f} mm < 0.2 m)')

    def with_model(self, **changes):
        """Return a copy with some model options changed."""
        return replace(self, model=replace(self.model, **changes))


def _check_profile_modifications(gearset, geom):
    """Check each gear's relief start against its active profile (needs the pair geometry)."""
    g_alpha = geom.path_of_contact
    for name, gear, gg in (('pinion', gearset.pinion, geom.pinion),
                           ('wheel', gearset.wheel, geom.wheel)):
        pm = gear.profile_modification
        # Active profile of this gear: from its start (SAP) to its tip, as diameters.
        roll_tip = math.sqrt(gg.tip_radius ** 2 - gg.base_radius ** 2)
        d_sap = 2.0 * math.hypot(gg.base_radius, roll_tip - g_alpha)
        d_tip = 2.0 * gg.tip_radius
        for kind in ('tip', 'root'):
            d = getattr(pm, f'{kind}_relief_diameter')
            n = getattr(pm, f'{kind}_relief_length')
            where = f'{name}.profile_modification.{kind}_relief'
            if d is not None and not d_sap < d < d_tip:
                raise ConfigError(f'{where}_diameter = {d!r}: allowed range ({d_sap:.6g},'
                                  f' {d_tip:.6g}) m (the active profile, SAP to tip diameter);'
                                  f' or give {kind}_relief_length instead')
            if n is not None and n > g_alpha:
                raise ConfigError(f'{where}_length = {n!r}: allowed range (0, {g_alpha:.6g}] m'
                                  ' (the path of contact g_alpha)')


# ---------------------------------------------------------------------------------------------
# YAML edge

def _build(cls, data, where):
    """Construct dataclass cls from a dict, rejecting unknown keys with their location."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f'{where}: expected a mapping, got {type(data).__name__}')
    data = dict(data)
    names = {f.name for f in fields(cls)}
    for key in list(data):
        if key.endswith('_deg') and key[:-4] in names:
            data[key[:-4]] = math.radians(float(data.pop(key)))
        elif key.endswith('_rpm') and key[:-4] in names:
            data[key[:-4]] = float(data.pop(key)) * math.pi / 30.0
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f'{where}: unknown key(s) {", ".join(unknown)};'
                          f' allowed: {", ".join(sorted(names))}')
    for f in fields(cls):
        # YAML 1.1 reads 2.1e9 (no exponent sign) as a string: accept it for float fields.
        if isinstance(data.get(f.name), str) and 'float' in str(f.type):
            try:
                data[f.name] = float(data[f.name])
            except ValueError:
                raise ConfigError(f'{where}.{f.name} = {data[f.name]!r}: must be a number'
                                  f'{_in_unit(_unit_of(f.name))}') from None
    from dataclasses import MISSING
    missing = [f.name for f in fields(cls) if f.name not in data
               and f.default is MISSING and f.default_factory is MISSING]
    if missing:
        name = missing[0]
        what, example = REQUIRED.get(name, (name, '...'))
        unit = _unit_of(name)
        raise ConfigError(f'{where}: missing {name} ({what}' + (
            f', unit {unit}' if unit and unit != '-' else '') + f'); add e.g. '
            f'"{name}: {example}" under {where}:')
    try:
        return cls(**data)
    except ConfigError as exc:
        raise ConfigError(_relabel(str(exc), cls, where)) from None


def _relabel(text, cls, where):
    """Name the YAML section in a dataclass's message: 'gear.x' of the wheel -> 'wheel.x'."""
    own = {Gear: 'gear', Web: 'web'}.get(cls)
    if own is None:
        return text
    if text.startswith(own + '.'):
        return where + text[len(own):]
    if own == 'gear' and text.startswith('web.'):
        return f'{where}.{text}'
    return text


def _build_micro(cls, data, where, gear_name):
    """Build a ProfileModification / Quality; errors are prefixed with the gear's name."""
    try:
        return _build(cls, data, where)
    except ConfigError as exc:
        text = str(exc)
        raise ConfigError(text if text.startswith(where) else f'{gear_name}.{text}') from None


def gearset_from_dict(data):
    """Build a GearSet from the plain mapping of a gear-set YAML file."""
    if not isinstance(data, dict):
        raise ConfigError('gear set: expected a mapping at the top level')
    data = dict(data)
    known = {'name', 'pinion', 'wheel', 'material', 'damping', 'model', 'rating',
             'centre_distance'}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f'gear set: unknown key(s) {", ".join(unknown)};'
                          f' allowed: {", ".join(sorted(known))}')
    gears = {}
    for key in ('pinion', 'wheel'):
        if key not in data:
            raise ConfigError(f'gear set: missing {key}')
        gd = dict(data[key] or {})
        web = gd.pop('web', None)
        if web is not None:
            gd['web'] = _build(Web, web, f'{key}.web')
        for name, cls in (('profile_modification', ProfileModification), ('quality', Quality)):
            if name in gd:
                gd[name] = _build_micro(cls, gd[name], f'{key}.{name}', key)
        gears[key] = _build(Gear, gd, key)
    model = dict(data.get('model') or {})
    if 'transmission_error' in model:
        model['transmission_error'] = tuple(float(a) for a in model['transmission_error'] or ())
    return GearSet(
        pinion=gears['pinion'], wheel=gears['wheel'],
        material=_build(Material, data.get('material'), 'material'),
        damping=_build(Damping, data.get('damping'), 'damping'),
        model=_build(ModelOptions, model, 'model'),
        rating=_build(Rating, data.get('rating'), 'rating'),
        centre_distance=data.get('centre_distance'),
        name=str(data.get('name', 'gear_set')))


def load_gearset(path):
    """Read and validate a gear-set YAML file (yaml.safe_load); errors name the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f'{path}: cannot read gear-set config ({exc.strerror})') from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f'{path}: not valid YAML: {yaml_error_text(exc)}') from None
    try:
        return gearset_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f'{path}: {exc}') from None
    except TypeError as exc:
        raise ConfigError(f'{path}: {exc}') from None


def yaml_error_text(exc):
    """Return 'line L, column C: problem (context)' of a YAML error (the caller names the file)."""
    mark = getattr(exc, 'problem_mark', None)
    where = f'line {mark.line + 1}, column {mark.column + 1}: ' if mark is not None else ''
    problem = getattr(exc, 'problem', None) or str(exc).splitlines()[0]
    context = getattr(exc, 'context', None)
    context_mark = getattr(exc, 'context_mark', None)
    if context and context_mark is not None:
        problem += f' ({context} at line {context_mark.line + 1})'
    elif context:
        problem += f' ({context})'
    return where + problem


def gearset_to_dict(gearset):
    """Return a plain JSON-able mapping of a GearSet in SI units (undone by gearset_from_dict)."""
    d = asdict(gearset)
    d['model']['transmission_error'] = list(d['model']['transmission_error'])
    return d


def config_hash(gearset):
    """Stable SHA-256 (hex, 16 chars) of everything that defines the gear set."""
    text = json.dumps(gearset_to_dict(gearset), sort_keys=True, separators=(',', ':'),
                      default=float)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
