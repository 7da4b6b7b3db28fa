"""
Mesh stiffness of a spur pair: ISO 6336-1 method B, stiffness curves over the mesh phase, STE.

ISO 6336-1:2006 (clause 9, method B) gives the single stiffness c' (maximum stiffness of one tooth
pair, per unit face width) and the mesh stiffness c_gamma_alpha (mean over the mesh cycle):

    q'   = C1 + C2/z_n1 + C3/z_n2 + C4 x1 + C5 x1/z_n1 + C6 x2 + C7 x2/z_n2 + C8 x1^2 + C9 x2^2
    c'th = 1 / q'                                         (N/(mm um))
    c'   = c'th C_M C_R C_B cos(beta) [(K_A F_t / b) / (100 N/mm)]^0.25   (last factor if < 1)
    c_gamma_alpha = c' (0.75 eps_alpha + 0.25)            (eps_alpha >= 1.2)

with C_M = 0.8, C_R = 1 + ln(b_s/b) / (5 exp(s_R / (5 m_n))) for a web (1 for a solid blank),
C_B = [1 + 0.5 (1.2 - h_fP/m_n)] [1 - 0.02 (20 deg - alpha_n)]. The standard's unit N/(mm um)
equals 1e9 N/m^2; this module returns SI (N/m per m of face width, and N/m totals).

Time-varying stiffness over the mesh phase phi in [0, 1) (see geometry.py for the convention):
the square wave has double contact for phi < eps_alpha - 1 and single contact for the rest. Its
single level is c' b (one pair near the pitch point carries the load) and its double level is
1.75 c' b: then the mean, (eps_alpha - 1) 1.75 c' + (2 - eps_alpha) c' = c'(0.75 eps_alpha
+ 0.25), equals ISO's c_gamma_alpha exactly for any eps_alpha, and the double/single ratio 1.75
(< 2, because the two pairs in double contact sit near tip and root where each is more
compliant) is in the range FE and measurements show for standard spur teeth.

The FE curve (``tabulated``) from the compliance an FE basis stores: ``compliance_curve`` shares
the load between the pairs in double contact by compatibility of deflection (both on the same
line of action) with a given contact compliance; ``loaded_mesh_stiffness_curve`` is its fixed
point with the load-dependent flank contact at a load, ``rated_mesh_stiffness_curve`` that at a
gear set's rated F_bn (what ``gear_twin_precompute`` stores). The rating is not an FE input, so a
basis serves every rating: ``basis_at_rated_load`` gives the basis with its curve and load shares
at the gear set's own load, recomputed from the stored compliance when the basis's
``design_load`` differs or is unknown.
"""

from dataclasses import dataclass, replace
import logging
import math

from gear_twin.model.geometry import pair_geometry
import numpy as np

# ISO 6336-1:2006, Table 8: coefficients of q' (mm um / N).
Q_COEFFICIENTS = (0.04723, 0.15551, 0.25791, -0.00635, -0.11654, -0.00193, -0.24188,
                  0.00529, 0.00182)
THEORETICAL_CORRECTION = 0.8        # C_M (-)
ISO_STIFFNESS_UNIT = 1e9            # 1 N/(mm um) in N/m^2
DOUBLE_TO_SINGLE = 1.75             # square-wave double/single level ratio (see module doc)
STAIRCASE_TOLERANCE = 5e-3          # staircase level within this fraction of the mean stiffness
DESIGN_LOAD_TOLERANCE = 1e-12       # a basis's curve is at the gear set's load within this (rel.)

_LOG = logging.getLogger(__name__)
_NOTED = set()                      # (source, stored load, load) already logged


@dataclass(frozen=True)
class IsoStiffness:
    """ISO 6336-1 method B stiffness of a pair, SI units, with its factors."""

    single_per_width: float     # c' (N/m per m of face width)
    mesh_per_width: float       # c_gamma_alpha (N/m per m of face width)
    single: float               # c' b (N/m)
    mesh: float                 # c_gamma_alpha b (N/m)
    theoretical_per_width: float   # c'_th = 1 / q' (N/m per m)
    q_prime: float              # q' (mm um / N, as tabulated in the standard)
    blank_factor: float         # C_R (-)
    rack_factor: float          # C_B (-)
    load_factor: float          # (K_A F_t / b / 100 N/mm)^0.25 if < 1, else 1 (-)
    face_width: float           # common face width b (m)
    contact_ratio: float        # eps_alpha (-)


