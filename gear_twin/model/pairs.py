"""
Tooth-pair table: the data contract between the loaded tooth contact and the mesh dynamics.

A `PairTable` describes, over one base pitch of mesh phase phi in [0, 1) (the convention of
`gear_twin.model.geometry`), every tooth pair that can touch: its stiffness k_j(phi), its unloaded
separation r_j(phi) and where it touches. The mesh force of a deflection delta along the line of
action (m, positive when the drive flanks are compressed) is

    F(delta, phi) = sum_j k_j(phi) max(0, delta - r_j(phi))          (+ mesh damping)

so load sharing, extended contact under load and contact loss all follow from the table. The
static half (tooth_contact.py) builds the table from the FE basis or an analytic compliance,
the profile modifications and the ISO 1328 deviations; the dynamics (dynamics.py) integrate it
exactly; stress and fatigue read the per-pair loads and positions.

Layout (C cycles, J slots, P cells; all arrays frozen float64 unless said):

- `phase` (P,): cell starts, phase[0] = 0, strictly ascending, < 1. Cell c spans
  [phase[c], phase[c + 1]) and the last one [phase[P - 1], 1).
- `stiffness` (C, J, P, 3) N/m: k_j at the start, middle and end of each cell, quadratic in phase
  inside it like the separation (finite, >= 0). A (C, J, P) array is the constant special case.
- `separation` (C, J, P, 3) m: r_j at the start ([..., 0]), the middle ([..., 1]) and the end
  ([..., 2]) of each cell, quadratic in phase inside the cell through those three values (so, at
  constant speed, quadratic in time: the dynamics stay exact, the force ramp of a piece being a
  quadratic). All three +inf where the pair cannot touch in that cell (out of mesh); otherwise
  all finite. r may jump between cells (a pair that becomes able to touch, a tip corner). A
  (C, J, P, 2) array (start, end) is accepted as the linear special case (middle = the mean).
- `position` (J, P, 2) m: contact position s of the pair along the line of action, measured from
  the start of the theoretical path A (s = 0) towards its end E (s = g_alpha), at the start and
  end of each cell, linear inside. Outside [0, g_alpha] (approach and recess zones of extended
  contact) it is the projection of the tip-corner contact on the line of action. Used for the
  root-stress and Hertz positions and the modal participation of each pair; meaningful only
  where the separation is finite.
- `tooth_offset` (J,) int: the pair in slot j during mesh cycle n (n counts the phase wraps
  since reset) is pair number m = n + tooth_offset[j]: pinion tooth m mod z1, wheel tooth
  m mod z2. Slots are ordered by position, so tooth_offset[j + 1] = tooth_offset[j] - 1 (the
  pair in slot j + 1 entered one cycle earlier); the pair with offset 0 is the one whose
  theoretical start of contact A is at phase 0 (today's pair 0).
- Cycle axis C: tables that depend on which teeth are in mesh (per-tooth deviations) hold one
  cycle per mesh cycle of the pattern; mesh cycle n uses table cycle n mod C. C = 1 for tables
  that repeat every base pitch.

Scalars: `base_pitch` p_b (m), `path_of_contact` g_alpha (m), `pinion_teeth` z1,
`wheel_teeth` z2, `label` (str, where the table came from), `series_compliance` c_s (m/N,
default 0): a compliance in series with all pairs (body/rim deflection common to every tooth,
which no per-pair spring reproduces once separations differ). With it the pairs see
delta_p = delta - c_s F and F = sum_j k_j max(0, delta_p - r_j): in a touching set A,
F = (K_A delta - sum_A k_j r_j) / (1 + c_s K_A), still piecewise linear in delta.

`square_wave_pairs(geom, iso)` builds the special case r_j in {0, inf} that reproduces the ISO
square-wave stiffness of `mesh_stiffness.square_wave_curve`; `from_curve(geom, curve)` any
StiffnessCurve as one equivalent pair per contact state (load shared by equal deflection).
"""

from dataclasses import dataclass
import math

from gear_twin.model.mesh_stiffness import DOUBLE_TO_SINGLE
import numpy as np


class PairTableError(ValueError):
    """A PairTable field is invalid (the message names the field, the value and the range)."""


