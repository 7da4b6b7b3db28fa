"""
The digital twin of one gear stage: dynamics + stress + fatigue + resonance in one object.

`Twin` is what the ROS node and the replay tool drive: give it torque and speed samples on the
internal grid, get a `TwinBlock` of per-sample results back. It holds the dynamics state, the
stress tables (FE basis or ISO 6336 fallback), one streaming rainflow/Miner counter per gear
(one channel per tooth) and the resonance checker. No ROS imports.

Fatigue signal: a tooth is loaded once per revolution, so counting the loaded-tooth stress
(root_stress_*, which jumps from tooth to tooth every mesh cycle) would count one cycle per mesh
cycle and z times the damage. Instead every sample's root stress of pair 0 and pair 1 goes to the
rainflow channel of the tooth in that pair (pair 0 of mesh cycle n is tooth n mod z, pair 1 is
tooth n - 1): each tooth's own history, 0 -> passage peak -> 0 once per revolution with the
dynamic sub-cycles of the mesh and body modes inside the passage, is what is counted.
"""

from dataclasses import dataclass
import math

from gear_twin.dynamics import advance, build_model, DynamicsState, ModalSet
from gear_twin.fatigue import SNCurve, ToothDamage
from gear_twin.geometry import pair_geometry
from gear_twin.resonance import campbell, modes_of, ResonanceChecker
from gear_twin.stress import estimate, make_tables, von_mises_field
import numba
import numpy as np

#: Smoothing time constant of the damage rate used for the remaining-life estimate (s).
DAMAGE_RATE_TIME_CONSTANT = 2.0


@dataclass(frozen=True, eq=False)
class TwinBlock:
    """
    Results of one Twin.advance block: equal-length arrays plus block scalars (SI units).

    damage_*: Miner damage of the most damaged tooth of each gear so far (closed cycles plus
    the open residue as half cycles); life_remaining_*: seconds until that damage reaches 1 at
    the current (smoothed) damage rate, inf while the rate is 0. warnings: messages raised in
    this block (onset only: a condition that persists is not repeated; see Twin.active_warnings).
    """

    t: np.ndarray
    torque: np.ndarray
    speed: np.ndarray
    mesh_phase: np.ndarray
    mesh_frequency: np.ndarray
    force_dynamic: np.ndarray
    force_static: np.ndarray
    dynamic_factor: np.ndarray
    deflection: np.ndarray
    contact: np.ndarray
    root_stress_pinion: np.ndarray
    root_stress_wheel: np.ndarray
    contact_stress: np.ndarray
    damage_pinion: float
    damage_wheel: float
    life_remaining_pinion: float
    life_remaining_wheel: float
    warnings: tuple = ()
    low_load: np.ndarray = None     # bool: |F_s| < 1 % of rated, dynamic_factor reported as 1

    def __len__(self):
        """Return the number of samples."""
        return int(self.t.size)


#: Nodes of P dropped where linear interpolation stays within this fraction of max|P_i|.
PARTICIPATION_TOLERANCE = 1e-4
#: Phase half-width (-) of the load-share steps at the pair entry (0) and exit (eps_alpha - 1).
SHARE_STEP_WIDTH = 1e-7