def q_prime(z1, z2, x1=0.0, x2=0.0, helix_angle=0.0):
    """Return ISO 6336-1 q' (mm um/N) for teeth z1, z2 and profile shifts x1, x2."""
    c1, c2, c3, c4, c5, c6, c7, c8, c9 = Q_COEFFICIENTS
    cb3 = math.cos(helix_angle) ** 3
    zn1, zn2 = z1 / cb3, z2 / cb3
    return (c1 + c2 / zn1 + c3 / zn2 + c4 * x1 + c5 * x1 / zn1 + c6 * x2 + c7 * x2 / zn2
            + c8 * x1 ** 2 + c9 * x2 ** 2)


def blank_factor(gear, root_radius):
    """
    Return ISO 6336-1 C_R (-) of one gear blank.

    Solid blank: 1. Web of thickness b_s with rim thickness s_R = r_f - rim_radius:
    C_R = 1 + ln(b_s / b) / (5 exp(s_R / (5 m))), with b_s/b limited to [0.2, 1.2] and
    s_R/m to >= 1 as the standard prescribes.
    """
    if gear.web is None:
        return 1.0
    ratio = min(max(gear.web.thickness / gear.face_width, 0.2), 1.2)
    rim = max((root_radius - gear.web.rim_radius) / gear.module, 1.0)
    return 1.0 + math.log(ratio) / (5.0 * math.exp(rim / 5.0))


def rack_factor(gear):
    """Return ISO 6336-1 C_B (-) for the gear's basic rack (dedendum, pressure angle)."""
    alpha_deg = math.degrees(gear.pressure_angle)
    return (1.0 + 0.5 * (1.2 - gear.dedendum_coefficient)) * (1.0 - 0.02 * (20.0 - alpha_deg))


def iso_mesh_stiffness(gearset, geom=None, load_correction=True):
    """
    Return ISO 6336-1 method B single and mesh stiffness of the gear set (IsoStiffness, SI).

    The face width is the smaller of the two. With load_correction, c' is reduced by
    (K_A F_t / b / 100 N/mm)^0.25 when the rated specific load is below 100 N/mm, F_t being the
    nominal tangential force on the pinion's reference circle. For pairs the standard's mean
    rule is used: C_B and C_R are the means of pinion and wheel values.
    """
    geom = geom if geom is not None else pair_geometry(gearset)
    p, w = gearset.pinion, gearset.wheel
    q = q_prime(p.teeth, w.teeth, p.profile_shift, w.profile_shift)
    c_th = 1.0 / q * ISO_STIFFNESS_UNIT
    c_r = 0.5 * (blank_factor(p, geom.pinion.root_radius)
                 + blank_factor(w, geom.wheel.root_radius))
    c_b = 0.5 * (rack_factor(p) + rack_factor(w))
    b = min(p.face_width, w.face_width)
    load = 1.0
    if load_correction:
        rating = gearset.rating
        f_t = rating.torque / geom.pinion.pitch_radius
        specific = rating.application_factor * f_t / b        # N/m
        if specific < 1e5:                                    # 100 N/mm
            load = (specific / 1e5) ** 0.25
    single = c_th * THEORETICAL_CORRECTION * c_r * c_b * load   # cos(beta) = 1 (spur)
    eps = geom.contact_ratio
    mesh = single * (0.75 * eps + 0.25)
    return IsoStiffness(single_per_width=single, mesh_per_width=mesh, single=single * b,
                        mesh=mesh * b, theoretical_per_width=c_th, q_prime=q,
                        blank_factor=c_r, rack_factor=c_b, load_factor=load, face_width=b,
                        contact_ratio=eps)