def _frozen(a, dtype=float):
    a = np.array(a, dtype=dtype)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class PairTable:
    """Per-pair stiffness, unloaded separation and contact position over one base pitch (SI)."""

    phase: np.ndarray              # (P,) cell starts in [0, 1), phase[0] = 0
    stiffness: np.ndarray          # (C, J, P, 3) N/m at cell start/middle/end
    separation: np.ndarray         # (C, J, P, 3) m at cell start/middle/end, inf: cannot touch
    position: np.ndarray           # (J, P, 2) m along the line of action from A
    tooth_offset: np.ndarray       # (J,) int: pair number m = cycle + tooth_offset[j]
    base_pitch: float              # p_b (m)
    path_of_contact: float         # g_alpha (m)
    pinion_teeth: int              # z1
    wheel_teeth: int               # z2
    label: str = ''
    series_compliance: float = 0.0  # c_s (m/N): compliance in series with all pairs

    def __post_init__(self):
        def bad(field, value, allowed):
            raise PairTableError(f'PairTable.{field} = {value}: {allowed}')

        ph = _frozen(np.asarray(self.phase, dtype=float).reshape(-1))
        if ph.size < 1 or ph[0] != 0.0 or not np.all(np.isfinite(ph)) or ph[-1] >= 1.0 \
                or np.any(np.diff(ph) <= 0.0):
            bad('phase', np.array2string(ph[:6], precision=6),
                'must start at 0 and be strictly ascending in [0, 1) (cell starts, -)')
        k = np.asarray(self.stiffness, dtype=float)
        if k.ndim == 2:
            k = k[None]
        if k.ndim == 3:                         # constant per cell
            k = np.repeat(k[..., None], 3, axis=-1)
        if k.ndim != 4 or k.shape[2] != ph.size or k.shape[1] < 1 or k.shape[3] != 3:
            bad('stiffness', f'shape {k.shape}', f'must be (cycles, slots, {ph.size}, 3) N/m'
                ' (cell start, middle, end) or (cycles, slots, cells) (constant per cell)')
        n_c, n_j, n_p = k.shape[:3]
        if not np.all(np.isfinite(k)) or np.any(k < 0.0):
            bad('stiffness', f'min {np.nanmin(k):g}', 'must be finite and >= 0 N/m')
        k = _frozen(k)
        r = np.asarray(self.separation, dtype=float)
        if r.ndim == 3:
            r = r[None]
        if r.ndim != 4 or r.shape[:3] != (n_c, n_j, n_p) or r.shape[3] not in (2, 3):
            bad('separation', f'shape {r.shape}', f'must be ({n_c}, {n_j}, {n_p}, 3) m (cell'
                ' start, middle, end) or (..., 2) (start, end: linear)')
        if np.any(np.isnan(r)) or np.any(r == -np.inf):
            bad('separation', 'NaN or -inf', 'must be finite or +inf (cannot touch) m')
        inf = np.isinf(r)
        if np.any(inf.any(axis=-1) != inf.all(axis=-1)):
            c, j, p = np.argwhere(inf.any(axis=-1) != inf.all(axis=-1))[0]
            bad(f'separation[{c}, {j}, {p}]', r[c, j, p].tolist(),
                'a cell is either out of mesh at every point (inf) or finite at all')
        if r.shape[3] == 2:
            with np.errstate(invalid='ignore'):
                r = np.stack([r[..., 0], 0.5 * (r[..., 0] + r[..., 1]), r[..., 1]], axis=-1)
        r = _frozen(r)
        s = _frozen(self.position)
        if s.shape != (n_j, n_p, 2) or not np.all(np.isfinite(s)):
            bad('position', f'shape {s.shape}', f'must be finite with shape ({n_j}, {n_p}, 2) m')
        off = _frozen(np.asarray(self.tooth_offset).reshape(-1), dtype=np.int64)
        if off.shape != (n_j,) or np.any(np.diff(off) != -1):
            bad('tooth_offset', off.tolist(), f'{n_j} integers, each one less than the one'
                ' before (slot j + 1 holds the pair that entered one cycle earlier)')
        for name in ('base_pitch', 'path_of_contact'):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0.0):
                bad(name, v, 'must be finite and > 0 m')
            object.__setattr__(self, name, v)
        for name in ('pinion_teeth', 'wheel_teeth'):
            v = getattr(self, name)
            if int(v) != v or int(v) < 1:
                bad(name, v, 'must be an integer >= 1')
            object.__setattr__(self, name, int(v))
        cs = float(self.series_compliance)
        if not (math.isfinite(cs) and cs >= 0.0):
            bad('series_compliance', cs, 'must be finite and >= 0 m/N')
        object.__setattr__(self, 'series_compliance', cs)
        if not np.any(np.isfinite(r[..., 0])):
            bad('separation', 'inf everywhere', 'at least one pair must be able to touch')
        for name, arr in (('phase', ph), ('stiffness', k), ('separation', r), ('position', s),
                          ('tooth_offset', off)):
            object.__setattr__(self, name, arr)

    # -- shape -----------------------------------------------------------------------------
    @property
    def n_cycles(self):
        """Return C, the number of mesh cycles the table holds."""
        return self.stiffness.shape[0]

    @property
    def n_slots(self):
        """Return J, the number of pair slots."""
        return self.stiffness.shape[1]

    @property
    def n_cells(self):
        """Return P, the number of phase cells."""
        return self.phase.size

    @property
    def cell_end(self):
        """Return the cell ends (P,): phase[1:] and 1."""
        return np.concatenate([self.phase[1:], [1.0]])

    # -- evaluation ------------------------------------------------------------------------
    def _locate(self, phase, cycle):
        ph = np.asarray(phase, dtype=float)
        cyc = np.floor(ph).astype(np.int64) + np.asarray(cycle, dtype=np.int64)
        frac = ph - np.floor(ph)
        cell = np.searchsorted(self.phase, frac, side='right') - 1
        lo = self.phase[cell]
        w = (frac - lo) / (self.cell_end[cell] - lo)
        return np.mod(cyc, self.n_cycles), cell, w

    def stiffness_at(self, phase, cycle=0):
        """Return k_j (..., J) N/m at mesh phase (+ whole cycles) and mesh cycle."""
        c, cell, w = self._locate(phase, cycle)
        k = self.stiffness[c, :, cell]
        return quadratic_through(k[..., 0], k[..., 1], k[..., 2], np.asarray(w)[..., None])

    def separation_at(self, phase, cycle=0):
        """Return r_j (..., J) m at mesh phase and cycle (inf: cannot touch)."""
        c, cell, w = self._locate(phase, cycle)
        r = self.separation[c, :, cell]
        w = np.asarray(w)[..., None]
        with np.errstate(invalid='ignore'):
            out = quadratic_through(r[..., 0], r[..., 1], r[..., 2], w)
        return np.where(np.isinf(r[..., 0]), np.inf, out)

    def separation_coefficients(self):
        """
        Return (r0, r1, r2) (C, J, P) of r = r0 + r1 u + r2 u^2, u the phase since the cell start.

        Zero where the pair cannot touch (the kernel's form; ``separation`` says where).
        """
        return self._coefficients(self.separation)

    def stiffness_coefficients(self):
        """Return (k0, k1, k2) (C, J, P) of k = k0 + k1 u + k2 u^2 (zero where it cannot touch)."""
        return self._coefficients(self.stiffness)

    def _coefficients(self, values):
        width = (self.cell_end - self.phase)[None, None, :]
        ok = np.isfinite(self.separation[..., 0])
        a, b, c = (np.where(ok, values[..., i], 0.0) for i in range(3))
        return a, (4.0 * b - 3.0 * a - c) / width, (2.0 * (a + c) - 4.0 * b) / width ** 2

    def position_at(self, phase):
        """Return the contact positions s_j (..., J) m at mesh phase."""
        _, cell, w = self._locate(phase, 0)
        s0 = np.moveaxis(self.position[:, cell, 0], 0, -1)
        s1 = np.moveaxis(self.position[:, cell, 1], 0, -1)
        return s0 + (s1 - s0) * np.asarray(w)[..., None]

    def pair_deflection(self, deflection, phase, cycle=0):
        """
        Return delta_p (...,): the deflection of the pairs behind the series compliance.

        delta_p + c_s G(delta_p) = delta with G(d) = sum_j k_j max(0, d - r_j): piecewise
        linear and increasing, solved exactly (for c_s = 0, delta_p = delta).
        """
        d = np.asarray(deflection, dtype=float)
        cs = self.series_compliance
        if cs == 0.0:
            return d + 0.0 * np.asarray(phase, dtype=float)
        k = self.stiffness_at(phase, cycle)
        r = self.separation_at(phase, cycle)
        d, k, r = np.broadcast_arrays(d[..., None], k, r)
        d = d[..., 0]
        ok = np.isfinite(r) & (k > 0.0)
        rs = np.where(ok, r, np.inf)
        order = np.argsort(rs, axis=-1)
        rs = np.take_along_axis(rs, order, -1)
        ks = np.take_along_axis(np.where(ok, k, 0.0), order, -1)
        rz = np.where(np.isfinite(rs), rs, 0.0)
        kc = np.concatenate([np.zeros(d.shape + (1,)), np.cumsum(ks, -1)], -1)
        sc = np.concatenate([np.zeros(d.shape + (1,)), np.cumsum(ks * rz, -1)], -1)
        # n pairs touching: delta_p = (delta + c_s S_n) / (1 + c_s K_n), valid in [r_n, r_n+1).
        cand = (d[..., None] + cs * sc) / (1.0 + cs * kc)
        lo = np.concatenate([np.full(d.shape + (1,), -np.inf), rs], -1)
        hi = np.concatenate([rs, np.full(d.shape + (1,), np.inf)], -1)
        valid = (cand >= lo) & (cand <= hi)
        n = np.argmax(valid, axis=-1)
        return np.take_along_axis(cand, n[..., None], -1)[..., 0]

    def pair_forces(self, deflection, phase, cycle=0):
        """Return each pair's spring force k_j max(0, delta_p - r_j) (..., J) N (no damping)."""
        k = self.stiffness_at(phase, cycle)
        r = self.separation_at(phase, cycle)
        d = np.asarray(self.pair_deflection(deflection, phase, cycle))[..., None]
        with np.errstate(invalid='ignore'):
            return np.where(np.isfinite(r), k * np.maximum(0.0, d - r), 0.0)

    def mesh_force(self, deflection, phase, cycle=0):
        """Return F(delta, phi) = sum_j k_j max(0, delta - r_j) (N, no damping)."""
        return np.sum(self.pair_forces(deflection, phase, cycle), axis=-1)

    def static_deflection(self, force, phase, cycle=0):
        """
        Return the deflection delta (m) with F(delta, phi) = force (> 0 N): exact.

        F is piecewise linear and increasing in delta: the pairs are added in order of their
        separation until the next one would not touch; the series compliance adds c_s force.
        """
        force = float(force)
        if not force > 0.0:
            raise ValueError(f'PairTable.static_deflection: force = {force!r} N must be > 0')
        k = np.asarray(self.stiffness_at(float(phase), cycle), dtype=float)
        r = np.asarray(self.separation_at(float(phase), cycle), dtype=float)
        ok = np.isfinite(r) & (k > 0.0)
        order = np.argsort(r[ok])
        kk, rr = k[ok][order], r[ok][order]
        ks = np.cumsum(kk)
        krs = np.cumsum(kk * rr)
        for i in range(kk.size):
            delta = (force + krs[i]) / ks[i]
            if i + 1 == kk.size or delta <= rr[i + 1]:
                return float(delta) + self.series_compliance * force
        raise ValueError('PairTable.static_deflection: no pair can touch at this phase')

    def teeth(self, slot, cycle):
        """Return (pinion tooth, wheel tooth) of slot j in mesh cycle n (arrays welcome)."""
        m = np.asarray(cycle, dtype=np.int64) + self.tooth_offset[slot]
        return np.mod(m, self.pinion_teeth), np.mod(m, self.wheel_teeth)

    def refined(self, breakpoints):
        """
        Return the same table with extra cell starts (phases in (0, 1)), values unchanged.

        Separation (quadratic) and position (linear) are split at the new phases by their own
        interpolation, so the result describes the same functions on a finer grid.
        """
        extra = np.asarray(breakpoints, dtype=float).reshape(-1)
        new = np.unique(np.concatenate([self.phase, extra[(extra > 0.0) & (extra < 1.0)]]))
        if new.size == self.phase.size:
            return self
        old = np.searchsorted(self.phase, new, side='right') - 1
        end_new = np.concatenate([new[1:], [1.0]])
        lo, hi = self.phase[old], self.cell_end[old]
        w0 = (new - lo) / (hi - lo)
        w1 = (end_new - lo) / (hi - lo)

        def split(a, ws):
            pts = a[..., old, :]
            with np.errstate(invalid='ignore'):
                if a.shape[-1] == 3:
                    b = [quadratic_through(pts[..., 0], pts[..., 1], pts[..., 2], w) for w in ws]
                else:
                    b = [pts[..., 0] + (pts[..., 1] - pts[..., 0]) * w for w in ws]
            return np.stack([np.where(np.isinf(pts[..., 0]), pts[..., 0], v) for v in b],
                            axis=-1)

        return PairTable(phase=new, stiffness=split(self.stiffness, (w0, 0.5 * (w0 + w1), w1)),
                         separation=split(self.separation, (w0, 0.5 * (w0 + w1), w1)),
                         position=split(self.position, (w0, w1)),
                         tooth_offset=self.tooth_offset, base_pitch=self.base_pitch,
                         path_of_contact=self.path_of_contact, pinion_teeth=self.pinion_teeth,
                         wheel_teeth=self.wheel_teeth, label=self.label,
                         series_compliance=self.series_compliance)

    def total_stiffness(self, cycle=0):
        """Return the mean mesh stiffness per cell (C, P) of every touching-capable pair (N/m)."""
        k = self.stiffness
        mean = (k[..., 0] + 4.0 * k[..., 1] + k[..., 2]) / 6.0          # Simpson: exact
        return np.sum(np.where(np.isfinite(self.separation[..., 0]), mean, 0.0),
                      axis=1)


