"""
Two-mass dynamics of a spur mesh (paper eqs. 13-20), exact piecewise-analytic stepping.

Time-varying stiffness, backlash, STE and modal body oscillators, in one compiled kernel.

Model. The paper's eq. 18 in x1 = r_b1 theta1, x2 = r_b2 theta2,

    m_r1 x1'' + c (x1' - x2') + k (x1 - x2) =  F_n(t)
    m_r2 x2'' - c (x1' - x2') - k (x1 - x2) = -F_n(t),    F_n = T1 / r_b1,

(paper: c0 = mesh stiffness k here, paper's k = mesh damping c here) separates exactly into the
centre of mass m_r1 x1 + m_r2 x2, which has no net force (the double root lambda = 0 of eq. 20),
and the mesh deflection x = x1 - x2:

    m_e x'' + F_mesh = F_n(t),   m_e = m_r1 m_r2 / (m_r1 + m_r2),
    F_mesh = k_m(phi) (x - e(phi) - d) + c x'   in contact, 0 when separated,

with d = 0 on the drive flank and d = -b on the back flank (dead zone of total backlash b > 0;
b = 0 means permanent contact, the paper's linear model). The code integrates x, the rigid
motion being the speed input: the mesh phase obeys dphi/dt = z1 omega1 / (2 pi).
N modal body oscillators are driven one-way by the mesh force:
q_i'' + 2 zeta_i w_i q_i' + w_i^2 q_i = P_i(phi) F_mesh(t).

Inputs and holds. Samples arrive on the internal grid (sample k at t_state + (k + 1) dt).
Torque is first-order hold (linear between consecutive samples, the previous one kept in the
state); speed likewise, so the phase advances by the trapezoid dt (f_k-1 + f_k) / 2 per step and
runs linearly in time inside a step (exact for constant speed).

Stepping. Within one step the mesh equation is linear with constant coefficients between two
kinds of switching instants: stiffness breakpoints of the (piecewise-constant) stiffness curve,
whose times follow from the phase, and contact changes, located as roots of the gap function by
a safeguarded Newton iteration on the closed-form solution. Between them the solution is exact:
closed-form matrix exponential of the 2x2 system plus exact particular solutions for the linear
force ramp and each STE harmonic. The modal oscillators (complex first-order form
eta' = lambda eta + u) are propagated with the exact exponential of each mode and an exponential
quadrature for the force: u is interpolated by a degree-4 polynomial on 5 Gauss-Lobatto nodes of
each piece and integrated exactly against e^{lambda (h - s)} (phi-functions), so the modal error
is that of the force interpolation only (measured in bench/dynamics.py). Pieces are split at
every switching instant, so the interpolated force is smooth on each piece. A 'linear' modal
participation (ModalSet.interpolation) is not smooth at its nodes: there the quadrature uses
the line of the interval holding the piece start and adds, for every node crossed inside the
piece, the slope change kappa times int e^{lambda (h - s)} (s - s_k) F(s) ds in closed form
(Taylor series of the exponential with precomputed (lambda dt)^d / d!, or the exact upward
recurrence for |lambda (h - s_k)| > 2), so steps and steep sections of P cost one such term per
node and no accuracy (measured against solve_ivp cut at the nodes: 1e-9).
Everything runs in one numba kernel per block; there is no per-sample Python. A step with no
stiffness breakpoint, STE or 'linear' participation node inside it (most steps) takes a
full-step path: its mesh part in straight-line code (the state at the nodes from the tabulated
e^{A s}, the event scan), then only the general loop's modal section, with the precomputed
full-step weights; a gap that leaves its bounds at a node, or may graze one between nodes,
leaves the step to the general loop, which locates the event. The two give the same result to
rounding (test_dynamics); with the path the kernel takes 0.89-0.96x the time with 20 modes,
0.77-0.86x mesh only (bench/dynamics.py, README).

Approximations (everything else is exact to rounding): a tabulated ('linear') stiffness curve is
integrated as its adaptive staircase (StiffnessCurve.staircase: cell means, level within
STAIRCASE_TOLERANCE = 0.5 % of the mean stiffness; force error ~3x that, measured in
test_dynamics); the modal force is interpolated
(degree 4 per piece, ~1e-8 relative at 20 modes up to 9 kHz, measured); a contact change is
detected when the gap changes sign between consecutive Lobatto nodes (dt/4 apart), so a
separation shorter than that which opens and closes between two nodes is missed; the STE phase
runs at the step's mean mesh frequency (exact for constant speed).
"""

from dataclasses import dataclass
import math

from gear_twin.model.geometry import pair_geometry
from gear_twin.model.jit_options import FASTMATH, NoAliasCompiler
from gear_twin.model.mesh_stiffness import (iso_mesh_stiffness, mesh_stiffness_curve,
                                            StiffnessCurve, transmission_error, TransmissionError)
from gear_twin.model.pair_kernel import (_modal_piece_upward, HCAP_OMEGA, hermite_extremum,
                                         KINK_BINS, kink_integral_closed, KINK_TAYLOR_LIMIT,
                                         modal_taylor_update, NT_MAX, pair_kernel,
                                         PIECE_TAYLOR_TERMS, TQ_BINS)
from gear_twin.model.pairs import PairTable
from gear_twin.model.params import ConfigError
import numba
import numpy as np

# Gauss-Lobatto nodes on [0, 1] (5 points): the modal force is a degree-4 polynomial per piece.
LOBATTO_HALF_GAP = math.sqrt(21.0) / 14.0
LOBATTO = np.array([0.0, 0.5 - LOBATTO_HALF_GAP, 0.5, 0.5 + LOBATTO_HALF_GAP, 1.0])
NN = 5                        # number of nodes, a compile-time constant of the kernel
GRAZE = 1e-9                  # m: gap extrema this close to a bound are checked exactly
TINY = 1e-200                 # transients below this are flushed to zero (no subnormals)
LOW_LOAD_FRACTION = 0.01      # |F_s| below this fraction of the rated force: K reported as 1


def _lagrange_phi_coefficients(nodes):
    """Return C[j, m] = a_jm m! with l_j(xi) = sum_m a_jm xi^m the Lagrange basis on nodes."""
    n = nodes.size
    vander = np.vander(nodes, n, increasing=True)
    a = np.linalg.inv(vander).T
    return a * np.array([math.factorial(m) for m in range(n)])


PHI_COEFFICIENTS = _lagrange_phi_coefficients(LOBATTO)
# Monomial coefficients of the node interpolant: g = MONOMIAL @ values, p(x) = sum_b g_b x^b.
MONOMIAL = np.linalg.inv(np.vander(LOBATTO, LOBATTO.size, increasing=True))
INV_FACTORIAL = np.array([1.0 / math.factorial(j) for j in range(LOBATTO.size + 2)])
RECIPROCAL = np.array([0.0] + [1.0 / k for k in range(1, 70)])   # 1/k (a kernel constant)