def _frozen(a):
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class StiffnessCurve:
    """
    Mesh stiffness (N/m) over one mesh cycle, phase in [0, 1).

    kind 'step': piecewise constant, stiffness[j] holds from phase[j] to the next phase (phase[0]
    must be 0). kind 'linear': periodic linear interpolation between the samples.
    """

    phase: np.ndarray
    stiffness: np.ndarray
    kind: str = 'linear'

    def __post_init__(self):
        phase, k = _frozen(self.phase), _frozen(self.stiffness)
        object.__setattr__(self, 'phase', phase)
        object.__setattr__(self, 'stiffness', k)
        if self.kind not in ('step', 'linear'):
            raise ValueError(f'StiffnessCurve.kind = {self.kind!r}: allowed step, linear')
        if phase.ndim != 1 or phase.shape != k.shape or phase.size < 1:
            raise ValueError(f'StiffnessCurve.phase {phase.shape} and stiffness {k.shape}:'
                             ' must be equal-length 1-D arrays, at least 1 sample')
        if not (np.all(np.isfinite(phase)) and phase[0] >= 0.0 and phase[-1] < 1.0
                and np.all(np.diff(phase) > 0.0)):
            raise ValueError('StiffnessCurve.phase: must be strictly ascending in [0, 1)')
        if not np.all(np.isfinite(k)) or np.any(k <= 0.0):
            raise ValueError(f'StiffnessCurve.stiffness: must be finite and > 0 N/m'
                             f' (min {np.min(k):g})')
        if self.kind == 'step' and phase[0] != 0.0:
            raise ValueError(f'StiffnessCurve.phase[0] = {phase[0]!r}: a step curve starts at 0')

    def __call__(self, phase):
        """Return the stiffness (N/m) at mesh phase phase (any real, periodic with 1)."""
        ph = np.mod(np.asarray(phase, dtype=float), 1.0)
        if self.kind == 'step':
            return self.stiffness[np.searchsorted(self.phase, ph, side='right') - 1]
        xp = np.concatenate([self.phase, [self.phase[0] + 1.0]])
        fp = np.concatenate([self.stiffness, [self.stiffness[0]]])
        return np.interp(np.where(ph < self.phase[0], ph + 1.0, ph), xp, fp)

    @property
    def mean(self):
        """Mean stiffness over the mesh cycle (N/m), exact for the curve's interpolation."""
        if self.kind == 'step':
            widths = np.diff(np.concatenate([self.phase, [1.0]]))
            return float(np.sum(self.stiffness * widths))
        x = np.concatenate([self.phase, [self.phase[0] + 1.0]])
        y = np.concatenate([self.stiffness, [self.stiffness[0]]])
        return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))

    def staircase(self, tolerance=STAIRCASE_TOLERANCE):
        """
        Return (breakpoints, levels): a piecewise-constant form used by the dynamics.

        For a step curve these are its own samples. A linear curve is cut into cells chosen
        by its variation: each cell's level is the mean of the linear interpolant over the
        cell (so the staircase has exactly the curve's mean) and the interpolant stays within
        tolerance * mean of the level everywhere in the cell; cells end at phase 0 and where
        the curve varies, so flat stretches take one cell and steep ones many (cells are
        what the dynamics pay for: each breakpoint splits a time step).
        """
        if self.kind == 'step':
            return self.phase.copy(), self.stiffness.copy()
        if not tolerance > 0.0:
            raise ValueError(f'StiffnessCurve.staircase: tolerance = {tolerance!r} must be > 0')
        band = 2.0 * float(tolerance) * self.mean      # allowed level range of one cell
        x = np.unique(np.concatenate([[0.0], self.phase, [1.0]]))
        y = self(np.where(x >= 1.0, 0.0, x))
        # Sub-divide each linear interval so that one piece varies by at most the band.
        n_sub = np.maximum(np.ceil(np.abs(np.diff(y)) / band * (1.0 + 1e-12)), 1).astype(int)
        frac = np.concatenate([np.arange(n) / n for n in n_sub])
        seg = np.repeat(np.arange(n_sub.size), n_sub)
        xs = np.concatenate([x[seg] + frac * np.diff(x)[seg], [1.0]])
        ys = np.concatenate([y[seg] + frac * np.diff(y)[seg], [y[-1]]])
        area = 0.5 * (ys[1:] + ys[:-1]) * np.diff(xs)
        # Greedy merge of consecutive pieces while the cell stays within tolerance of its mean.
        cuts, start = [0], 0
        lo = hi = ys[0]
        acc = 0.0
        for j in range(area.size):
            lo2, hi2 = min(lo, ys[j + 1]), max(hi, ys[j + 1])
            mean = (acc + area[j]) / (xs[j + 1] - xs[start])
            if j > start and max(hi2 - mean, mean - lo2) > 0.5 * band:
                cuts.append(j)
                start, lo, hi, acc = j, min(ys[j], ys[j + 1]), max(ys[j], ys[j + 1]), area[j]
            else:
                lo, hi, acc = lo2, hi2, acc + area[j]
        cuts = np.array(cuts + [area.size])
        sums = np.add.reduceat(area, cuts[:-1])
        bp = xs[cuts[:-1]]
        return bp, sums / np.diff(xs[cuts])