def quadratic_through(a, b, c, w):
    """Return the quadratic through a (w = 0), b (w = 1/2) and c (w = 1) at w (arrays welcome)."""
    return a + w * (4.0 * b - 3.0 * a - c) + w * w * (2.0 * (a + c) - 4.0 * b)


def _theoretical_slots(geom, cells):
    """Positions (2, P, 2) and offsets of the two pairs of the theoretical path on cells."""
    p_b = geom.base_pitch
    start = np.asarray(cells, dtype=float)
    end = np.concatenate([start[1:], [1.0]])
    pos = np.stack([np.stack([(start + j) * p_b, (end + j) * p_b], axis=-1) for j in (0, 1)])
    return pos, np.array([0, -1])


def square_wave_pairs(geom, iso):
    """
    Return the PairTable of the ISO square wave: r_j in {0, inf}, same total stiffness.

    Two slots on the theoretical path (s_j = (phi + j) p_b). Double contact for
    phi < eps_alpha - 1: both pairs touch with zero separation, each DOUBLE_TO_SINGLE / 2 c' b
    (total 1.75 c' b); single contact for the rest: pair 0 alone with c' b, pair 1 out of mesh.
    F(delta) equals square_wave_curve(geom, iso)(phi) * delta for delta >= 0.
    """
    eps = geom.contact_ratio
    if not 1.0 < eps < 2.0:
        raise ValueError(f'contact ratio = {eps:.4f}: the square wave needs 1 < eps_alpha < 2')
    cells = np.array([0.0, eps - 1.0])
    single = iso.single
    half = 0.5 * DOUBLE_TO_SINGLE * single
    k = np.array([[half, single], [half, single]])
    r = np.zeros((2, 2, 2))
    r[1, 1] = np.inf
    pos, off = _theoretical_slots(geom, cells)
    return PairTable(phase=cells, stiffness=k, separation=r, position=pos, tooth_offset=off,
                     base_pitch=geom.base_pitch, path_of_contact=geom.path_of_contact,
                     pinion_teeth=geom.pinion.teeth, wheel_teeth=geom.wheel.teeth,
                     label='square_wave')