@dataclass(frozen=True, eq=False)
class ModalSet:
    """
    Modal body oscillators driven by the mesh force.

    frequencies_hz (N,) undamped natural frequencies (Hz); damping_ratio (N,) in [0, 1);
    phase (P,) ascending mesh phases in [0, 1); participation (N, P): modal force of mode i per
    newton of total mesh force at each phase (mass-normalised modes, 1/sqrt(kg)).
    interpolation between the phases, periodic:

    - 'linear': piecewise linear. The dynamics integrate it exactly at every node (the slope
      change at each node crossed inside a step is added in closed form), so steep sections
      and steps (two samples a tiny phase apart) are fine and the interpolant never leaves the
      range of the samples. Use this for FE participation (load-share steps at the pair
      entry and exit).
    - 'spline': periodic cubic spline (C2), for smooth participation only: near a steep change
      it overshoots by about (grid step) / (width of the change) times the change (an 8 %
      step over 2e-9 of phase on a 64-point grid gave P 1e5 times too large, measured).
    """

    frequencies_hz: np.ndarray
    damping_ratio: np.ndarray
    phase: np.ndarray
    participation: np.ndarray
    interpolation: str = 'spline'

    def __post_init__(self):
        if self.interpolation not in ('spline', 'linear'):
            raise ValueError(f'ModalSet.interpolation = {self.interpolation!r}: allowed spline,'
                             ' linear')
        f = np.array(self.frequencies_hz, dtype=float).reshape(-1)
        z = np.array(self.damping_ratio, dtype=float).reshape(-1)
        ph = np.array(self.phase, dtype=float).reshape(-1)
        p = np.array(self.participation, dtype=float)
        if z.size == 1 and f.size > 1:
            z = np.full(f.size, z[0])
        if not (np.all(np.isfinite(f)) and np.all(f > 0.0)):
            raise ValueError('ModalSet.frequencies_hz: must be finite and > 0 Hz')
        if z.shape != f.shape or not (np.all(z >= 0.0) and np.all(z < 1.0)):
            raise ValueError(f'ModalSet.damping_ratio: {z.size} values in [0, 1) needed,'
                             f' one per mode ({f.size})')
        if ph.size < 1 or not (np.all(np.isfinite(ph)) and ph[0] >= 0.0 and ph[-1] < 1.0
                               and np.all(np.diff(ph) > 0.0)):
            raise ValueError('ModalSet.phase: must be strictly ascending in [0, 1)')
        if p.shape != (f.size, ph.size) or not np.all(np.isfinite(p)):
            raise ValueError(f'ModalSet.participation: shape {p.shape}, must be finite with shape'
                             f' (modes, phases) = ({f.size}, {ph.size})')
        for name, arr in (('frequencies_hz', f), ('damping_ratio', z), ('phase', ph),
                          ('participation', p)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_modes(self):
        """Return the number of modes N."""
        return self.frequencies_hz.size

    def interpolant(self):
        """
        Return the periodic interpolant P(phase) -> (..., N) of the samples.

        It carries `knots` (P + 1,) (the phases and phase[0] + 1) and `coefficients`
        (4, P, N): on [knots[j], knots[j + 1]] P = ((c0 d + c1) d + c2) d + c3, d = phase -
        knots[j] (c0 = c1 = 0 for 'linear').
        """
        x = np.concatenate([self.phase, [self.phase[0] + 1.0]])
        y = np.concatenate([self.participation, self.participation[:, :1]], axis=1).T
        if self.phase.size == 1 or self.interpolation == 'linear':
            coef = np.zeros((4, x.size - 1, self.n_modes))
            coef[2] = np.diff(y, axis=0) / np.diff(x)[:, None]
            coef[3] = y[:-1]

            def evaluate(ph):
                ph = np.mod(np.asarray(ph, dtype=float), 1.0)
                return np.stack([np.interp(ph, x[:-1], y[:-1, i], period=1.0)
                                 for i in range(self.n_modes)], axis=-1)
        else:
            from scipy.interpolate import CubicSpline

            cs = CubicSpline(x, y, bc_type='periodic', axis=0)
            coef = cs.c

            def evaluate(ph):
                ph = np.mod(np.asarray(ph, dtype=float), 1.0)
                return cs(np.where(ph < x[0], ph + 1.0, ph))
        evaluate.coefficients = coef
        evaluate.knots = x
        return evaluate

    def spline(self):
        """Return the interpolant (alias of `interpolant`, whatever the interpolation)."""
        return self.interpolant()

    def __call__(self, phase):
        """Return the participation (..., N) at mesh phase phase."""
        return self.interpolant()(phase)

    def simplified(self, tolerance=1e-4):
        """
        Return a 'linear' ModalSet with the nodes that linear interpolation does not need.

        A node is dropped when the chord between the kept neighbours stays within
        tolerance * max|P_i| of every mode's samples in between (greedy, in phase order), so
        the result differs from the linear interpolant of the samples by at most that; each
        node is a kink the dynamics integrate, so fewer nodes cost less.
        """
        ph, p = self.phase, self.participation
        if ph.size < 3:
            return ModalSet(self.frequencies_hz, self.damping_ratio, ph, p, 'linear')
        scale = tolerance * np.maximum(np.max(np.abs(p), axis=1), 1e-300)[:, None]
        keep, anchor = [0], 0
        for j in range(2, ph.size + 1):
            # Chord from the anchor to node j (j = ph.size: node 0 one period on).
            xe = ph[j] if j < ph.size else ph[0] + 1.0
            ye = p[:, j] if j < ph.size else p[:, 0]
            mid = slice(anchor + 1, j)
            w = (ph[mid] - ph[anchor]) / (xe - ph[anchor])
            chord = p[:, anchor, None] + (ye - p[:, anchor])[:, None] * w[None, :]
            if np.any(np.abs(chord - p[:, mid]) > scale):
                anchor = j - 1
                keep.append(anchor)
        keep = np.array(keep)
        return ModalSet(self.frequencies_hz, self.damping_ratio, ph[keep], p[:, keep], 'linear')

    def truncated(self, n):
        """Return the first n modes."""
        return ModalSet(self.frequencies_hz[:n], self.damping_ratio[:n], self.phase,
                        self.participation[:n], self.interpolation)


@dataclass(frozen=True, eq=False)
class PairKinks:
    """
    Slope changes of the per-pair modal participation inside table cells (SI, per unit phase).

    With them the participation of pair slot j is piecewise linear in phase with kinks inside
    a cell, not only at its ends (the FE basis is linear in the contact position s between its
    nodes, and a slot's s crosses nodes inside the stiffness table's cells), so the table keeps
    its cells. slot (K,) int: the pair slot; phase (K,) in (0, 1): where its participation
    changes slope, strictly inside a cell of the table (a kink on a cell boundary needs no
    entry); slope_change (K, N): the change of dP_i / dphi there (modal force per newton per
    unit phase). Sorted by slot, then phase, no phase twice for a slot. In a cell [a, b) of
    width w the participation of pair j at u = phi - a is the line through its start and end
    values p_s, p_e (MeshModel.pair_participation) plus the hats of its kinks u_k in the cell:

        P(u) = p_s + (p_e - p_s) u / w + sum_k kappa_k (max(0, u - u_k) - (w - u_k) u / w).
    """

    slot: np.ndarray                # (K,) int64
    phase: np.ndarray               # (K,) in (0, 1)
    slope_change: np.ndarray        # (K, N) per unit phase

    def __post_init__(self):
        slot = np.array(self.slot).reshape(-1)
        ph = np.array(self.phase, dtype=float).reshape(-1)
        kap = np.array(self.slope_change, dtype=float)
        if slot.size and (not np.all(np.isfinite(slot.astype(float)))
                          or np.any(slot != np.round(slot)) or np.any(slot < 0)):
            raise ConfigError(f'PairKinks.slot = {slot[:6].tolist()}: must be integers >= 0'
                              ' (pair slots of the table)')
        slot = slot.astype(np.int64)
        if ph.shape != slot.shape or not np.all(np.isfinite(ph)) or np.any(ph <= 0.0) \
                or np.any(ph >= 1.0):
            raise ConfigError(f'PairKinks.phase: shape {ph.shape}, must be finite in (0, 1),'
                              f' one per slot entry ({slot.size})')
        if kap.ndim != 2 or kap.shape[0] != slot.size or not np.all(np.isfinite(kap)):
            raise ConfigError(f'PairKinks.slope_change: shape {kap.shape}, must be finite with'
                              f' shape (kinks, modes) = ({slot.size}, N)')
        if slot.size > 1:
            order_ok = (np.diff(slot) > 0) | ((np.diff(slot) == 0) & (np.diff(ph) > 0.0))
            if not np.all(order_ok):
                k = int(np.argmin(order_ok))
                raise ConfigError(f'PairKinks: entries {k} and {k + 1} (slot {slot[k]},'
                                  f' {slot[k + 1]}; phase {ph[k]!r}, {ph[k + 1]!r}) out of'
                                  ' order: sort by slot, then phase, and merge repeated'
                                  ' phases (sum their slope changes)')
        for name, arr in (('slot', slot), ('phase', ph), ('slope_change', kap)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_kinks(self):
        """Return K, the number of kinks."""
        return self.slot.size


@dataclass(frozen=True, eq=False)
class MeshModel:
    """The mesh model that `advance` integrates (SI units)."""

    reduced_mass_pinion: float          # m_r1 = J1 / r_b1^2 (kg)
    reduced_mass_wheel: float           # m_r2 = J2 / r_b2^2 (kg)
    stiffness: StiffnessCurve           # k_m(phi) (N/m); its mean is the paper's c0
    mesh_damping: float                 # c, the paper's k (N s/m)
    base_radius_pinion: float           # r_b1 (m)
    pinion_teeth: int                   # z1 (-)
    internal_rate: float = 50000.0      # integration and output rate (Hz)
    backlash: float = 0.0               # total backlash b along the line of action (m); 0: none
    transmission_error: TransmissionError = None   # STE e(phi) (m); None: no excitation
    modal: ModalSet = None              # body modes driven by the mesh force; None: none
    rated_force: float = 1.0            # rated static mesh force T1n / r_b1 (N)
    pairs: PairTable = None             # pair model F = sum k_j max(0, delta - r_j); None: k_m
    pair_participation: np.ndarray = None   # (J, P, 2, N) modal force per N of pair j's force
    pair_kinks: PairKinks = None    # slope changes of pair_participation inside cells; None: none

    def __post_init__(self):
        def check(name, value, low, high=math.inf, low_open=True):
            ok = math.isfinite(value) and (value > low if low_open else value >= low) \
                and value <= high
            if not ok:
                br = '(' if low_open else '['
                raise ConfigError(f'MeshModel.{name} = {value!r}: allowed range {br}{low:g},'
                                  f' {high:g}]')
        check('reduced_mass_pinion', self.reduced_mass_pinion, 0.0)
        check('reduced_mass_wheel', self.reduced_mass_wheel, 0.0)
        check('mesh_damping', self.mesh_damping, 0.0, low_open=False)
        check('base_radius_pinion', self.base_radius_pinion, 0.0)
        check('pinion_teeth', self.pinion_teeth, 0.0)
        check('internal_rate', self.internal_rate, 0.0)
        check('backlash', self.backlash, 0.0, low_open=False)
        check('rated_force', self.rated_force, 0.0)
        if not isinstance(self.stiffness, StiffnessCurve):
            raise ConfigError('MeshModel.stiffness: must be a StiffnessCurve')
        if self.transmission_error is not None \
                and not isinstance(self.transmission_error, TransmissionError):
            raise ConfigError('MeshModel.transmission_error: must be a TransmissionError')
        if self.modal is not None and not isinstance(self.modal, ModalSet):
            raise ConfigError('MeshModel.modal: must be a ModalSet or None')
        if self.pairs is not None:
            _check_pairs(self)
        object.__setattr__(self, '_tables', _build_tables(self))
        if self.pairs is not None:
            self._tables.update(_build_pair_tables(self))

    @property
    def dt(self):
        """Return the internal time step (s)."""
        return 1.0 / self.internal_rate

    @property
    def equivalent_mass(self):
        """m_e = m_r1 m_r2 / (m_r1 + m_r2) (kg)."""
        m1, m2 = self.reduced_mass_pinion, self.reduced_mass_wheel
        return m1 * m2 / (m1 + m2)

    @property
    def mean_stiffness(self):
        """Return the paper's c0, the mean mesh stiffness over the mesh cycle (N/m)."""
        return self.stiffness.mean

    @property
    def natural_frequency_hz(self):
        """Undamped mesh natural frequency sqrt(c0 / m_e) / (2 pi) (Hz)."""
        return math.sqrt(self.mean_stiffness / self.equivalent_mass) / (2.0 * math.pi)

    @property
    def damping_ratio(self):
        """Mesh damping ratio c / (2 sqrt(c0 m_e)) (-)."""
        return self.mesh_damping / (2.0 * math.sqrt(self.mean_stiffness * self.equivalent_mass))

    @property
    def n_modes(self):
        """Return the number of modal oscillators."""
        return 0 if self.modal is None else self.modal.n_modes


def build_model(gearset, basis=None, modal=None, geom=None):
    """
    Build the MeshModel of a GearSet.

    Stiffness from gearset.model.stiffness_model ('tabulated' takes the basis's phase_grid and
    mesh_stiffness); damping from the coefficient if given, else from the ratio of the mean
    stiffness: c = 2 zeta sqrt(c0 m_e); STE from model.transmission_error; modal oscillators
    from the ModalSet `modal` (truncated to model.n_modes).
    """
    geom = geom if geom is not None else pair_geometry(gearset)
    iso = iso_mesh_stiffness(gearset, geom)
    curve = mesh_stiffness_curve(gearset, geom, iso, basis)
    m1, m2 = geom.pinion.reduced_mass, geom.wheel.reduced_mass
    m_e = m1 * m2 / (m1 + m2)
    d = gearset.damping
    if d.mesh_damping_coefficient is not None:
        c = float(d.mesh_damping_coefficient)
    else:
        c = 2.0 * d.mesh_damping_ratio * math.sqrt(curve.mean * m_e)
    opts = gearset.model
    ste = transmission_error(opts.transmission_error) if opts.transmission_error else None
    if modal is not None and modal.n_modes > opts.n_modes:
        modal = modal.truncated(opts.n_modes)
    if modal is not None and modal.n_modes == 0:
        modal = None
    pairs = participation = kinks = None
    if opts.stiffness_model == 'ltca':
        from gear_twin.model.tooth_contact import pair_table

        pairs = pair_table(gearset, geom, iso, basis)
        if modal is not None and basis is not None:
            pairs, participation, kinks = pair_participation_from_basis(pairs, basis,
                                                                        modal.n_modes)
    return MeshModel(reduced_mass_pinion=float(m1), reduced_mass_wheel=float(m2),
                     stiffness=curve, mesh_damping=c,
                     base_radius_pinion=geom.pinion.base_radius,
                     pinion_teeth=gearset.pinion.teeth, internal_rate=opts.internal_rate,
                     backlash=opts.backlash, transmission_error=ste, modal=modal,
                     rated_force=gearset.rating.torque / geom.pinion.base_radius,
                     pairs=pairs, pair_participation=participation, pair_kinks=kinks)


def _simplified_nodes(x, y, tolerance):
    """Return the indices of the nodes of y (N, S) over x that linear interpolation needs."""
    scale = tolerance * np.maximum(np.max(np.abs(y), axis=1), 1e-300)[:, None]
    keep, anchor = [0], 0
    for j in range(2, x.size):
        w = (x[anchor + 1:j] - x[anchor]) / (x[j] - x[anchor])
        chord = y[:, anchor, None] + (y[:, j] - y[:, anchor])[:, None] * w[None, :]
        if np.any(np.abs(chord - y[:, anchor + 1:j]) > scale):
            anchor = j - 1
            keep.append(anchor)
    keep.append(x.size - 1)
    return np.unique(keep)


def pair_participation_from_basis(table, basis, n_modes, tolerance=1e-4):
    """
    Return (table, participation (J, P, 2, N), kinks): each pair's modal force per newton.

    Mode i of a unit normal force on pair j at its contact position s_j (the basis's
    participation of pinion and wheel tooth, summed, at s_j clipped to the basis's s range:
    the approach and recess zones take the end values). The basis is linear in s between its
    nodes; of those, the nodes that linear interpolation needs (within tolerance x max|P_i|)
    are kept, and P is the piecewise-linear function through them (constant beyond the ends).
    participation holds its values at each cell's start and end; where a slot's position
    (linear in phase inside a cell) crosses a kept node inside a cell, P changes slope there:
    a PairKinks entry (phase, slope change per unit phase), which the pair kernel integrates
    exactly. The table is returned unchanged (its cells are the stiffness table's: the kinks
    cost no extra pieces). Kinks are listed only in cells where the slot can touch.
    """
    s_grid = np.asarray(basis.s_grid, dtype=float)
    tot = np.asarray(basis.participation, dtype=float).sum(axis=2)[:n_modes]      # (N, S)
    keep = _simplified_nodes(s_grid, tot, tolerance)
    s_keep = s_grid[keep]
    vals = tot[:, keep]                                                # (N, S')
    sc = np.clip(table.position, s_grid[0], s_grid[-1])                # (J, P, 2)
    part = np.stack([np.interp(sc, s_keep, vals[i]) for i in range(vals.shape[0])], axis=-1)
    # Slope change of P(s) at every kept node (dP/ds = 0 beyond the ends: np.interp holds them).
    slope = np.diff(vals, axis=1) / np.diff(s_keep)[None, :]
    zero = np.zeros((vals.shape[0], 1))
    change = np.diff(np.concatenate([zero, slope, zero], axis=1), axis=1)      # (N, S')
    able = np.any(np.isfinite(table.separation[..., 0]), axis=0)               # (J, P)
    start, end = table.phase, table.cell_end
    slots, phases, kappas = [], [], []
    for j in range(table.n_slots):
        found = {}
        for c in np.flatnonzero(able[j]):
            s0, s1 = table.position[j, c]
            width = end[c] - start[c]
            for k in np.flatnonzero((min(s0, s1) < s_keep) & (s_keep < max(s0, s1))):
                ph = start[c] + (s_keep[k] - s0) / (s1 - s0) * width
                if start[c] < ph < end[c]:
                    # d/dphi = d/ds |ds/dphi|: the side past the node is the far side of s_k.
                    kap = change[:, k] * abs(s1 - s0) / width
                    found[ph] = found[ph] + kap if ph in found else kap
        for ph in sorted(found):
            slots.append(j)
            phases.append(ph)
            kappas.append(found[ph])
    kinks = PairKinks(slot=np.array(slots, dtype=np.int64), phase=np.array(phases),
                      slope_change=np.array(kappas).reshape(len(slots), vals.shape[0]))
    return table, part, kinks


# ---------------------------------------------------------------------------------------------
# The paper's eq. 18 / 20

def paper_matrices(model):
    """Return M, C, K (2x2) of eq. 18 with c0 = the mean mesh stiffness, C from mesh_damping."""
    one = np.array([[1.0, -1.0], [-1.0, 1.0]])
    mass = np.diag([model.reduced_mass_pinion, model.reduced_mass_wheel])
    return mass, model.mesh_damping * one, model.mean_stiffness * one


def characteristic_polynomial(model):
    """
    Return the coefficients (highest power first) of eq. 20's determinant in lambda.

    det [[m1 l^2 + c l + c0, -c0 - c l], [-c l - c0, m2 l^2 + c l + c0]], expanded numerically
    from its entries by polynomial products.
    """
    mass, damp, stiff = paper_matrices(model)
    entry = [[np.array([mass[i, j], damp[i, j], stiff[i, j]]) for j in range(2)]
             for i in range(2)]
    return np.polysub(np.polymul(entry[0][0], entry[1][1]), np.polymul(entry[0][1], entry[1][0]))


def characteristic_roots(model):
    """Return eq. 20's four roots in closed form: 0, 0 and (-c +- sqrt(c^2 - 4 m_e c0))/(2 m_e)."""
    m_e, c, c0 = model.equivalent_mass, model.mesh_damping, model.mean_stiffness
    disc = np.sqrt(complex(c * c - 4.0 * m_e * c0))
    return np.array([0.0, 0.0, (-c + disc) / (2.0 * m_e), (-c - disc) / (2.0 * m_e)])


def characteristic_roots_numeric(model):
    """Return eq. 20's roots found numerically (np.roots of the determinant polynomial)."""
    return np.roots(characteristic_polynomial(model)).astype(complex)


def static_deflection(model, torque, phase=None):
    """Return the static mesh deflection F / k (m) at the mean stiffness c0 or at k_m(phase)."""
    k = model.mean_stiffness if phase is None else model.stiffness(phase)
    return torque / model.base_radius_pinion / k


# ---------------------------------------------------------------------------------------------
# State and block API

def _state_slot(index, doc, kind=float):
    """Return a property stored in DynamicsState._st[index] (kind int, float or optional)."""
    if kind is int:
        def get(self):
            return int(self._st[index])
    elif kind is None:
        def get(self):
            v = float(self._st[index])
            return None if math.isnan(v) else v
    else:
        def get(self):
            return float(self._st[index])

    def put(self, value):
        self._st[index] = math.nan if value is None else value
    return property(get, put, doc=doc)


class DynamicsState:
    """
    Mutable state of the mesh model between blocks.

    time (s), mesh_phase in [0, 1), deflection x (m) and rate (m/s), contact regime (1 drive,
    0 separated, -1 back flank), the modal oscillators in complex first-order form
    eta = q' - conj(lambda) q (q, q' available as modal_q, modal_qd), and the last input samples
    (first-order hold; None before the first block).

    Storage: the scalars live in one float array in the kernel's layout and eta in two real
    arrays, updated in place by the compiled kernel (no packing per block); the attributes
    are properties over them. modal_eta returns a new complex array on every read: assign it
    to change the state.
    """

    time = _state_slot(0, 'Time of the last sample (s).')
    mesh_phase = _state_slot(1, 'Mesh phase in [0, 1) at time.')
    deflection = _state_slot(2, 'Mesh deflection x (m).')
    deflection_rate = _state_slot(3, 'Mesh deflection rate (m/s).')
    last_torque = _state_slot(4, 'Last torque sample (N m), None before the first.', None)
    last_speed = _state_slot(5, 'Last speed sample (rad/s), None before the first.', None)
    contact = _state_slot(6, 'Contact regime: 1 drive flank, 0 separated, -1 back flank.', int)
    mesh_cycle = _state_slot(7, 'Mesh cycles (phase wraps) since reset (pair model).', int)

    def __init__(self, model):
        self._model = model
        # time, phase, x, x', last torque (NaN: none), last speed (NaN: none), contact.
        self._st = np.zeros(8)
        n_slots = 0 if model.pairs is None else model.pairs.n_slots
        self._act = np.zeros(n_slots, dtype=np.int8)    # pair states: 1 drive, 0, -1 back
        self._er = np.zeros(model.n_modes)       # eta.real
        self._ei = np.zeros(model.n_modes)       # eta.imag
        self.reset()

    @property
    def modal_eta(self):
        """Return the modal state eta (N,) complex (a new array)."""
        return self._er + 1j * self._ei

    @modal_eta.setter
    def modal_eta(self, eta):
        eta = np.asarray(eta, dtype=complex).reshape(-1)
        if eta.shape != self._er.shape:
            raise ValueError(f'DynamicsState.modal_eta: shape {eta.shape}, expected'
                             f' {self._er.shape}')
        self._er[:] = eta.real
        self._ei[:] = eta.imag

    def reset(self, torque=None, phase=0.0, speed=None, time=0.0):
        """
        Reset to rest at time `time` and mesh phase `phase`.

        With a torque (N m), start from the static equilibrium under that torque (deflection
        F / k_m(phase), modes at their static response), so no start-up transient rings;
        without, from zero deflection. speed (rad/s) sets the held speed sample.
        """
        m = self._model
        self.time = float(time)
        self.mesh_phase = float(np.mod(phase, 1.0))
        self.deflection = 0.0
        self.deflection_rate = 0.0
        self.contact = 1
        self._er[:] = 0.0
        self._ei[:] = 0.0
        self.last_torque = None
        self.last_speed = None if speed is None else float(speed)
        self.mesh_cycle = 0
        self._act[:] = 0
        if m.pairs is not None:
            self.contact = 0
            if torque is not None:
                self._reset_pairs(float(torque))
            return
        if torque is not None:
            force = float(torque) / m.base_radius_pinion
            k = float(m.stiffness(self.mesh_phase))
            e = 0.0 if m.transmission_error is None else float(
                m.transmission_error(self.mesh_phase))
            self.deflection = force / k + e
            self.last_torque = float(torque)
            if m.modal is not None:
                t = m._tables
                p = m.modal(self.mesh_phase)
                q = p * force / t['omega'] ** 2
                self.modal_eta = -np.conj(t['lam']) * q

    def _reset_pairs(self, torque):
        """Set the static equilibrium of the pair model: F(delta, phi) = T / r_b1, exactly."""
        m = self._model
        table, phase = m.pairs, self.mesh_phase
        force = torque / m.base_radius_pinion
        e = 0.0 if m.transmission_error is None else float(m.transmission_error(phase))
        self.last_torque = torque
        if force == 0.0:
            self.deflection = e
            return
        # Drive flank for a positive force; the mirrored back flank (delta + b < 0) otherwise.
        d = table.static_deflection(abs(force), phase)
        delta = d if force > 0.0 else -m.backlash - d
        self.deflection = delta + e
        r = table.separation_at(phase)
        k = table.stiffness_at(phase)
        d = d - table.series_compliance * abs(force)        # pair deflection delta_p
        touch = np.isfinite(r) & (k > 0.0) & (d - r > 0.0)
        self._act[:] = np.where(touch, 1 if force > 0.0 else -1, 0)
        self.contact = 1 if force > 0.0 else -1
        if m.modal is not None:
            t = m._tables
            fj = np.where(touch, k * (d - np.where(touch, r, 0.0)), 0.0) * np.sign(force)
            p = pair_participation_at(m, phase)                      # (J, N)
            q = (fj @ p) / t['omega'] ** 2
            self.modal_eta = -np.conj(t['lam']) * q

    @property
    def pair_states(self):
        """Return the state of each pair slot (J,) int8: 1 drive, 0 open, -1 back flank."""
        return self._act.copy()

    @property
    def modal_q(self):
        """Modal coordinates q (N,)."""
        t = self._model._tables
        return self._ei / t['omega_d'] if self._model.modal is not None else np.zeros(0)

    @property
    def modal_qd(self):
        """Modal velocities q' (N,)."""
        if self._model.modal is None:
            return np.zeros(0)
        t = self._model._tables
        return self._er + t['lam'].real * self.modal_q


@dataclass(frozen=True, eq=False)
class DynamicsBlock:
    """Results of one `advance` block, one entry per input sample (SI units)."""

    t: np.ndarray
    mesh_phase: np.ndarray
    mesh_frequency: np.ndarray      # z1 omega1 / (2 pi) (Hz)
    deflection: np.ndarray          # x (m)
    deflection_rate: np.ndarray     # x' (m/s)
    force_dynamic: np.ndarray       # F_d (N)
    force_static: np.ndarray        # F_s = T1 / r_b1 (N)
    dynamic_factor: np.ndarray      # F_d / F_s; 1.0 where low_load
    contact: np.ndarray             # int8: 1 drive flank, 0 separated, -1 back flank
    modal_q: np.ndarray             # (n, N) modal coordinates
    low_load: np.ndarray            # bool: |F_s| < 1 % of rated, dynamic_factor set to 1.0
    stiffness: np.ndarray           # k_m at the sample's phase (N/m); pair model: sum of
    #                                 the touching pairs' k_j (dF/d delta)
    pair_force: np.ndarray = None   # pair model: (n, J) force of each pair slot (N)
    mesh_cycle: np.ndarray = None   # pair model: (n,) mesh cycle of the sample (int64)


def advance(model, state, torque, speed):
    """
    Advance the state over a block of input samples on the internal grid.

    torque: pinion torque T1 (N m) and speed: pinion speed omega1 (rad/s, >= 0), equal-length
    1-D arrays; sample k is at state.time + (k + 1) dt. Returns a DynamicsBlock; the state moves
    to the last sample, so many small blocks give the same result as one big block.
    """
    torque = np.ascontiguousarray(torque, dtype=float).reshape(-1)
    speed = np.ascontiguousarray(speed, dtype=float).reshape(-1)
    if torque.shape != speed.shape:
        raise ValueError(f'advance: torque {torque.shape} and speed {speed.shape} must have the'
                         ' same length')
    if not (np.all(np.isfinite(torque)) and np.all(np.isfinite(speed))):
        raise ValueError('advance: torque and speed must be finite')
    if np.any(speed < 0.0):
        raise ValueError(f'advance: speed = {speed.min():g} rad/s: allowed range [0, inf)'
                         ' (the mesh phase runs forward)')
    if model.pairs is not None:
        return _advance_pairs(model, state, torque, speed)
    # Output arrays only for the kernel that fills them: an unused (n, N) block is a fresh
    # allocation whose pages the next one faults in again (~100 ns a step with 20 modes).
    n = torque.size
    out = np.empty((7, n))
    contact = np.empty(n, dtype=np.int8)
    modal_q = np.empty((n, model.n_modes))
    if n == 0:
        return _block(model, out, contact, modal_q, torque)
    if state.last_torque is None:
        state.last_torque = float(torque[0])
    if state.last_speed is None:
        state.last_speed = float(speed[0])
    _kernel(*kernel_args(model, state, torque, speed, out, contact, modal_q))
    return _block(model, out, contact, modal_q, torque)


#: Positions of torque and speed in kernel_args (set per call).
TORQUE_ARG, SPEED_ARG = 27, 28


def kernel_args(model, state, torque, speed, out, contact, modal_q, full_steps=True):
    """
    Return the single-stiffness kernel's argument list (the state's own arrays, fresh scratch).

    The kernel updates the state's arrays in place (time, phase, x, x', last samples, contact;
    eta real and imaginary parts). Every array is its own allocation: the kernel is compiled
    with its array arguments marked noalias (jit_options.NoAliasCompiler). full_steps False
    sends every step through the kernel's general loop (the full-step path off, for tests);
    the last argument counts the steps the full-step path took (int64 (1,), added to).
    """
    t = model._tables
    nm = model.n_modes
    nn, nh = t['nodes'].size, t['ste_a'].size
    nt = t['T_re'].shape
    args = [model.dt, model.equivalent_mass, model.mesh_damping, model.backlash,
            t['bp'], t['levels'], t['E'], t['ste_a'], t['ste_psi'],
            1.0 / model.base_radius_pinion, model.pinion_teeth / (2.0 * math.pi),
            t['lam_re'], t['lam_im'], t['inv_omega_d'], t['p_phase'], t['p_inv'], t['p_values'],
            t['W_re'], t['W_im'], t['Edt_re'], t['Edt_im'], t['nodes'], t['C'], t['ifact'],
            state._st, state._er, state._ei, torque, speed, out, contact, modal_q,
            t['p_linear'], t['T_re'], t['T_im'], t['G'],
            np.empty(nt), np.empty(nt), np.empty(nn),                  # tz_re, tz_im, gco
            np.empty(nt[0]), np.empty(nt[0] + nn), t['R'],            # wd, ypw, rcoef
            np.empty(nn), np.empty(nn), np.empty(nn), np.empty(nn),   # xs, vs, fd, svals
            np.empty(nh), np.empty(nh), np.empty(nh),                 # xh_re, xh_im, omh
            np.empty((nn, nm)), np.empty((nn, nm)),                   # uu, bm
            np.empty((nn + 1, nm)), np.empty((nn + 1, nm)),           # pr, pi
            np.empty(nm), np.empty(nm), np.empty((nn, 4)),            # zr, zi, epc
            bool(full_steps), np.zeros(1, dtype=np.int64)]            # full-step path, count
    assert args[TORQUE_ARG] is torque and args[SPEED_ARG] is speed
    return args


#: Positions of torque and speed in pair_kernel_args (set per call).
PAIR_TORQUE_ARG, PAIR_SPEED_ARG = 34, 35


def pair_kernel_args(model, state, torque, speed, out, pair_out, contact, modal_q):
    """
    Return the pair kernel's argument list (the state's own arrays, fresh scratch).

    Every array is its own allocation: the kernel is compiled with its array arguments marked
    noalias (jit_options.NoAliasCompiler).
    """
    t = model._tables
    nm, nj = model.n_modes, model.pairs.n_slots
    nn = LOBATTO.size
    args = [model.dt, model.equivalent_mass, model.mesh_damping, model.backlash,
            model.pairs.series_compliance, 1.0 / model.base_radius_pinion,
            model.pinion_teeth / (2.0 * math.pi), t['hcap'], t['cph'], t['k0t'], t['kst'],
            t['kqt'], t['r0t'], t['rst'], t['rqt'], t['okt'], t['ste_a'], t['ste_psi'],
            t['lam_re'], t['lam_im'], t['inv_omega_d'], t['p0t'], t['pst'], t['W_re'], t['W_im'],
            t['Edt_re'], t['Edt_im'], t['nodes'], t['C'], t['ifact'], state._st, state._act,
            state._er, state._ei, torque, speed, out, pair_out, contact, modal_q,
            np.empty(nn), np.empty(nn), np.empty(nn),                  # xs, vs, svals
            *(np.empty(nj) for _ in range(8)),          # ra rb rc ka kb kq kend rend
            np.empty(3), np.empty(5), np.empty(NT_MAX), np.empty(NT_MAX),   # kp rp ta es
            np.empty((nn, nm)), np.empty((nn, nm)), np.empty((nn + 1, nm)),
            np.empty((nn + 1, nm)), np.empty(nm), np.empty(nm),
            t['tq_re'], t['tq_im'], t['tq_n'], np.zeros((nj + 1, nn)), np.zeros((nj, 2, nn)),
            np.zeros((2, nn)), np.zeros((nj, 2), dtype=np.int8),
            # participation segments and kinks (_pair_segments), the kink integral's tables
            t['segst'], t['kwt'], t['kapt'], t['G'], t['tk2'], t['R'], t['tk_n'],
            np.zeros(nj, dtype=np.int64), np.empty(nn), np.empty(t['tk2'].shape[0]),
            np.empty(2 * nm)]
    assert args[PAIR_TORQUE_ARG] is torque and args[PAIR_SPEED_ARG] is speed
    return args


def _advance_pairs(model, state, torque, speed):
    n = torque.size
    nm = model.n_modes
    nj = model.pairs.n_slots
    out = np.empty((8, n))
    pair_out = np.empty((n, nj))
    contact = np.empty(n, dtype=np.int8)
    modal_q = np.empty((n, nm))
    if n:
        if state.last_torque is None:
            state.last_torque = float(torque[0])
        if state.last_speed is None:
            state.last_speed = float(speed[0])
        pair_kernel(*pair_kernel_args(model, state, torque, speed, out, pair_out, contact,
                                      modal_q))
    block = _block(model, out[:7], contact, modal_q, torque)
    return DynamicsBlock(**{**block.__dict__, 'pair_force': pair_out,
                            'mesh_cycle': out[7].astype(np.int64)})


def _block(model, out, contact, modal_q, torque):
    force_static = torque / model.base_radius_pinion
    low = np.abs(force_static) < LOW_LOAD_FRACTION * model.rated_force
    factor = np.where(low, 1.0, out[5] / np.where(low, 1.0, force_static))
    return DynamicsBlock(t=out[0], mesh_phase=out[1], mesh_frequency=out[2], deflection=out[3],
                         deflection_rate=out[4], force_dynamic=out[5], force_static=force_static,
                         dynamic_factor=factor, contact=contact, modal_q=modal_q, low_load=low,
                         stiffness=out[6])


# ---------------------------------------------------------------------------------------------
# Precomputed tables

def _phi_functions(z, n):
    """Return phi_0..phi_n(z): Taylor + downward recurrence for |z| <= 1, else upward."""
    out = np.empty(n + 1, dtype=complex)
    if abs(z) <= 1.0:
        term = total = INV_FACTORIAL[n] + 0j
        for j in range(1, 60):
            term = term * z / (n + j)
            total += term
        out[n] = total
        for j in range(n - 1, -1, -1):
            out[j] = z * out[j + 1] + INV_FACTORIAL[j]
    else:
        out[0] = np.exp(z)
        for j in range(n):
            out[j + 1] = (out[j] - INV_FACTORIAL[j]) / z
    return out


def _kink_series_terms(z, n_max):
    """
    Return n, the term count of the kink integral's Taylor series in z (at most n_max).

    Terms z^d / d! / ((d + 1) (d + 2)) until the next is below 1e-17 e^z: the rows T[0..n]
    of _build_tables and the per-bin counts tk_n of _build_pair_tables.
    """
    n_t, term = 1, 1.0
    while term / ((n_t + 1.0) * (n_t + 2.0)) > 1e-17 * math.exp(z) and n_t < n_max:
        term *= z / n_t
        n_t += 1
    return n_t


def _build_tables(model):
    bp, levels = model.stiffness.staircase()
    m_e, c, dt = model.equivalent_mass, model.mesh_damping, model.dt
    nodes = LOBATTO.copy()
    table = np.empty((levels.size, nodes.size, 4))
    for i, k in enumerate(levels):
        for j, xi in enumerate(nodes):
            table[i, j] = _k_expm.py_func(float(k), c, m_e, float(xi * dt))
    ste = model.transmission_error
    ste_a = np.zeros(0) if ste is None else ste.amplitudes.copy()
    ste_psi = np.zeros(0) if ste is None else ste.phases.copy()
    tables = {'bp': np.ascontiguousarray(bp), 'levels': np.ascontiguousarray(levels),
              'E': table, 'ste_a': ste_a, 'ste_psi': ste_psi, 'nodes': nodes,
              'C': PHI_COEFFICIENTS.copy(), 'ifact': INV_FACTORIAL.copy(),
              'G': MONOMIAL.copy()}
    ms = model.modal
    if ms is None:
        tables.update(lam=np.zeros(0, complex), omega=np.zeros(0), omega_d=np.zeros(0),
                      inv_omega_d=np.zeros(0),
                      p_phase=np.array([0.0, 1.0]), p_values=np.zeros((1, 4, 0)), p_inv=1.0,
                      W=np.zeros((nodes.size, 0), complex), Edt=np.zeros(0, complex),
                      p_linear=False, T=np.zeros((1, 0), complex), R=np.ones(1 + nodes.size))
        return _split_complex(tables)
    omega = 2.0 * np.pi * ms.frequencies_hz
    zeta = ms.damping_ratio
    omega_d = omega * np.sqrt(1.0 - zeta ** 2)
    lam = -zeta * omega + 1j * omega_d
    n = nodes.size
    weights = np.empty((n, lam.size), complex)
    for i, la in enumerate(lam):
        weights[:, i] = dt * PHI_COEFFICIENTS @ _phi_functions(complex(la * dt), n)[1:]
    p_phase = np.concatenate([ms.phase, [ms.phase[0] + 1.0]])
    p_values = np.ascontiguousarray(np.transpose(ms.interpolant().coefficients, (1, 0, 2)))
    steps = np.diff(p_phase)
    p_inv = 1.0 / steps[0] if np.allclose(steps, steps[0], rtol=1e-12, atol=0.0) else 0.0
    # Linear participation: the slope change at a node crossed inside a piece is integrated
    # in closed form with the Taylor series of e^{lambda h y}; T[d] = (lambda dt)^d / d!.
    p_linear = ms.interpolation == 'linear' and ms.phase.size > 1
    zmax = min(float(np.max(np.abs(lam))) * dt, KINK_TAYLOR_LIMIT)
    n_t = _kink_series_terms(zmax, 200)
    z = lam * dt
    powers = np.empty((n_t + 1, lam.size), complex)
    powers[0] = 1.0
    for d in range(1, n_t + 1):
        powers[d] = powers[d - 1] * z / d
    tables.update(lam=lam, omega=omega, omega_d=omega_d, inv_omega_d=1.0 / omega_d,
                  p_phase=p_phase, p_values=p_values,
                  p_inv=p_inv, W=weights, Edt=np.exp(lam * dt), p_linear=p_linear, T=powers,
                  R=1.0 / ((np.arange(n_t + 1 + n) + 1.0) * (np.arange(n_t + 1 + n) + 2.0)))
    return _split_complex(tables)


def _check_pairs(model):
    table = model.pairs
    if not isinstance(table, PairTable):
        raise ConfigError('MeshModel.pairs: must be a PairTable or None')
    if table.pinion_teeth != model.pinion_teeth:
        raise ConfigError(f'MeshModel.pairs.pinion_teeth = {table.pinion_teeth}: must equal'
                          f' pinion_teeth = {model.pinion_teeth}')
    r = table.separation[np.isfinite(table.separation)]
    if r.size and r.min() < -0.5 * model.backlash:
        raise ConfigError(f'MeshModel.pairs.separation: min {r.min():.4g} m below -backlash/2'
                          f' = {-0.5 * model.backlash:.4g} m (a pair would touch both flanks);'
                          ' give separations relative to the nominal flank position or raise'
                          ' model.backlash')
    pp = model.pair_participation
    if pp is not None:
        shape = (table.n_slots, table.n_cells, 2, model.n_modes)
        pp = np.asarray(pp, dtype=float)
        if model.modal is None or pp.shape != shape or not np.all(np.isfinite(pp)):
            raise ConfigError(f'MeshModel.pair_participation: shape {pp.shape}, must be finite'
                              f' (slots, cells, 2, modes) = {shape} with a ModalSet')
    kinks = model.pair_kinks
    if kinks is not None:
        if not isinstance(kinks, PairKinks):
            raise ConfigError('MeshModel.pair_kinks: must be a PairKinks or None')
        if pp is None:
            raise ConfigError('MeshModel.pair_kinks: given without pair_participation (the'
                              ' kinks correct its per-cell lines); give both or neither')
        if kinks.slope_change.shape[1] != model.n_modes:
            raise ConfigError(f'MeshModel.pair_kinks.slope_change: {kinks.slope_change.shape[1]}'
                              f" modes, must equal the model's {model.n_modes}")
        if kinks.n_kinks and kinks.slot.max() >= table.n_slots:
            raise ConfigError(f'MeshModel.pair_kinks.slot: max {kinks.slot.max()}, allowed'
                              f" range [0, {table.n_slots - 1}] (the table's slots)")
        on = np.isin(kinks.phase, table.phase)
        if np.any(on):
            raise ConfigError(f'MeshModel.pair_kinks.phase = {kinks.phase[on][0]!r}: on a cell'
                              ' boundary of the table; a kink there needs no entry (each'
                              " cell's participation runs through its start and end values)")


def _build_pair_tables(model):
    """Kernel arrays of the pair model: cells, per-pair k, r and slope, participation."""
    table = model.pairs
    cph = np.concatenate([table.phase, [1.0]])
    width = np.diff(cph)
    ok = np.isfinite(table.separation[..., 0])
    r0, slope, curv = table.separation_coefficients()
    k0, k1, k2 = table.stiffness_coefficients()
    # The stiffest touching set (every pair that can touch at its largest k in the cell)
    # bounds omega over a piece: the series' pieces are capped at HCAP_OMEGA / omega_max.
    k_max = float(np.max(np.sum(np.where(ok, table.stiffness.max(axis=-1), 0.0), axis=1)))
    m, c_d = model.equivalent_mass, model.mesh_damping
    omega_max = math.sqrt(k_max / m + (0.5 * c_d / m) ** 2)
    nm = model.n_modes
    segs = _pair_segments(model, width)
    # Taylor coefficients of phi_5(lambda h) in h / dt (pieces shorter than a step):
    # tq[q] = (lambda dt)^q / (q + 5)!, as many as the kernel's term count can ask for.
    lam = model._tables['lam_re'] + 1j * model._tables['lam_im']
    tq = np.empty((PIECE_TAYLOR_TERMS, nm), complex)
    tq[0] = INV_FACTORIAL[LOBATTO.size]
    for q in range(1, PIECE_TAYLOR_TERMS):
        tq[q] = tq[q - 1] * lam * model.dt / (LOBATTO.size + q)
    # Terms for h / dt up to the end of each bin: until the remainder bound (the next term
    # relative to the first, at |lambda| max) is 1e-17.
    zstep = (float(np.max(np.abs(lam))) if nm else 0.0) * model.dt / TQ_BINS
    tq_n = np.empty(TQ_BINS, dtype=np.int64)
    for b in range(TQ_BINS):
        n_terms, bound = 1, 1.0
        while bound > 1e-17 and n_terms < PIECE_TAYLOR_TERMS:
            bound *= zstep * (b + 1) / (LOBATTO.size + n_terms)
            n_terms += 1
        tq_n[b] = n_terms
    # Terms of the kink integral's series (dynamics' T rows) by bins of |lambda|_max h Y up
    # to zcap = min(|lambda|_max dt, KINK_TAYLOR_LIMIT), for the upper end of each bin: the
    # criterion of _build_tables' T (the next term below 1e-17 e^z).
    n_rows = model._tables['T_re'].shape[0]
    zcap = min((float(np.max(np.abs(lam))) if nm else 0.0) * model.dt, KINK_TAYLOR_LIMIT)
    tk_n = np.empty(KINK_BINS, dtype=np.int64)
    for b in range(KINK_BINS):
        tk_n[b] = min(_kink_series_terms(zcap * (b + 1) / KINK_BINS, n_rows - 1) + 1, n_rows)
    tk2 = np.concatenate([model._tables['T_re'], model._tables['T_im']], axis=1)
    c = np.ascontiguousarray
    return {'cph': c(cph), 'k0t': c(k0), 'kst': c(k1), 'kqt': c(k2), 'r0t': c(r0),
            'rst': c(slope), 'rqt': c(curv), 'hcap': HCAP_OMEGA / omega_max,
            'okt': c(ok), 'tq_re': c(tq.real), 'tq_im': c(tq.imag), 'tq_n': tq_n, 'tk_n': tk_n,
            'tk2': c(tk2),
            **{k: c(v) for k, v in segs.items()}}


def _pair_segments(model, width):
    """
    Kernel form of the per-pair participation: one line per segment between kinks.

    Slot j's cell c holds the segments segst[j, c] .. segst[j, c + 1] - 1; segment g's line
    is p0t[j, g] + pst[j, g] u (u the phase since the cell start), valid up to kwt[j, g]
    (inf: the cell end), where the slope changes by kapt[j, g] (the kink the kernel adds
    exactly when a piece crosses it). Without kinks: one segment per cell.
    """
    table = model.pairs
    nj, n_p, nm = table.n_slots, table.n_cells, model.n_modes
    per = [[[] for _ in range(n_p)] for _ in range(nj)]
    kinks = pair_kinks(model) if nm else None
    if kinks is not None:
        cell = np.searchsorted(table.phase, kinks.phase, side='right') - 1
        for k in range(kinks.n_kinks):
            per[kinks.slot[k]][cell[k]].append((kinks.phase[k] - table.phase[cell[k]],
                                                kinks.slope_change[k]))
    n_seg = n_p + max([sum(len(c) for c in row) for row in per] + [0])
    p0 = np.zeros((nj, n_seg, nm))
    ps = np.zeros((nj, n_seg, nm))
    kap = np.zeros((nj, n_seg, nm))
    kw = np.full((nj, n_seg), np.inf)
    segst = np.zeros((nj, n_p + 1), dtype=np.int64)
    pp = _pair_participation_table(model) if nm else np.zeros((nj, n_p, 2, 0))
    for j in range(nj):
        g = 0
        for c in range(n_p):
            segst[j, c] = g
            w = width[c]
            a = pp[j, c, 0]
            sl = (pp[j, c, 1] - a) / w
            for u, kp in per[j][c]:
                sl = sl - kp * ((w - u) / w)
            for u, kp in per[j][c]:
                p0[j, g], ps[j, g], kw[j, g], kap[j, g] = a, sl, u, kp
                g += 1
                a = a - kp * u
                sl = sl + kp
            p0[j, g], ps[j, g] = a, sl
            g += 1
        segst[j, n_p] = g
    return {'p0t': p0, 'pst': ps, 'kwt': kw, 'kapt': kap, 'segst': segst}


def pair_kinks(model):
    """
    Return the PairKinks of a pair model's participation (None: linear in every cell).

    The model's own (pair_participation with pair_kinks), or, without a per-pair
    participation, those of a 'linear' ModalSet: its nodes inside the table's cells, for every
    slot that can touch there (its P(phase) is then integrated exactly, as by the
    single-stiffness kernel). A 'spline' ModalSet is taken linear in each cell.
    """
    table, ms = model.pairs, model.modal
    if model.pair_participation is not None:
        return model.pair_kinks
    if ms is None or ms.interpolation != 'linear' or ms.phase.size < 2:
        return None
    knots = np.concatenate([ms.phase, [ms.phase[0] + 1.0]])
    y = np.concatenate([ms.participation, ms.participation[:, :1]], axis=1)
    slope = np.diff(y, axis=1) / np.diff(knots)[None, :]                  # (N, P_m)
    change = slope - np.roll(slope, 1, axis=1)                             # at node m
    inside = ~np.isin(ms.phase, table.phase)
    cell = np.searchsorted(table.phase, ms.phase, side='right') - 1
    able = np.any(np.isfinite(table.separation[..., 0]), axis=0)           # (J, P)
    slots, phases, kappas = [], [], []
    for j in range(table.n_slots):
        for m in np.flatnonzero(inside & able[j, cell]):
            slots.append(j)
            phases.append(ms.phase[m])
            kappas.append(change[:, m])
    return PairKinks(slot=np.array(slots, dtype=np.int64), phase=np.array(phases),
                     slope_change=np.array(kappas).reshape(len(slots), ms.n_modes))


def _pair_participation_table(model):
    """(J, P, 2, N): the given per-pair participation, or the ModalSet's P(phase) per pair."""
    if model.pair_participation is not None:
        return np.asarray(model.pair_participation, dtype=float)
    table = model.pairs
    ends = np.stack([table.phase, table.cell_end], axis=-1)          # (P, 2)
    p = model.modal(ends)                                            # (P, 2, N), periodic
    return np.broadcast_to(p[None], (table.n_slots,) + p.shape).copy()


def pair_participation_at(model, phase):
    """
    Return the modal participation (J, N) of each pair slot at mesh phase.

    The line through the cell's start and end values plus the hats of the kinks inside it
    (PairKinks: piecewise linear in phase).
    """
    table = model.pairs
    frac = float(np.mod(phase, 1.0))
    cell = int(np.searchsorted(table.phase, frac, side='right') - 1)
    return participation_in_cell(table, _pair_participation_table(model), pair_kinks(model),
                                 cell, frac - table.phase[cell])


def participation_in_cell(table, pp, kinks, cell, u):
    """
    P (J, N) of every slot at phase u past the start of `cell`: line plus kink hats.

    pp (J, P, 2, N) the values at the cells' starts and ends, kinks a PairKinks or None (the
    formula of PairKinks); for pair_participation_at and the solve_ivp reference.
    """
    width = table.cell_end[cell] - table.phase[cell]
    p = pp[:, cell, 0] + (pp[:, cell, 1] - pp[:, cell, 0]) * (u / width)
    if kinks is not None:
        for k in np.flatnonzero((kinks.phase > table.phase[cell])
                                & (kinks.phase < table.cell_end[cell])):
            uk = kinks.phase[k] - table.phase[cell]
            p[kinks.slot[k]] += kinks.slope_change[k] * (max(0.0, u - uk)
                                                         - (width - uk) * u / width)
    return p


def with_pairs(model, table, participation=None, kinks=None):
    """
    Return the MeshModel integrating the PairTable `table` (same masses, damping, modes).

    The stiffness curve becomes the table's total (every pair that can touch, cycle 0) for the
    mean stiffness and natural frequency; the dynamics use the pairs. participation: (J, P, 2, N)
    modal force of mode i per newton on pair j at each cell's start and end, kinks (PairKinks or
    None) its slope changes inside cells; None: the model's ModalSet P(phase) for every pair
    (the modal force is then P(phase) times the mesh force; a 'linear' set exactly, with its
    nodes inside cells as kinks, see pair_kinks).
    """
    from dataclasses import replace

    total = table.total_stiffness()[0]
    curve = StiffnessCurve(phase=table.phase, stiffness=np.maximum(total, 1e-300), kind='step')
    return replace(model, stiffness=curve, pairs=table, pair_participation=participation,
                   pair_kinks=kinks)


def _split_complex(tables):
    for key in ('lam', 'W', 'Edt', 'T'):
        tables[key + '_re'] = np.ascontiguousarray(tables[key].real)
        tables[key + '_im'] = np.ascontiguousarray(tables[key].imag)
    return tables


# ---------------------------------------------------------------------------------------------
# Compiled kernel

# The kernel runs without Numba's reference counting (_nrt=False: all scratch arrays come from
# Python) and with its array code written out in the loop body: passing ~25 arrays to helper
# functions cost ~250 ns per call in reference-count updates and struct copies (measured),
# more than the arithmetic. Only scalar helpers (and two tiny ones) remain.
# error_model='numpy': no zero-divisor check on a division (a check is a branch, and a branch
# in a loop over the modes keeps it scalar: the modal_q output loop was ~12 % of the kernel's
# time at 800 rpm, measured); no divisor in the kernels can be zero.
# NoAliasCompiler: array arguments marked noalias, so the loops over the modes run without
# runtime overlap checks on every entry (jit_options.py; 0.85-0.93x the kernel's time with 20
# modes, measured). Every caller passes distinct arrays.
_kernel_jit = numba.njit(cache=True, nogil=True, fastmath=FASTMATH, error_model='numpy',
                         _nrt=False, pipeline_class=NoAliasCompiler)
_inline = numba.njit(cache=True, nogil=True, fastmath=FASTMATH, error_model='numpy',
                     inline='always', _nrt=False)


@_inline
def _k_expm_params(k, c, m):
    """Return (a, b2, b) of the closed form e^{A s}: a = -c/2m, b2 = k/m - a^2, b = sqrt|b2|."""
    a = -0.5 * c / m
    b2 = k / m - a * a
    return a, b2, math.sqrt(abs(b2))


@_inline
def _k_expm_at(a, b2, b, km, s):
    """
    Closed-form e^{A s} of A = [[0, 1], [-k/m, -c/m]] as (e11, e12, e21, e22).

    From _k_expm_params (km = k/m): a piece computes them once (the inlined copies of one
    formula had each its square roots hoisted to every piece, measured).
    """
    if b2 > 0.0:
        cs = math.cos(b * s)
        sn = math.sin(b * s) / b
    elif b2 < 0.0:
        cs = math.cosh(b * s)
        sn = math.sinh(b * s) / b
    else:
        cs = 1.0
        sn = s
    return _k_expm_combine(math.exp(a * s), cs, sn, a, km)


@_inline
def _k_expm_combine(ea, cs, sn, a, km):
    """(e11, e12, e21, e22) of e^{A s} from e^{a s}, C(b s) and S(b s) / b."""
    return ea * (cs - a * sn), ea * sn, -ea * km * sn, ea * (cs + a * sn)


@_inline
def _k_expm_fill(en, j, e):
    """en[j] = the four entries e of e^{A s}."""
    en[j, 0] = e[0]
    en[j, 1] = e[1]
    en[j, 2] = e[2]
    en[j, 3] = e[3]


@_inline
def _k_expm_nodes(a, b2, b, km, h, en):
    """
    e^{A s} at the inner Lobatto nodes s = (1/2 -+ g) h, h / 2 and h of a piece into en[1..4].

    From e^{a s}, C(b s) and S(b s) (cos and sin, or cosh and sinh) at s = h / 2 and g h
    (LOBATTO_HALF_GAP) by the addition theorems: two exponentials and two sine-cosine pairs
    instead of four each (the transcendental calls of a piece's nodes halved).
    """
    if b2 == 0.0:
        for j in range(1, NN):
            _k_expm_fill(en, j, _k_expm_at(a, b2, b, km, LOBATTO[j] * h))
        return
    s1 = 0.5 * h
    s2 = LOBATTO_HALF_GAP * h
    if b2 > 0.0:
        c1 = math.cos(b * s1)
        n1 = math.sin(b * s1)
        c2 = math.cos(b * s2)
        n2 = math.sin(b * s2)
        sg = -1.0
    else:
        c1 = math.cosh(b * s1)
        n1 = math.sinh(b * s1)
        c2 = math.cosh(b * s2)
        n2 = math.sinh(b * s2)
        sg = 1.0
    x1 = math.exp(a * s1)
    x2 = math.exp(a * s2)
    ib = 1.0 / b
    _k_expm_fill(en, 1, _k_expm_combine(x1 / x2, c1 * c2 - sg * n1 * n2,
                                        (n1 * c2 - c1 * n2) * ib, a, km))
    _k_expm_fill(en, 2, _k_expm_combine(x1, c1, n1 * ib, a, km))
    _k_expm_fill(en, 3, _k_expm_combine(x1 * x2, c1 * c2 + sg * n1 * n2,
                                        (n1 * c2 + c1 * n2) * ib, a, km))
    _k_expm_fill(en, 4, _k_expm_combine(x1 * x1, c1 * c1 + sg * n1 * n1, 2.0 * n1 * c1 * ib,
                                        a, km))


@_inline
def _k_expm(k, c, m, s):
    """Closed-form e^{A s} of A = [[0, 1], [-k/m, -c/m]] as (e11, e12, e21, e22)."""
    a, b2, b = _k_expm_params(k, c, m)
    return _k_expm_at(a, b2, b, k / m, s)


@_inline
def _k_search(bp, size, frac):
    """Index j of the last bp[j] <= frac among bp[:size] (0 if none)."""
    lo = 0
    hi = size
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if bp[mid] <= frac:
            lo = mid
        else:
            hi = mid
    return lo


@_inline
def _k_interval(p_phase, p_inv, n_p, phase):
    """Interval jj of the periodic participation holding phase, and the offset in it."""
    q = phase - math.floor(phase)
    if q < p_phase[0]:
        q += 1.0
    if p_inv > 0.0:
        jj = min(int((q - p_phase[0]) * p_inv), n_p - 2)
    else:
        jj = _k_search(p_phase, n_p - 1, q)
    return jj, q - p_phase[jj]


@_inline
def _k_ste(ste_a, ste_psi, pa, fbar, s, deriv):
    """STE e (deriv False) or de/dt (deriv True) at offset s of a piece starting at phase pa."""
    total = 0.0
    for h in range(ste_a.size):
        w = 2.0 * math.pi * (h + 1)
        arg = w * (pa + fbar * s) + ste_psi[h]
        if deriv:
            total += ste_a[h] * w * fbar * math.cos(arg)
        else:
            total += ste_a[h] * math.sin(arg)
    return total


@_inline
def _k_eval(s, regime, m, x0, v0, fa, g1, hx, hv, px0, pxs, e11, e12, e21, e22):
    """Mesh state (x, v) at offset s of a piece, without the STE harmonics."""
    if regime == 0:
        return (x0 + v0 * s + (0.5 * fa * s * s + g1 * s * s * s / 6.0) / m,
                v0 + (fa * s + 0.5 * g1 * s * s) / m)
    return e11 * hx + e12 * hv + px0 + pxs * s, e21 * hx + e22 * hv + pxs


@_inline
def _k_gap(s, regime, ex, m, x, v, fa, g1, hx, hv, px0, pxs, xh_re, xh_im, omh, ste_a,
           ste_psi, pa, fbar):
    """Gap delta = x - e and its rate at offset s of a piece (closed form; ex: (a, b2, b, k/m))."""
    e11 = e12 = e21 = e22 = 0.0
    if regime != 0:
        e11, e12, e21, e22 = _k_expm_at(ex[0], ex[1], ex[2], ex[3], s)
    xj, vj = _k_eval(s, regime, m, x, v, fa, g1, hx, hv, px0, pxs, e11, e12, e21, e22)
    if regime != 0:
        for hh in range(omh.size):
            cs = math.cos(omh[hh] * s)
            sn = math.sin(omh[hh] * s)
            xj += xh_re[hh] * sn + xh_im[hh] * cs
            vj += omh[hh] * (xh_re[hh] * cs - xh_im[hh] * sn)
    if ste_a.size > 0:
        xj -= _k_ste(ste_a, ste_psi, pa, fbar, s, False)
        vj -= _k_ste(ste_a, ste_psi, pa, fbar, s, True)
    return xj, vj


@_inline
def _k_monomials(cmat, uu, bm, h):
    """bm[m, i] = h sum_j cmat[j, m] uu[j, i] over the 5 Lobatto nodes, one loop over the modes."""
    c00 = cmat[0, 0] * h
    c01 = cmat[0, 1] * h
    c02 = cmat[0, 2] * h
    c03 = cmat[0, 3] * h
    c04 = cmat[0, 4] * h
    c10 = cmat[1, 0] * h
    c11 = cmat[1, 1] * h
    c12 = cmat[1, 2] * h
    c13 = cmat[1, 3] * h
    c14 = cmat[1, 4] * h
    c20 = cmat[2, 0] * h
    c21 = cmat[2, 1] * h
    c22 = cmat[2, 2] * h
    c23 = cmat[2, 3] * h
    c24 = cmat[2, 4] * h
    c30 = cmat[3, 0] * h
    c31 = cmat[3, 1] * h
    c32 = cmat[3, 2] * h
    c33 = cmat[3, 3] * h
    c34 = cmat[3, 4] * h
    c40 = cmat[4, 0] * h
    c41 = cmat[4, 1] * h
    c42 = cmat[4, 2] * h
    c43 = cmat[4, 3] * h
    c44 = cmat[4, 4] * h
    u0r = uu[0]
    u1r = uu[1]
    u2r = uu[2]
    u3r = uu[3]
    u4r = uu[4]
    b0r = bm[0]
    b1r = bm[1]
    b2r = bm[2]
    b3r = bm[3]
    b4r = bm[4]
    for i in range(u0r.size):
        u0 = u0r[i]
        u1 = u1r[i]
        u2 = u2r[i]
        u3 = u3r[i]
        u4 = u4r[i]
        b0r[i] = c00 * u0 + c10 * u1 + c20 * u2 + c30 * u3 + c40 * u4
        b1r[i] = c01 * u0 + c11 * u1 + c21 * u2 + c31 * u3 + c41 * u4
        b2r[i] = c02 * u0 + c12 * u1 + c22 * u2 + c32 * u3 + c42 * u4
        b3r[i] = c03 * u0 + c13 * u1 + c23 * u2 + c33 * u3 + c43 * u4
        b4r[i] = c04 * u0 + c14 * u1 + c24 * u2 + c34 * u3 + c44 * u4


@_inline
def _k_ramp_particular(fa, g1, k, c, dr):
    """Return (px0, pxs): the particular solution px0 + pxs s of the ramp fa + g1 s in contact."""
    return (fa + k * dr) / k - c * g1 / (k * k), g1 / k


@_inline
def _k_crossing(regime, d, backlash):
    """
    Return (new regime, bound) of a gap d: the regime d leaves its bounds into, or (regime, 0).

    Bounds: drive contact d >= 0, back flank d <= -b, separated -b <= d <= 0 (b the backlash).
    """
    if regime == 1 and d < 0.0:
        return 0, 0.0
    if regime == -1 and d > -backlash:
        return 0, -backlash
    if regime == 0 and d > 0.0:
        return 1, 0.0
    if regime == 0 and d < -backlash:
        return -1, -backlash
    return regime, 0.0


@_inline
def _k_grazing(regime, backlash, d_prev, r_prev, dj, rj, ds_):
    """
    Return (near, is_min, bound): whether the gap may graze a bound between two nodes.

    An extremum inside the node interval (the rate changes sign) towards a bound, whose cubic
    Hermite estimate from the gap and rate at both nodes (ds_ apart) comes within GRAZE of
    that bound: then it is refined exactly (the kernel's bisection on the rate).
    """
    is_min = r_prev < 0.0 < rj
    is_max = r_prev > 0.0 > rj
    if not ((is_min and regime != -1) or (is_max and regime != 1)):
        return False, is_min, 0.0
    ext = hermite_extremum(d_prev, r_prev, dj, rj, ds_)
    if is_min:
        bound = 0.0 if regime == 1 else -backlash
        return ext < bound + GRAZE, True, bound
    bound = 0.0 if regime == 0 else -backlash
    return ext > bound - GRAZE, False, bound


@_inline
def _k_full_step_one(cr, ds0, fbar, svals, f0, f1, f2, f3, f4, p_linear, wr, wi, edr, edi,
                     er, ei):
    """
    Modal update of a full step inside one participation interval (or 'linear': its line).

    eta <- e^{lambda dt} eta + sum_j W_j u_j in one loop over the modes, u_j = F_j P(ds_j)
    formed in registers; cr the interval's cubic coefficient rows (p_values[jj]).
    """
    c0 = cr[0]
    c1 = cr[1]
    c2 = cr[2]
    c3 = cr[3]
    d0 = ds0
    d1 = ds0 + fbar * svals[1]
    d2 = ds0 + fbar * svals[2]
    d3 = ds0 + fbar * svals[3]
    d4 = ds0 + fbar * svals[4]
    w0r = wr[0]
    w1r = wr[1]
    w2r = wr[2]
    w3r = wr[3]
    w4r = wr[4]
    w0i = wi[0]
    w1i = wi[1]
    w2i = wi[2]
    w3i = wi[3]
    w4i = wi[4]
    for i in range(er.size):
        a1 = c2[i]
        a0 = c3[i]
        if p_linear:
            u0 = f0 * (a1 * d0 + a0)
            u1 = f1 * (a1 * d1 + a0)
            u2 = f2 * (a1 * d2 + a0)
            u3 = f3 * (a1 * d3 + a0)
            u4 = f4 * (a1 * d4 + a0)
        else:
            a3 = c0[i]
            a2 = c1[i]
            u0 = f0 * (((a3 * d0 + a2) * d0 + a1) * d0 + a0)
            u1 = f1 * (((a3 * d1 + a2) * d1 + a1) * d1 + a0)
            u2 = f2 * (((a3 * d2 + a2) * d2 + a1) * d2 + a0)
            u3 = f3 * (((a3 * d3 + a2) * d3 + a1) * d3 + a0)
            u4 = f4 * (((a3 * d4 + a2) * d4 + a1) * d4 + a0)
        ar = edr[i] * er[i] - edi[i] * ei[i]
        ai = edr[i] * ei[i] + edi[i] * er[i]
        ar += w0r[i] * u0 + w1r[i] * u1 + w2r[i] * u2 + w3r[i] * u3 + w4r[i] * u4
        ai += w0i[i] * u0 + w1i[i] * u1 + w2i[i] * u2 + w3i[i] * u3 + w4i[i] * u4
        er[i] = ar if abs(ar) >= TINY else 0.0
        ei[i] = ai if abs(ai) >= TINY else 0.0


@_inline
def _k_full_step_nodes(p_values, p_phase, p_inv, jj0, ds0, pa, fbar, svals, f0, f1, f2, f3,
                       f4, wr, wi, edr, edi, er, ei):
    """Modal update of a full step across interval ends: each node's own interval and offset."""
    n_p = p_phase.size
    j1, d1 = _k_interval(p_phase, p_inv, n_p, pa + fbar * svals[1])
    j2, d2 = _k_interval(p_phase, p_inv, n_p, pa + fbar * svals[2])
    j3, d3 = _k_interval(p_phase, p_inv, n_p, pa + fbar * svals[3])
    j4, d4 = _k_interval(p_phase, p_inv, n_p, pa + fbar * svals[4])
    p0 = p_values[jj0]
    p1 = p_values[j1]
    p2 = p_values[j2]
    p3 = p_values[j3]
    p4 = p_values[j4]
    for i in range(er.size):
        u0 = f0 * (((p0[0, i] * ds0 + p0[1, i]) * ds0 + p0[2, i]) * ds0 + p0[3, i])
        u1 = f1 * (((p1[0, i] * d1 + p1[1, i]) * d1 + p1[2, i]) * d1 + p1[3, i])
        u2 = f2 * (((p2[0, i] * d2 + p2[1, i]) * d2 + p2[2, i]) * d2 + p2[3, i])
        u3 = f3 * (((p3[0, i] * d3 + p3[1, i]) * d3 + p3[2, i]) * d3 + p3[3, i])
        u4 = f4 * (((p4[0, i] * d4 + p4[1, i]) * d4 + p4[2, i]) * d4 + p4[3, i])
        ar = edr[i] * er[i] - edi[i] * ei[i]
        ai = edr[i] * ei[i] + edi[i] * er[i]
        ar += wr[0, i] * u0 + wr[1, i] * u1 + wr[2, i] * u2 + wr[3, i] * u3 + wr[4, i] * u4
        ai += wi[0, i] * u0 + wi[1, i] * u1 + wi[2, i] * u2 + wi[3, i] * u3 + wi[4, i] * u4
        er[i] = ar if abs(ar) >= TINY else 0.0
        ei[i] = ai if abs(ai) >= TINY else 0.0


@_kernel_jit
def _kernel(dt, m, c, backlash, bp, levels, etab, ste_a, ste_psi, rb1inv, z1_2pi,
            lam_re, lam_im, inv_omega_d, p_phase, p_inv, p_values, wr, wi, edr, edi, nodes, cmat,
            ifact, st, er, ei, torque, speed, out, contact_out, modal_q,
            p_linear, tp_re, tp_im, gmat, tz_re, tz_im, gco, wd, ypw, rcoef,
            xs, vs, fd, svals, xh_re, xh_im, omh, uu, bm, pr, pi, zr, zi, epc, full_steps, n_full):
    n_steps = torque.size
    n_lev = levels.size
    nn = NN
    nm = lam_re.size
    nh = ste_a.size
    n_p = p_phase.size
    n_tp = tp_re.shape[0]
    use_bl = backlash > 0.0
    gap_tol = 1e-18
    lam_abs_max = 0.0
    for i in range(nm):
        lam_abs_max = max(lam_abs_max, math.hypot(lam_re[i], lam_im[i]))

    t = st[0]
    phi0 = st[1]
    x = st[2]
    v = st[3]
    f_prev = st[4] * rb1inv
    fz_prev = st[5] * z1_2pi
    regime = int(st[6])
    if not use_bl:
        regime = 1

    for step in range(n_steps):
        f_cur = torque[step] * rb1inv
        fz_cur = speed[step] * z1_2pi
        fbar = 0.5 * (fz_prev + fz_cur)      # mean mesh frequency of the step (Hz)
        g1 = (f_cur - f_prev) / dt            # force slope (N/s)
        lev = _k_search(bp, n_lev, phi0)
        base = 0.0
        tau = 0.0
        if use_bl:
            # Make the contact regime consistent with the gap at the step start.
            d0 = x
            if nh > 0:
                d0 -= _k_ste(ste_a, ste_psi, phi0, fbar, 0.0, False)
            if d0 > gap_tol:
                regime = 1
            elif d0 < -backlash - gap_tol:
                regime = -1
            elif (regime == 1 and d0 < -gap_tol) or (regime == -1 and d0 > gap_tol - backlash):
                regime = 0
        pre = False
        if full_steps and nh == 0:
            # Full-step path: a step with no stiffness breakpoint inside, no STE and no node of
            # a 'linear' participation crossed (most steps): its mesh part in straight-line
            # code (the state at the nodes from the tabulated e^{A s}, the event scan), then
            # the loop below runs only its modal part (pre: the full-step weights). A gap that
            # leaves its bounds at a node or may graze one between nodes leaves the step to the
            # loop, which locates the event (the same formulas: the two agree to rounding).
            tau_bp = 1e300
            if n_lev > 1 and fbar > 0.0:
                nxt = bp[lev + 1] if lev + 1 < n_lev else 1.0
                tau_bp = (base + nxt - phi0) / fbar
            span_ok = True
            if p_linear and nm > 0:
                jj0, ds0 = _k_interval(p_phase, p_inv, n_p, phi0)
                span_ok = p_phase[jj0 + 1] - p_phase[jj0] - ds0 >= fbar * dt
            if tau_bp >= dt and span_ok:
                k = levels[lev]
                dr = -backlash if regime == -1 else 0.0
                px0 = 0.0
                pxs = 0.0
                hx = 0.0
                hv = 0.0
                if regime != 0:
                    px0, pxs = _k_ramp_particular(f_prev, g1, k, c, dr)
                    hx = x - px0
                    hv = v - pxs
                    if abs(hx) < TINY:
                        hx = 0.0
                    if abs(hv) < TINY:
                        hv = 0.0
                xs[0] = x
                vs[0] = v
                svals[0] = 0.0
                for j in range(1, nn):
                    s = nodes[j] * dt
                    svals[j] = s
                    xs[j], vs[j] = _k_eval(s, regime, m, x, v, f_prev, g1, hx, hv, px0, pxs,
                                           etab[lev, j, 0], etab[lev, j, 1], etab[lev, j, 2],
                                           etab[lev, j, 3])
                ok = True
                if use_bl:
                    for j in range(1, nn):
                        nr_, _ = _k_crossing(regime, xs[j], backlash)
                        near, _, _ = _k_grazing(regime, backlash, xs[j - 1], vs[j - 1], xs[j],
                                                vs[j], svals[j] - svals[j - 1])
                        if nr_ != regime or near:
                            ok = False
                            break
                if ok:
                    pre = True
                    n_full[0] += 1
        while tau < dt:
            tau_bp = 1e300
            if n_lev > 1 and fbar > 0.0:
                nxt = bp[lev + 1] if lev + 1 < n_lev else 1.0
                tau_bp = (base + nxt - phi0) / fbar
            at_bp = tau_bp < dt
            if at_bp and tau_bp <= tau:
                lev += 1
                if lev == n_lev:
                    lev = 0
                    base += 1.0
                continue
            h = tau_bp - tau if at_bp else dt - tau
            k = levels[lev]
            # e^{A s} parameters of the piece (one square root; every node and gap uses them).
            ea_ = eb2_ = eb_ = 0.0
            if not pre:
                ea_, eb2_, eb_ = _k_expm_params(k, c, m)
            ex = (ea_, eb2_, eb_, k / m)
            dr = -backlash if regime == -1 else 0.0
            pa = phi0 + fbar * tau
            fa = f_prev + g1 * tau
            # Exact particular solution of the piece (force ramp + STE harmonics).
            hx = 0.0
            hv = 0.0
            px0 = 0.0
            pxs = 0.0
            if regime != 0 and not pre:
                px0, pxs = _k_ramp_particular(fa, g1, k, c, dr)
                sx0 = px0
                sv0 = pxs
                for hh in range(nh):
                    om = 2.0 * math.pi * (hh + 1) * fbar
                    arg = 2.0 * math.pi * (hh + 1) * pa + ste_psi[hh]
                    amp = ste_a[hh] * complex(math.cos(arg), math.sin(arg))
                    xc = k * amp / complex(k - m * om * om, c * om)
                    xh_re[hh] = xc.real
                    xh_im[hh] = xc.imag
                    omh[hh] = om
                    sx0 += xc.imag
                    sv0 += om * xc.real
                hx = x - sx0
                hv = v - sv0
                # Flush the decayed transient before it underflows into (slow) subnormals.
                if abs(hx) < TINY:
                    hx = 0.0
                if abs(hv) < TINY:
                    hv = 0.0
            fast = (tau == 0.0) and (not at_bp)
            new_regime = regime
            event = False
            for attempt in range(0 if pre else 2):
                # Mesh states at the Lobatto nodes of the piece (prepared: already there).
                xs[0] = x
                vs[0] = v
                svals[0] = 0.0
                if regime != 0 and not fast:
                    _k_expm_nodes(ea_, eb2_, eb_, k / m, h, epc)
                for j in range(1, nn):
                    s = nodes[j] * h
                    svals[j] = s
                    if regime != 0:
                        if fast:
                            e11 = etab[lev, j, 0]
                            e12 = etab[lev, j, 1]
                            e21 = etab[lev, j, 2]
                            e22 = etab[lev, j, 3]
                        else:
                            e11 = epc[j, 0]
                            e12 = epc[j, 1]
                            e21 = epc[j, 2]
                            e22 = epc[j, 3]
                    else:
                        e11 = e12 = e21 = e22 = 0.0
                    xj, vj = _k_eval(s, regime, m, x, v, fa, g1, hx, hv, px0, pxs,
                                     e11, e12, e21, e22)
                    if regime != 0:
                        for hh in range(nh):
                            cs = math.cos(omh[hh] * s)
                            sn = math.sin(omh[hh] * s)
                            xj += xh_re[hh] * sn + xh_im[hh] * cs
                            vj += omh[hh] * (xh_re[hh] * cs - xh_im[hh] * sn)
                    xs[j] = xj
                    vs[j] = vj
                if attempt == 1 or not use_bl:
                    break
                # Contact change inside the piece: scan the node intervals in order for the
                # gap leaving the regime's bounds, either at a node or, grazing, at an
                # extremum between two nodes (cubic Hermite estimate from gap and rate,
                # refined by bisection on the rate when it comes within GRAZE of a bound).
                jv = -1
                thr = 0.0
                lo = 0.0
                hi = 0.0
                d_prev = xs[0]
                r_prev = vs[0]
                if nh > 0:
                    d_prev -= _k_ste(ste_a, ste_psi, pa, fbar, 0.0, False)
                    r_prev -= _k_ste(ste_a, ste_psi, pa, fbar, 0.0, True)
                for j in range(1, nn):
                    dj = xs[j]
                    rj = vs[j]
                    if nh > 0:
                        dj -= _k_ste(ste_a, ste_psi, pa, fbar, svals[j], False)
                        rj -= _k_ste(ste_a, ste_psi, pa, fbar, svals[j], True)
                    nr_, thr_ = _k_crossing(regime, dj, backlash)
                    if nr_ != regime:
                        jv, thr, new_regime = j, thr_, nr_
                    if jv >= 0:
                        lo = svals[j - 1]
                        hi = svals[j]
                        break
                    # Grazing: an extremum inside (svals[j-1], svals[j]) towards a bound.
                    near, is_min, bound = _k_grazing(regime, backlash, d_prev, r_prev, dj, rj,
                                                     svals[j] - svals[j - 1])
                    if near:
                        a_lo = svals[j - 1]
                        a_hi = svals[j]
                        for it in range(60):
                            sm = 0.5 * (a_lo + a_hi)
                            gx, gv = _k_gap(sm, regime, ex, m, x, v, fa, g1, hx, hv, px0,
                                            pxs, xh_re[:nh], xh_im[:nh], omh[:nh], ste_a,
                                            ste_psi, pa, fbar)
                            if (gv < 0.0) == is_min:
                                a_lo = sm
                            else:
                                a_hi = sm
                            if a_hi - a_lo <= 1e-15 * dt:
                                break
                        gx, gv = _k_gap(a_lo, regime, ex, m, x, v, fa, g1, hx, hv, px0,
                                        pxs, xh_re[:nh], xh_im[:nh], omh[:nh], ste_a,
                                        ste_psi, pa, fbar)
                        if is_min and gx < bound:
                            jv, thr = j, bound
                            new_regime = 0 if regime == 1 else -1
                        elif not is_min and gx > bound:
                            jv, thr = j, bound
                            new_regime = 1 if regime == 0 else 0
                        if jv >= 0:
                            lo = svals[j - 1]
                            hi = a_lo
                            break
                    d_prev = dj
                    r_prev = rj
                if jv < 0:
                    break
                event = True
                # Safeguarded Newton on g(s) = sgn (delta(s) - thr), > 0 in the current regime.
                sgn = 1.0 if (regime == 1 or new_regime == -1) else -1.0
                sx = 0.5 * (lo + hi)
                root = hi
                for it in range(100):
                    xj, vj = _k_gap(sx, regime, ex, m, x, v, fa, g1, hx, hv, px0, pxs,
                                    xh_re[:nh], xh_im[:nh], omh[:nh], ste_a, ste_psi, pa, fbar)
                    g = sgn * (xj - thr)
                    gd = sgn * vj
                    if g > 0.0:
                        lo = sx
                    else:
                        hi = sx
                    sn_ = sx - g / gd if gd != 0.0 else 0.5 * (lo + hi)
                    if not (lo < sn_ < hi):
                        sn_ = 0.5 * (lo + hi)
                    if abs(sn_ - sx) <= 1e-14 * dt or hi - lo <= 1e-14 * dt:
                        root = sn_ if lo < sn_ < hi else hi
                        break
                    sx = sn_
                    root = hi
                h = root
                at_bp = False
                fast = False
            if nm > 0:
                # Mesh force at the nodes, then the modal oscillators over the piece:
                # exact exponential + exponential quadrature of the interpolated modal force,
                # int_0^h e^{lambda (h - s)} u ds = h sum_m phi_{m+1}(lambda h) b_m,
                # b_m = sum_j C[j, m] u_j. Loops over modes innermost (they vectorise).
                for j in range(nn):
                    if regime != 0:
                        e_j = 0.0
                        if nh > 0:
                            e_j = _k_ste(ste_a, ste_psi, pa, fbar, svals[j], False)
                        fd[j] = k * (xs[j] - e_j - dr) + c * vs[j]
                    else:
                        fd[j] = 0.0
                # Participation interval of the piece start (and of every node when the
                # piece stays inside it, or for 'linear': its line continued).
                jj0, ds0 = _k_interval(p_phase, p_inv, n_p, pa)
                one = p_linear or ds0 + fbar * h < p_phase[jj0 + 1] - p_phase[jj0]
                if fast and regime == 0:
                    # Separated: no modal force, the free decay only.
                    for i in range(nm):
                        ar = edr[i] * er[i] - edi[i] * ei[i]
                        ai = edr[i] * ei[i] + edi[i] * er[i]
                        er[i] = ar if abs(ar) >= TINY else 0.0
                        ei[i] = ai if abs(ai) >= TINY else 0.0
                elif fast and not one:
                    _k_full_step_nodes(p_values, p_phase, p_inv, jj0, ds0, pa, fbar, svals,
                                       fd[0], fd[1], fd[2], fd[3], fd[4], wr, wi, edr, edi,
                                       er, ei)
                elif fast:
                    _k_full_step_one(p_values[jj0], ds0, fbar, svals, fd[0], fd[1], fd[2], fd[3],
                                     fd[4], p_linear, wr, wi, edr, edi, er, ei)
                for j in range(nn if not fast else 0):
                    f = fd[j]
                    if p_linear or j == 0:
                        # Linear participation: the line of the interval holding the piece
                        # start, continued; the nodes crossed are added exactly below.
                        jj = jj0
                        ds = ds0 + fbar * svals[j]
                    else:
                        jj, ds = _k_interval(p_phase, p_inv, n_p, pa + fbar * svals[j])
                    c0 = p_values[jj, 0]
                    c1 = p_values[jj, 1]
                    c2 = p_values[jj, 2]
                    c3 = p_values[jj, 3]
                    uj = uu[j]
                    for i in range(nm):
                        uj[i] = f * (((c0[i] * ds + c1[i]) * ds + c2[i]) * ds + c3[i])
                if not fast:
                    # b_m = h sum_j C[j, m] u_j of every mode in one loop over the modes (the
                    # 5 x 5 C in registers; a loop over j innermost ran 2x slower, measured).
                    _k_monomials(cmat, uu, bm, h)
                    for i in range(nm):
                        zr[i] = lam_re[i] * h
                        zi[i] = lam_im[i] * h
                    zmax = lam_abs_max * h
                    if zmax <= 1.5:
                        # phi_5(lambda h) = sum_q T[q] (h/dt)^q q! / (q + 5)!, T[q] = (lambda dt)^q
                        # / q! (the table of the kinks): one real multiply-add per term and
                        # mode; terms until the remainder bound is 1e-17 of phi_5 (T holds
                        # enough: its own bound is looser), then the downward recurrence.
                        n_terms = 1
                        bound = 1.0
                        while bound > 1e-17 and n_terms < n_tp:
                            bound *= zmax * RECIPROCAL[nn + n_terms]
                            n_terms += 1
                        th = h / dt
                        prn = pr[nn]
                        pin = pi[nn]
                        for i in range(nm):
                            prn[i] = ifact[nn]
                            pin[i] = 0.0
                        cq = ifact[nn]
                        kk = 1
                        while kk + 1 < n_terms:
                            # Two terms a pass over the modes (measured: 2 beat 1 and 4).
                            c1_ = cq * th * kk * RECIPROCAL[nn + kk]
                            cq = c1_ * th * (kk + 1) * RECIPROCAL[nn + kk + 1]
                            tr = tp_re[kk]
                            ti = tp_im[kk]
                            tr2 = tp_re[kk + 1]
                            ti2 = tp_im[kk + 1]
                            for i in range(nm):
                                prn[i] += tr[i] * c1_ + tr2[i] * cq
                                pin[i] += ti[i] * c1_ + ti2[i] * cq
                            kk += 2
                        if kk < n_terms:
                            cq *= th * kk * RECIPROCAL[nn + kk]
                            tr = tp_re[kk]
                            ti = tp_im[kk]
                            for i in range(nm):
                                prn[i] += tr[i] * cq
                                pin[i] += ti[i] * cq
                        modal_taylor_update(prn, pin, zr, zi, bm, ifact, er, ei)
                    else:
                        # Large |lambda h| (low internal rate): upward recurrence is stable.
                        _modal_piece_upward(zr, zi, pr, pi, ifact, bm, er, ei)
                span = fbar * h
                if p_linear and span > 0.0:
                    # Nodes of the linear participation crossed inside the piece: at offset
                    # s_k the slope in time changes by kappa = (slope_next - slope) fbar, which
                    # adds kappa int_{s_k}^h e^{lambda (h - s)} (s - s_k) F(s) ds. With
                    # y = 1 - s/h, Y = 1 - s_k/h and F(1 - y) = sum_b g_b y^b (the node
                    # interpolant of the force): kappa h^2 sum_d (lambda h)^d / d! w_d,
                    # w_d = sum_b g_b Y^(d+b+2) / ((d+b+1) (d+b+2)).
                    jj = jj0
                    nu = p_phase[jj + 1] - p_phase[jj] - ds0    # phase to the next node
                    if nu < span:
                        nd = tp_re.shape[0]
                        for b in range(nn):
                            acc_g = 0.0
                            for j in range(nn):
                                acc_g += gmat[b, j] * fd[nn - 1 - j]
                            gco[b] = acc_g
                        if not fast:
                            for i in range(nm):
                                tz_re[0, i] = 1.0
                                tz_im[0, i] = 0.0
                            for d in range(1, nd):
                                rd = h * ifact[1] / d
                                for i in range(nm):
                                    zr_ = lam_re[i] * rd
                                    zi_ = lam_im[i] * rd
                                    tz_re[d, i] = tz_re[d - 1, i] * zr_ - tz_im[d - 1, i] * zi_
                                    tz_im[d, i] = tz_re[d - 1, i] * zi_ + tz_im[d - 1, i] * zr_
                        h2 = h * h
                        while nu < span:
                            jn = jj + 1
                            if jn == n_p - 1:
                                jn = 0
                            yy = (span - nu) / span     # > 0 (1 - nu / span may round to 0)
                            # ypw[n] = Y^(n+2) / ((n+1) (n+2)), n = 0 .. nd + nn - 2.
                            yp = yy * yy
                            for r in range(nd + nn - 1):
                                ypw[r] = yp * rcoef[r]
                                yp *= yy
                            for d in range(nd):
                                acc_w = 0.0
                                for b in range(nn):
                                    acc_w += gco[b] * ypw[d + b]
                                wd[d] = acc_w * h2
                            sl0 = p_values[jj, 2]
                            sl1 = p_values[jn, 2]
                            for i in range(nm):
                                zr[i] = 0.0
                                zi[i] = 0.0
                            if fast:
                                for d in range(nd):
                                    wdd = wd[d]
                                    for i in range(nm):
                                        zr[i] += tp_re[d, i] * wdd
                                        zi[i] += tp_im[d, i] * wdd
                            else:
                                for d in range(nd):
                                    wdd = wd[d]
                                    for i in range(nm):
                                        zr[i] += tz_re[d, i] * wdd
                                        zi[i] += tz_im[d, i] * wdd
                            lim = KINK_TAYLOR_LIMIT / (h * yy)
                            if lam_abs_max > lim:
                                # Modes beyond the series' range: closed form with
                                # E_m = int_0^Y e^{z y} y^m dy = (Y^m e^{zY} - m E_{m-1}) / z
                                # (upward: stable for |z Y| > 2).
                                for i in range(nm):
                                    if math.hypot(lam_re[i], lam_im[i]) > lim:
                                        tot = kink_integral_closed(lam_re[i], lam_im[i], h, yy,
                                                                   gco)
                                        zr[i] = tot.real * h2
                                        zi[i] = tot.imag * h2
                            for i in range(nm):
                                kp = (sl1[i] - sl0[i]) * fbar
                                er[i] += kp * zr[i]
                                ei[i] += kp * zi[i]
                            jj = jn
                            nu += p_phase[jj + 1] - p_phase[jj]
            x = xs[nn - 1]
            v = vs[nn - 1]
            if at_bp:
                tau = tau_bp
                lev += 1
                if lev == n_lev:
                    lev = 0
                    base += 1.0
            elif event:
                tau = tau + h
            else:
                tau = dt
            regime = new_regime
        # Outputs at the sample (end of the step).
        t = t + dt
        phi1 = phi0 + fbar * dt
        phi1 = phi1 - math.floor(phi1)
        k = levels[_k_search(bp, n_lev, phi1)]
        fdyn = 0.0
        if regime != 0:
            dr = -backlash if regime == -1 else 0.0
            e1 = 0.0
            if nh > 0:
                e1 = _k_ste(ste_a, ste_psi, phi1, 0.0, 0.0, False)
            fdyn = k * (x - e1 - dr) + c * v
        out[0, step] = t
        out[1, step] = phi1
        out[2, step] = fz_cur
        out[3, step] = x
        out[4, step] = v
        out[5, step] = fdyn
        out[6, step] = k
        contact_out[step] = regime
        for i in range(nm):
            modal_q[step, i] = ei[i] * inv_omega_d[i]
        phi0 = phi1
        f_prev = f_cur
        fz_prev = fz_cur
    st[0] = t
    st[1] = phi0
    st[2] = x
    st[3] = v
    st[4] = torque[n_steps - 1]
    st[5] = speed[n_steps - 1]
    st[6] = regime