def square_wave_curve(geom, iso):
    """
    Return the square-wave mesh stiffness (step StiffnessCurve) of a pair.

    Double contact (level 1.75 c' b) for phase < eps_alpha - 1, single contact (c' b) for the
    rest; the mean equals c_gamma_alpha b (see the module docstring).
    """
    eps = geom.contact_ratio
    if not 1.0 < eps < 2.0:
        raise ValueError(f'contact ratio = {eps:.4f}: the square wave needs 1 < eps_alpha < 2')
    return StiffnessCurve(phase=[0.0, eps - 1.0],
                          stiffness=[DOUBLE_TO_SINGLE * iso.single, iso.single], kind='step')


def constant_curve(stiffness):
    """Return a constant stiffness curve (N/m): the paper's c0."""
    return StiffnessCurve(phase=[0.0], stiffness=[stiffness], kind='step')


def tabulated_curve(phase, stiffness):
    """Return a periodic, linearly interpolated stiffness curve from samples (e.g. FE)."""
    return StiffnessCurve(phase=phase, stiffness=stiffness, kind='linear')


@dataclass(frozen=True, eq=False)
class TransmissionError:
    """
    Static transmission error e(phi) = sum_h a_h sin(2 pi h phi + psi_h) (m), h = 1, 2, ...

    Positive e means the unloaded flanks would overlap by e, so the mesh force is
    k_m(phi) (x - e(phi)) + c xdot.
    """

    amplitudes: np.ndarray          # a_h (m), harmonic h = index + 1
    phases: np.ndarray = None       # psi_h (rad); None: zeros

    def __post_init__(self):
        a = _frozen(np.atleast_1d(np.asarray(self.amplitudes, dtype=float)))
        ps = _frozen(np.zeros_like(a) if self.phases is None else self.phases)
        if a.ndim != 1 or ps.shape != a.shape:
            raise ValueError('TransmissionError.amplitudes/phases: equal-length 1-D arrays')
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(ps))):
            raise ValueError('TransmissionError.amplitudes: must be finite')
        object.__setattr__(self, 'amplitudes', a)
        object.__setattr__(self, 'phases', ps)

    def __call__(self, phase):
        """Return e (m) at mesh phase phase."""
        ph = np.asarray(phase, dtype=float)[..., None]
        h = np.arange(1, self.amplitudes.size + 1)
        return np.sum(self.amplitudes * np.sin(2.0 * np.pi * h * ph + self.phases), axis=-1)


def transmission_error(amplitudes):
    """Return the STE excitation from harmonic amplitudes (m), e.g. model.transmission_error."""
    return TransmissionError(amplitudes=np.asarray(amplitudes, dtype=float))


def mesh_stiffness_curve(gearset, geom=None, iso=None, basis=None):
    """
    Return the StiffnessCurve that the gear set's model.stiffness_model asks for.

    'constant': ISO c_gamma_alpha b; 'square_wave': square_wave_curve; 'tabulated': the basis's
    phase_grid / mesh_stiffness arrays (required); 'ltca': the loaded-tooth-contact tangent
    stiffness at the rated torque (tooth_contact.equivalent_curve; FE compliance with a basis,
    analytic without), the linear stand-in where one curve is needed (the pair model itself is
    tooth_contact.pair_table).
    """
    geom = geom if geom is not None else pair_geometry(gearset)
    iso = iso if iso is not None else iso_mesh_stiffness(gearset, geom)
    kind = gearset.model.stiffness_model
    if kind == 'constant':
        return constant_curve(iso.mesh)
    if kind == 'square_wave':
        return square_wave_curve(geom, iso)
    if kind == 'ltca':
        from gear_twin.model.tooth_contact import equivalent_curve
        return equivalent_curve(gearset, geom, basis)
    basis = basis_at_rated_load(gearset, basis, geom)
    phase = getattr(basis, 'phase_grid', None)
    k = getattr(basis, 'mesh_stiffness', None)
    if phase is None or k is None:
        raise ValueError("model.stiffness_model = 'tabulated': needs a basis with phase_grid and"
                         ' mesh_stiffness (run gear_twin_precompute), or choose square_wave')
    return tabulated_curve(phase, k)