def modal_set_from_basis(gearset, basis, geom=None):
    """
    Return the dynamics ModalSet of a basis: P_i(phi) per newton of total mesh force.

    P_i = sum_j w_j participation_i(s_j) with the basis's load shares w_j, pair 1 forced to 0
    where it is out of mesh, on the basis's phase grid plus the two sides of each load-share
    step (a pair leaving at eps_alpha - 1 and entering at 0 = 1: share from the nearest
    grid phase of the same contact state, SHARE_STEP_WIDTH either side). Interpolation is
    linear, which the dynamics integrate exactly across every node, so the steps stay steps
    (not spread over a grid cell) and P never leaves the range of its samples; the stress
    tables (np.interp of the same samples) see the same P. Nodes that linear interpolation
    does not need (within PARTICIPATION_TOLERANCE) are dropped: each one costs the dynamics a
    kink.
    """
    geom = geom or pair_geometry(gearset)
    grid = np.asarray(basis.phase_grid, dtype=float)
    grid_share = np.array(basis.load_share, dtype=float)
    split = geom.contact_ratio - 1.0
    d = SHARE_STEP_WIDTH
    extra = np.array([split - d, split + d, 1.0 - d]) if 0.0 < split - d else np.zeros(0)
    phase = np.unique(np.concatenate([grid, extra[(extra > 0.0) & (extra < 1.0)]]))
    # Load share at every phase: that of the nearest grid phase in the same contact state.
    double = geom.double_contact(phase)
    grid_double = geom.double_contact(grid)
    share = np.empty((phase.size, 2))
    for state in (True, False):
        sel, src = double == state, grid_double == state
        if not np.any(sel):
            continue
        if not np.any(src):
            share[sel] = (0.5, 0.5) if state else (1.0, 0.0)
            continue
        near = np.abs(phase[sel][:, None] - grid[src][None, :])
        near = np.minimum(near, 1.0 - near)
        share[sel] = grid_share[src][np.argmin(near, axis=1)]
    on_grid = np.isin(phase, grid)
    share[on_grid] = grid_share[np.searchsorted(grid, phase[on_grid])]
    pos = geom.contact_positions(phase)
    share = np.where(np.isfinite(pos), share, 0.0)
    share /= np.maximum(share.sum(axis=1, keepdims=True), 1e-300)
    part = basis.mesh_participation(pos, share)                  # (P, N)
    full = ModalSet(frequencies_hz=np.asarray(basis.frequencies, dtype=float),
                    damping_ratio=np.asarray(basis.modal_damping, dtype=float),
                    phase=phase, participation=part.T, interpolation='linear')
    return full.simplified(PARTICIPATION_TOLERANCE)