def from_curve(geom, curve, tolerance=None):
    """
    Return a PairTable (r_j in {0, inf}) whose total stiffness is the curve's staircase.

    In double contact the level is split equally between the two pairs (equal deflection,
    zero separation: the split does not change F(delta), only the per-pair loads); in single
    contact pair 0 carries it. For 'constant' and 'tabulated' curves, to compare them with the
    pair model through the same kernel.
    """
    bp, levels = curve.staircase() if tolerance is None else curve.staircase(tolerance)
    split = geom.contact_ratio - 1.0
    cells = np.unique(np.concatenate([bp, [split] if 0.0 < split < 1.0 else []]))
    lev = levels[np.searchsorted(bp, cells, side='right') - 1]
    double = cells < split - 1e-15
    k = np.stack([np.where(double, 0.5 * lev, lev), np.where(double, 0.5 * lev, lev)])
    r = np.zeros((2, cells.size, 2))
    r[1, ~double] = np.inf
    pos, off = _theoretical_slots(geom, cells)
    return PairTable(phase=cells, stiffness=k, separation=r, position=pos, tooth_offset=off,
                     base_pitch=geom.base_pitch, path_of_contact=geom.path_of_contact,
                     pinion_teeth=geom.pinion.teeth, wheel_teeth=geom.wheel.teeth,
                     label='curve')