# ---------------------------------------------------------------------------------------------
# The FE curve from a basis's compliance (the ``tabulated`` model)

@dataclass(frozen=True)
class MeshStiffnessCurve:
    """FE mesh stiffness over one mesh cycle."""

    phase: np.ndarray          # (P,) mesh phase in [0, 1)
    stiffness: np.ndarray      # (P,) N/m
    load_share: np.ndarray     # (P, 2) fraction carried by pair j = 0, 1

    @property
    def mean(self):
        """Mean mesh stiffness over the cycle (N/m)."""
        return float(np.mean(self.stiffness))


def compliance_curve(s_grid, compliance, cross, base_pitch, path_of_contact, hertz, n_phase=200):
    """
    Mesh stiffness and load sharing over one mesh cycle.

    s_grid (S,) m ascending over 0..g_alpha; compliance (S, 2) m/N: deflection along the line of
    action of gear g's tooth + body at s under a unit normal force at s; cross (S, 2) m/N: the
    deflection at s - p_b (the pair behind, on the neighbouring tooth) under the unit force at s
    (NaN or 0 where s - p_b < 0). hertz: contact compliance of one pair (m/N), a scalar or (S,).
    Pairs at s_j = (phi + j) p_b share the load so that both deflect equally:
    C F = delta 1, sum F = 1, k = 1^T C^-1 1.
    """
    s_grid = np.asarray(s_grid, dtype=float)
    phase = np.arange(n_phase) / n_phase
    comp = np.asarray(compliance, dtype=float).sum(axis=1) + hertz
    crs = np.nan_to_num(np.asarray(cross, dtype=float), nan=0.0).sum(axis=1)
    s0 = phase * base_pitch
    s1 = s0 + base_pitch
    c00 = np.interp(s0, s_grid, comp)
    k = 1.0 / c00
    share = np.zeros((n_phase, 2))
    share[:, 0] = 1.0
    two = s1 <= path_of_contact * (1.0 + 1e-12)
    c11 = np.interp(s1[two], s_grid, comp)
    c01 = np.interp(s1[two], s_grid, crs)        # deflection at s0 under the load at s1
    det = c00[two] * c11 - c01 ** 2
    f0 = (c11 - c01) / det
    f1 = (c00[two] - c01) / det
    k[two] = f0 + f1
    share[two, 0] = f0 / (f0 + f1)
    share[two, 1] = f1 / (f0 + f1)
    return MeshStiffnessCurve(phase=phase, stiffness=k, load_share=share)