class Twin:
    """
    Digital twin of a spur-gear stage.

    Twin(gearset, basis=None): with a ModalBasis, root stress comes from the FE unit-load
    solutions with the mode-acceleration correction and the body modes are integrated by the
    dynamics; without one, stress comes from the ISO 6336 nominal formulas scaled by the
    instantaneous mesh force and there are no body modes.
    """

    def __init__(self, gearset, basis=None, band=0.10, harmonics=4,
                 damage_time_constant=DAMAGE_RATE_TIME_CONSTANT):
        """Build the model, the stress tables, the fatigue counters and the resonance check."""
        self.gearset = gearset
        self.basis = basis
        self.geom = pair_geometry(gearset)
        modal = None
        if basis is not None and gearset.model.n_modes > 0:
            modal = modal_set_from_basis(gearset, basis, self.geom)
        self.model = build_model(gearset, basis=basis, modal=modal, geom=self.geom)
        self.state = DynamicsState(self.model)
        self.tables = make_tables(gearset, basis, model=self.model, n_modes=self.model.n_modes)
        curve = SNCurve.from_material(gearset.material)
        self.sn_curve = curve
        self.fatigue = (ToothDamage(gearset.pinion.teeth, curve, damage_time_constant),
                        ToothDamage(gearset.wheel.teeth, curve, damage_time_constant))
        self.modes = modes_of(gearset, self.model, basis)     # all FE body modes of the basis
        self.resonance = ResonanceChecker(self.modes, gearset.pinion.teeth, harmonics, band)
        self._teeth = (int(gearset.pinion.teeth), int(gearset.wheel.teeth))
        self._active = {}
        self._quiet = None
        self._cycle = 0
        self._last = None
        self._buffers = None

    # -- state ----------------------------------------------------------------------------

    @property
    def rate(self):
        """Return the internal sample frequency (Hz)."""
        return self.model.internal_rate

    @property
    def dt(self):
        """Return the internal time step (s)."""
        return self.model.dt

    @property
    def t(self):
        """Return the time of the last sample (s)."""
        return self.state.time

    @property
    def stress_source(self):
        """Return 'fe' when stresses come from the basis, 'iso' for the ISO fallback."""
        return self.tables.source

    @property
    def active_warnings(self):
        """Return the warnings whose condition held at the last block (tuple of str)."""
        return tuple(self._active.values())

    def reset(self, torque=None, time=0.0, phase=0.0):
        """
        Return to rest at time time (s) and mesh phase phase, clearing damage and warnings.

        With a torque (N m) the dynamics start from static equilibrium under that torque.
        """
        self.state.reset(torque=torque, phase=phase, time=time)
        for f in self.fatigue:
            f.reset()
        self.resonance.reset()
        self._active = {}
        self._quiet = None
        self._cycle = 0
        self._last = None

    # -- stepping -------------------------------------------------------------------------

    def advance(self, torque, speed):
        """
        Advance over torque (N m) and speed (rad/s, >= 0) samples on the internal grid.

        Raises ValueError for mismatched, non-finite or negative-speed input without touching
        the state (inputs are validated upstream; this is the core's own guard).
        """
        torque = np.array(torque, dtype=float).reshape(-1)     # copies: the block owns them
        speed = np.array(speed, dtype=float).reshape(-1)
        if torque.shape != speed.shape:
            raise ValueError(f'Twin.advance: torque {torque.shape} and speed {speed.shape}'
                             ' must have the same length')
        if not (_all_finite(torque) and _all_finite(speed)):
            raise ValueError('Twin.advance: torque and speed must be finite')
        if speed.size and speed.min() < 0.0:
            raise ValueError(f'Twin.advance: speed = {speed.min():g} rad/s: allowed [0, inf)')
        phase0 = self.state.mesh_phase
        dyn = advance(self.model, self.state, torque, speed)
        n = dyn.mesh_phase.size
        teeth, pairs = self._scratch(n)
        stress = estimate(self.tables, dyn.mesh_phase, dyn.force_dynamic,
                          dyn.modal_q if self.tables.n_modes else None, pairs_out=pairs)
        # Last NaN guard on every output series, one compiled pass over all of them.
        series = [dyn.force_dynamic, dyn.mesh_frequency, dyn.force_static, dyn.dynamic_factor,
                  dyn.deflection, stress.root_pinion, stress.root_wheel, stress.contact]
        bad = _non_finite_mask(*series)
        if bad:
            for i in range(len(series)):
                if bad & (1 << i):
                    series[i] = _finite(series[i], 1.0 if i == 3 else 0.0)
        force = series[0]
        # Tooth indices: the pair entering at the start of mesh cycle n is tooth n mod z.
        ph = dyn.mesh_phase
        z1, z2 = self._teeth
        self._cycle = _pair_teeth(ph, phase0, self._cycle, z1, z2, teeth[0], teeth[1])
        duration = n * self.dt
        pairs = stress.pairs
        d_p = self.fatigue[0].update(teeth[0], pairs[:, :, 0], duration)
        d_w = self.fatigue[1].update(teeth[1], pairs[:, :, 1], duration)
        warnings = self._warnings(speed, dyn.contact, (d_p, d_w))
        if n:
            self._last = (float(ph[-1]), float(force[-1]))
        return TwinBlock(
            t=dyn.t, torque=torque, speed=speed, mesh_phase=ph,
            mesh_frequency=series[1], force_dynamic=force, force_static=series[2],
            dynamic_factor=series[3], deflection=series[4], contact=dyn.contact,
            root_stress_pinion=series[5], root_stress_wheel=series[6],
            contact_stress=series[7],
            damage_pinion=d_p, damage_wheel=d_w,
            life_remaining_pinion=self.fatigue[0].life_remaining(),
            life_remaining_wheel=self.fatigue[1].life_remaining(),
            warnings=warnings, low_load=dyn.low_load)

    def _scratch(self, n):
        """
        Return reused buffers for n samples: tooth ids (2, n, 2) int64, pair stress (n, 2, 2).

        Both are internal to one advance (consumed by the fatigue counters, never returned):
        reusing them saves faulting in fresh pages every block.
        """
        if self._buffers is None or self._buffers[1].shape[0] < n:
            self._buffers = (np.empty((2, n, 2), dtype=np.int64), np.empty((n, 2, 2)))
        teeth, pairs = self._buffers
        return teeth[:, :n], pairs

    def _warnings(self, speed, contact, damage):
        """Update the active conditions; return the messages of those that just began."""
        texts = self.resonance.check(float(speed.sum()) / speed.size) if speed.size else ()
        sep = int(np.count_nonzero(contact != 1)) if contact.size else 0
        quiet = (texts, sep == 0, damage[0] < 1.0, damage[1] < 1.0)
        if quiet == self._quiet:
            return ()          # same resonance texts, no contact loss, no failure: no change
        self._quiet = quiet if sep == 0 and damage[0] < 1.0 and damage[1] < 1.0 else None
        now = {}
        for key, text in zip(sorted(self.resonance.active), texts):
            now[('resonance',) + key] = text
        if sep:
            now[('contact',)] = (f'contact loss: teeth off the drive flank for {sep} of '
                                 f'{contact.size} samples (backlash, t = {self.t:.4f} s)')
        for g, name in enumerate(('pinion', 'wheel')):
            if damage[g] >= 1.0:
                now[('damage', g)] = (f'fatigue: {name} tooth-root Miner damage '
                                      f'{damage[g]:.3g} >= 1 (failure predicted)')
        new = tuple(text for key, text in now.items() if key not in self._active)
        self._active = now
        return new

    # -- on demand ------------------------------------------------------------------------

    def von_mises(self, gear=0):
        """
        Return the von Mises field (V,) float32 Pa at the last sample, or None without a basis.

        Quasi-static field from the FE unit solutions scaled by the current dynamic mesh force.
        """
        if self.basis is None or self._last is None:
            return None
        phase, force = self._last
        return von_mises_field(self.gearset, self.basis, phase, force, gear)

    def campbell(self, speeds=None, harmonics=4):
        """Return the Campbell table (resonance.CampbellTable) over speeds (rad/s)."""
        if speeds is None:
            top = self.gearset.rating.speed * self.gearset.rating.max_speed_factor
            speeds = np.linspace(0.0, top, 301)
        return campbell(self.modes, self.gearset.pinion.teeth, speeds, harmonics)

    def damage_per_tooth(self):
        """Return the Miner damage of every tooth, (pinion (z1,), wheel (z2,))."""
        return tuple(f.damage_per_tooth() for f in self.fatigue)


def _all_finite(a):
    """Return True when every entry of the float array a is finite (one reduction)."""
    # A sum of finite values is finite unless it overflows (|values| ~ 1e300): then the
    # element-wise test decides.
    return math.isfinite(a.sum()) or bool(np.isfinite(a).all())


def _finite(a, fill=0.0):
    """Return a as float array with non-finite entries replaced by fill (last NaN guard)."""
    a = np.asarray(a, dtype=float)
    if _all_finite(a):
        return a
    return np.where(np.isfinite(a), a, fill)


@numba.njit(cache=True)
def _non_finite_mask(a0, a1, a2, a3, a4, a5, a6, a7):
    """Return a bit mask of which of the eight float arrays hold a non-finite value."""
    return (_has_non_finite(a0) | _has_non_finite(a1) << 1 | _has_non_finite(a2) << 2
            | _has_non_finite(a3) << 3 | _has_non_finite(a4) << 4 | _has_non_finite(a5) << 5
            | _has_non_finite(a6) << 6 | _has_non_finite(a7) << 7)


@numba.njit(cache=True)
def _has_non_finite(a):
    """Return 1 if the 1-D array a holds a NaN or Inf, else 0."""
    for k in range(a.shape[0]):
        if not math.isfinite(a[k]):
            return 1
    return 0


@numba.njit(cache=True)
def _pair_teeth(phase, phase0, cycle0, z1, z2, teeth1, teeth2):
    """
    Fill the tooth ids (K, 2) of pair 0 and pair 1 of both gears; return the last mesh cycle.

    Mesh cycle n starts where the phase wraps (drops by more than 0.5): pair 0 of cycle n is
    tooth n mod z, pair 1 tooth (n - 1) mod z.
    """
    cycle = cycle0
    prev = phase0
    # The ids change only at a wrap: keep them as counters instead of four divisions a sample.
    a1 = cycle % z1
    b1 = (cycle - 1) % z1
    a2 = cycle % z2
    b2 = (cycle - 1) % z2
    for k in range(phase.shape[0]):
        if phase[k] < prev - 0.5:
            cycle += 1
            b1 = a1
            b2 = a2
            a1 = a1 + 1 if a1 + 1 < z1 else 0
            a2 = a2 + 1 if a2 + 1 < z2 else 0
        prev = phase[k]
        teeth1[k, 0] = a1
        teeth1[k, 1] = b1
        teeth2[k, 0] = a2
        teeth2[k, 1] = b2
    return cycle