def loaded_mesh_stiffness_curve(s_grid, compliance, cross, base_pitch, path_of_contact, contact,
                                load, n_phase=200, floor=None, tol=1e-12, max_iter=100):
    """
    Mesh stiffness curve at a load, with a load-dependent contact compliance (a fixed point).

    contact(s, F): secant contact compliance (m/N) of a pair at s under F (N), e.g.
    ``gear_twin.model.tooth_contact.LineContact.compliance``; load: the normal force (N). Each
    grid position gets the contact compliance at the load it carries in ``compliance_curve``
    (load x share of its pair: pair 0 below one base pitch, pair 1 above), floored at
    ``floor`` x load (default ``tooth_contact.CONTACT_LOAD_FLOOR``) as the LTCA's pair table
    does; iterated until the shares move by <= tol. The same FE compliance and contact as the
    LTCA (``tooth_contact.ltca``) on the theoretical path, without extended contact or relief:
    the ``tabulated`` stiffness model's curve.
    """
    if floor is None:
        from gear_twin.model.tooth_contact import CONTACT_LOAD_FLOOR
        floor = CONTACT_LOAD_FLOOR
    s_grid = np.asarray(s_grid, dtype=float)
    if not (np.isfinite(load) and load > 0.0):
        raise ValueError(f'loaded_mesh_stiffness_curve: load = {load!r} N, must be > 0')
    first = s_grid < base_pitch
    share = np.ones(s_grid.size)
    for _ in range(max_iter):
        c = contact(s_grid, load * np.maximum(share, floor))
        curve = compliance_curve(s_grid, compliance, cross, base_pitch, path_of_contact, c,
                                 n_phase=n_phase)
        new = np.where(first,
                       np.interp(s_grid / base_pitch, curve.phase, curve.load_share[:, 0]),
                       np.interp(s_grid / base_pitch - 1.0, curve.phase, curve.load_share[:, 1]))
        if np.max(np.abs(new - share)) <= tol:
            return curve
        share = new
    raise RuntimeError(f'loaded_mesh_stiffness_curve: load shares not converged to {tol:g} in '
                       f'{max_iter} iterations')


def rated_mesh_stiffness_curve(gearset, geom, s_grid, compliance, cross, n_phase=200):
    """
    Return (the FE curve at the gear set's rated load, that normal force F_bn (N)).

    ``loaded_mesh_stiffness_curve`` with the LTCA's flank contact (``tooth_contact.LineContact``,
    plane strain), so the ``tabulated`` stiffness model and ``ltca`` share one FE compliance and
    one contact law: the curve ``gear_twin_precompute`` stores, and the one
    ``basis_at_rated_load`` recomputes for another rating.
    """
    from gear_twin.model.tooth_contact import LineContact, rated_normal_force
    load = float(rated_normal_force(gearset, geom))
    curve = loaded_mesh_stiffness_curve(s_grid, compliance, cross, geom.base_pitch,
                                        geom.path_of_contact,
                                        LineContact.of(gearset, geom).compliance, load,
                                        n_phase=n_phase)
    return curve, load


def basis_at_rated_load(gearset, basis, geom=None, source=None, note=''):
    """
    Return basis with its FE curve (phase_grid, mesh_stiffness, load_share) at gearset's load.

    A basis records the normal force its curve was computed at (``design_load``, N; NaN:
    unknown, e.g. a file written before the field). When that is the gear set's rated F_bn
    (within DESIGN_LOAD_TOLERANCE) the basis itself is returned; otherwise a copy with the curve
    recomputed from its stored compliance and cross compliance (``rated_mesh_stiffness_curve``,
    the precompute's function on the precompute's data: the same numbers to rounding) and
    design_load = F_bn, logged once per (source, loads) as a warning naming both loads. An
    object without a ``design_load`` attribute (a hand-made curve table) and None are returned
    as given. source names the basis in the log (default its config_hash); note is appended.
    """
    stored = getattr(basis, 'design_load', None)
    if basis is None or stored is None:
        return basis
    from gear_twin.model.tooth_contact import rated_normal_force
    geom = geom if geom is not None else pair_geometry(gearset)
    stored = float(stored)
    load = float(rated_normal_force(gearset, geom))
    if math.isclose(stored, load, rel_tol=DESIGN_LOAD_TOLERANCE, abs_tol=0.0):
        return basis
    curve, load = rated_mesh_stiffness_curve(gearset, geom, basis.s_grid, basis.compliance,
                                             basis.cross_compliance,
                                             n_phase=np.asarray(basis.phase_grid).size)
    name = source or f'FE basis {getattr(basis, "config_hash", "?")}'
    key = (name, repr(stored), repr(load))
    if key not in _NOTED:
        _NOTED.add(key)
        was = (f'its curve is at {stored:.6g} N' if math.isfinite(stored) else
               'it does not record the load of its curve (no design_load)')
        _LOG.warning(f'{name}: {was}; the tabulated mesh stiffness and load shares are'
                     f" recomputed from its compliance at the gear set's rated normal force"
                     f' F_bn = {load:.6g} N (mean {curve.mean:.6g} N/m){note}')
    return replace(basis, phase_grid=curve.phase, mesh_stiffness=curve.stiffness,
                   load_share=curve.load_share, design_load=load)
