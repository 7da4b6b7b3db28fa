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

Fast path: Twin.advance_windows(torque, speed, window) gives what the node publishes, the
window table of windows.window_values, bit-identical to advance + window_values and with the
same state afterwards, at a quarter of the cost (three compiled calls; bench/twin_fast.py);
pair models (stiffness_model ltca) have their own compiled pipeline (gear_twin.twin.pair_windows).
"""

from dataclasses import dataclass
import hashlib
import math

from gear_twin.model import fatigue as fatigue_module
from gear_twin.model import stress as stress_module
from gear_twin.model.dynamics import (_kernel, advance, build_model, DynamicsState,
                                      kernel_args, LOW_LOAD_FRACTION, ModalSet, SPEED_ARG,
                                      TORQUE_ARG)
from gear_twin.model.fatigue import (_damage_update, _rate_life, cycle_buffers, SNCurve,
                                     ToothDamage)
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.mesh_stiffness import basis_at_rated_load
from gear_twin.model.pair_stress import estimate_pairs, pair_stress_tables
from gear_twin.model.resonance import campbell, modes_of, ResonanceChecker
from gear_twin.model.stress import _estimate, estimate, make_tables, von_mises_field
from gear_twin.twin import windows as windows_module
from gear_twin.twin.windows import _window_table, LIFE_CLAMP, QUANTITIES, STATS
import numba
from numba.core import types
from numba.core.typing.typeof import typeof_impl
from numba.experimental import structref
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
    kink. The load shares are the basis's at the gear set's rated load (basis_at_rated_load).
    """
    geom = geom or pair_geometry(gearset)
    basis = basis_at_rated_load(gearset, basis, geom)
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
    instantaneous mesh force and there are no body modes. A basis built at another rating is
    used with its curve and load shares at this gear set's (``basis_at_rated_load``).
    """

    def __init__(self, gearset, basis=None, band=0.10, harmonics=4,
                 damage_time_constant=DAMAGE_RATE_TIME_CONSTANT):
        """Build the model, the stress tables, the fatigue counters and the resonance check."""
        self.gearset = gearset
        self.geom = pair_geometry(gearset)
        # the basis's curve and load shares at this gear set's rating (once, for every user)
        basis = basis_at_rated_load(gearset, basis, self.geom)
        self.basis = basis
        modal = None
        if basis is not None and gearset.model.n_modes > 0:
            modal = modal_set_from_basis(gearset, basis, self.geom)
        self.model = build_model(gearset, basis=basis, modal=modal, geom=self.geom)
        self.state = DynamicsState(self.model)
        self.tables = make_tables(gearset, basis, model=self.model, n_modes=self.model.n_modes)
        # Pair model (stiffness_model ltca): stress of each pair from its own load.
        self.pair_tables = None if self.model.pairs is None else pair_stress_tables(
            gearset, self.model, basis, self.geom)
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
        self._fast = None        # advance_windows workspace (_FastPath)
        self._stale_speed = None  # advance_windows: resonance texts still to make at this speed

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
        if self._stale_speed is not None:
            self._refresh_resonance_texts()
        return tuple(self._active.values())

    @property
    def active_keys(self):
        """
        Return the keys of the active conditions (cheap: no texts are built).

        ('resonance', mode, harmonic), ('contact',), ('damage', gear): equal keys mean the same
        conditions hold (only the numbers in their texts may have moved with the speed).
        """
        return tuple(self._active)

    def _refresh_resonance_texts(self):
        """Make the resonance texts advance_windows left for later (same keys, new speed)."""
        speed, self._stale_speed = self._stale_speed, None
        res = self.resonance
        texts = res.check(speed)
        now = {('resonance',) + key: text for key, text in zip(sorted(res.active), texts)}
        now.update((k, v) for k, v in self._active.items() if k[0] != 'resonance')
        self._active = now
        if self._quiet is not None:
            self._quiet = (texts,) + self._quiet[1:]
        if self._fast is not None and self._fast.res_active is not None:
            self._fast.res_active = res._active     # the same keys as before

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
        self._stale_speed = None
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
        if self.pair_tables is not None:
            return self._advance_pairs(torque, speed, dyn)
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

    def _advance_pairs(self, torque, speed, dyn):
        """Twin.advance after the pair-model dynamics: per-pair stress and tooth damage."""
        n = dyn.mesh_phase.size
        root, hertz, pairs = estimate_pairs(self.pair_tables, dyn.mesh_phase, dyn.pair_force,
                                            dyn.modal_q if self.pair_tables.n_modes else None)
        series = [dyn.force_dynamic, dyn.mesh_frequency, dyn.force_static, dyn.dynamic_factor,
                  dyn.deflection, root[:, 0], root[:, 1], hertz]
        bad = _non_finite_mask(*series)
        if bad:
            for i in range(len(series)):
                if bad & (1 << i):
                    series[i] = _finite(series[i], 1.0 if i == 3 else 0.0)
        force = series[0]
        # Tooth of slot j in mesh cycle n: pair m = n + tooth_offset[j] (pinion m mod z1, wheel
        # m mod z2). Slots are fed two per row (an odd count padded with a NaN slot, which
        # the counter skips): each tooth is in one slot per sample, so its history stays in
        # time order.
        m = dyn.mesh_cycle[:, None] + self.pair_tables.tooth_offset[None, :]
        nj = m.shape[1]
        pad = nj % 2
        z1, z2 = self._teeth
        if n:
            self._cycle = int(dyn.mesh_cycle[-1])
        duration = n * self.dt
        damage = []
        for g, z in enumerate((z1, z2)):
            teeth = np.mod(m, z)
            stress = pairs[:, :, g]
            if pad:
                teeth = np.concatenate([teeth, teeth[:, :1]], axis=1)
                stress = np.concatenate([stress, np.full((n, 1), np.nan)], axis=1)
            damage.append(self.fatigue[g].update(teeth.reshape(-1, 2), stress.reshape(-1, 2),
                                                 duration))
        warnings = self._warnings(speed, dyn.contact, tuple(damage))
        if n:
            self._last = (float(dyn.mesh_phase[-1]), float(force[-1]))
        return TwinBlock(
            t=dyn.t, torque=torque, speed=speed, mesh_phase=dyn.mesh_phase,
            mesh_frequency=series[1], force_dynamic=force, force_static=series[2],
            dynamic_factor=series[3], deflection=series[4], contact=dyn.contact,
            root_stress_pinion=series[5], root_stress_wheel=series[6],
            contact_stress=series[7], damage_pinion=damage[0], damage_wheel=damage[1],
            life_remaining_pinion=self.fatigue[0].life_remaining(),
            life_remaining_wheel=self.fatigue[1].life_remaining(),
            warnings=warnings, low_load=dyn.low_load)

    def advance_windows(self, torque, speed, window):
        """
        Advance like advance(torque, speed) and return only the window table of the block.

        torque (N m) and speed (rad/s, >= 0): 1-D arrays of n = k window samples on the
        internal grid (k >= 1 whole output windows of window steps). Returns a WindowResult:
        values (k, len(QUANTITIES), len(STATS)) = windows.window_values(block, k) of the
        TwinBlock advance would have returned, low_load / contact_loss (k,) bool (any sample
        of the window with |F_s| < 1 % of rated / off the drive flank) and warnings (as
        TwinBlock.warnings). All three arrays are new for every call. The twin's state
        afterwards is that of advance, so the two can be interleaved freely.

        Three compiled calls and no per-block allocation besides the results: the input
        check, the dynamics kernel itself (the same compiled code advance runs: dynamics._kernel,
        or pair_kernel for a pair model) and one pipeline for the stress estimate, tooth ids,
        both fatigue updates, the warning inputs and the window statistics (for a pair model
        pair_windows._pair_windows: per-pair stress, damage per tooth); advance +
        window_values stays the reference, reproduced bit for bit. Raises ValueError for bad
        shapes, a window that does not divide the block, non-finite or negative-speed input,
        without touching the state.
        """
        torque = np.ascontiguousarray(torque, dtype=np.float64)
        speed = np.ascontiguousarray(speed, dtype=np.float64)
        if torque.ndim != 1 or torque.shape != speed.shape:
            raise ValueError(f'Twin.advance_windows: torque {torque.shape} and speed'
                             f' {speed.shape} must be 1-D of the same length')
        n = torque.shape[0]
        if type(window) is not int:
            window = _window_steps(window)
        if window < 1 or n < window or n % window:
            raise ValueError(f'Twin.advance_windows: {n} samples are not k >= 1 whole windows'
                             f' of {window} steps')
        # The compiled entry points below take exactly these types: writable, aligned.
        flags = torque.flags
        if not (flags.writeable and flags.aligned):
            torque = torque.copy()
        flags = speed.flags
        if not (flags.writeable and flags.aligned):
            speed = speed.copy()
        fast = self._fast
        if (fast is None or fast.n < n or fast.state is not self.state
                or fast.model is not self.model or fast.resonance is not self.resonance
                or fast.fatigue is not self.fatigue
                or fast.tables is not (self.tables if self.pair_tables is None
                                       else self.pair_tables)):
            # Grow by doubling, so a slowly growing block size reallocates only a few times.
            cap = n if fast is None else max(n, 2 * fast.n if fast.n < n else fast.n)
            if self.pair_tables is None:
                fast = self._fast = _FastPath(self, cap)
            else:
                # The pair model's own pipeline (per-pair stress, damage per tooth).
                from gear_twin.twin.pair_windows import PairFastPath
                fast = self._fast = PairFastPath(self, cap)
        fp, fw = self.fatigue
        if fast.block_key != (n, fp.time_constant, fw.time_constant):
            fast.set_block(n, self.dt, self.fatigue)
        smin = fast.check(torque, speed, fast.st, fast.block)
        if not smin >= 0.0:
            if smin != smin:
                raise ValueError('Twin.advance_windows: torque and speed must be finite')
            raise ValueError(f'Twin.advance_windows: speed = {smin:g} rad/s: allowed [0, inf)')
        fast.run_kernel(torque, speed)
        k = n // window
        values = np.empty((k, _N_QUANTITIES, _N_STATS))
        low = np.empty(k, dtype=np.bool_)
        loss = np.empty(k, dtype=np.bool_)
        res = self.resonance
        band, harmonics = float(res.band), int(res.harmonics)
        if fast.post(fast.ws, torque, speed, window, values, low, loss, self._cycle, band,
                     harmonics):
            raise ValueError('ToothDamage.update: tooth id outside [0, teeth)')
        d_p, d_w, lph, lf, mean = fast.out.tolist()
        self._cycle, sep, hit, changed = fast.iout.tolist()
        self._last = (lph, lf)
        if (not changed and sep == 0 and d_p < 1.0 and d_w < 1.0 and self._quiet is not None
                and res._active is fast.res_active):
            # The same resonances as the last block and nothing else active: no warning can
            # begin (TwinBlock.warnings is ()); the texts, whose numbers follow the speed,
            # are made when asked for (active_warnings), exactly as check(mean) makes them.
            self._stale_speed = mean if hit else None
            warnings = ()
        else:
            if hit:
                texts = res.check(mean)
            else:
                texts = ()
                res._active = _NO_KEYS   # what check(mean) leaves without a hit
            warnings = self._warning_update(texts, sep, n, (d_p, d_w))
            fast.res_active = res._active
        return WindowResult(values, low, loss, warnings)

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
        return self._warning_update(texts, sep, contact.size, damage)

    def _warning_update(self, texts, sep, n, damage):
        """
        Update the active conditions from this block's findings; return those that just began.

        texts: the resonance warnings at the block's mean speed (resonance.check already
        called), sep: samples of the n off the drive flank, damage: (pinion, wheel).
        """
        self._stale_speed = None
        quiet = (texts, sep == 0, damage[0] < 1.0, damage[1] < 1.0)
        if quiet == self._quiet:
            return ()          # same resonance texts, no contact loss, no failure: no change
        self._quiet = quiet if sep == 0 and damage[0] < 1.0 and damage[1] < 1.0 else None
        now = {}
        for key, text in zip(sorted(self.resonance.active), texts):
            now[('resonance',) + key] = text
        if sep:
            now[('contact',)] = (f'contact loss: teeth off the drive flank for {sep} of '
                                 f'{n} samples (backlash, t = {self.t:.4f} s)')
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


# ---------------------------------------------------------------------------------------------
# Fast path: Twin.advance_windows in one compiled call

_N_QUANTITIES = len(QUANTITIES)
_N_STATS = len(STATS)
_NO_KEYS = frozenset()


def _window_steps(window):
    """Return window as int if it is a whole number of steps, else raise ValueError."""
    try:
        w = int(window)
    except (TypeError, ValueError):
        w = None
    if w is None or w != window:
        raise ValueError(f'Twin.advance_windows: window = {window!r} must be a whole number'
                         ' of steps')
    return w


class WindowResult:
    """
    What Twin.advance_windows returns for k output windows (arrays new for every call).

    values (k, len(QUANTITIES), len(STATS)) float64: windows.window_values of the block;
    low_load (k,) bool: a sample of the window had |F_s| < 1 % of rated; contact_loss (k,)
    bool: a sample of the window was off the drive flank; warnings: tuple of str, the
    conditions that began in this block (TwinBlock.warnings).
    """

    __slots__ = ('values', 'low_load', 'contact_loss', 'warnings')

    def __init__(self, values, low_load, contact_loss, warnings):
        """Hold the results."""
        self.values = values
        self.low_load = low_load
        self.contact_loss = contact_loss
        self.warnings = warnings

    def __len__(self):
        """Return the number of windows."""
        return int(self.values.shape[0])


@structref.register
class _WorkspaceType(types.StructRef):
    """Numba type of _Workspace."""

    def preprocess_fields(self, fields):
        """Drop literal types: the fields hold values."""
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class _Workspace(structref.StructRefProxy):
    """Everything the compiled fast path reads or writes, as one argument (cheap dispatch)."""


#: Fields of _Workspace, in _FastPath order: the dynamics outputs (dynamics._kernel writes
#: them), the stress tables and outputs, the series and tooth ids, the two ToothDamage
#: counters (their own arrays, updated in place) with their rate/damage, the resonance modes,
#: the block constants (duration, decay factors, phase before the block) and the outputs.
_FIELDS = (
    'dyn_out', 'contact', 'modal_q', 'rb1', 'low_force', 'split', 'n_a', 'n_b', 'table', 'psi',
    'pairs', 'root', 'hertz', 'series', 'low', 'z1', 'z2', 'teeth1', 'teeth2',
    'stack_p', 'depth_p', 'cand_p', 'dir_p', 'started_p', 'touched_p', 'closed_p', 'cycles_p',
    'residue_p', 'sn_p', 'scal_p', 'prefix_p', 'valid_p', 'och_p', 'orng_p', 'omax_p',
    'stack_w', 'depth_w', 'cand_w', 'dir_w', 'started_w', 'touched_w', 'closed_w', 'cycles_w',
    'residue_w', 'sn_w', 'scal_w', 'prefix_w', 'valid_w', 'och_w', 'orng_w', 'omax_w',
    'res_freq', 'res_teeth', 'res_keys', 'life_clamp', 'block', 'scalars', 'out', 'iout')

structref.define_proxy(_Workspace, _WorkspaceType, list(_FIELDS))


@typeof_impl.register(_Workspace)
def _typeof_workspace(val, c):
    """Return the numba type of a _Workspace directly (the generic path tries a buffer)."""
    return val._type


@numba.njit(cache=True)
def _new_workspace(fields):
    """Return a _Workspace of the fields (tuple in _FIELDS order); compiled once, cached."""
    return _Workspace(*fields)


class _FastPath:
    """
    The workspace of Twin.advance_windows for blocks of up to n samples.

    kargs: the arguments of dynamics._kernel exactly as dynamics.advance passes them
    (dynamics.kernel_args: the model's tables, preallocated scratch, the DynamicsState's own
    state arrays, which the kernel updates in place; torque and speed, slots TORQUE_ARG and
    SPEED_ARG, are set per call). ws: the pipeline's _Workspace. Per-sample buffers are n long
    and rebuilt only when a longer block comes; the fatigue arrays are Twin.fatigue's own
    (shared, not copied).
    """

    def __init__(self, twin, n):
        """Build the workspace of twin for blocks of up to n samples."""
        model, tab, state = twin.model, twin.tables, twin.state
        nm = model.n_modes
        self.n = n
        self.block_key = None         # (n, time constants) the block constants are for
        self.model, self.tables, self.state = model, tab, state
        self.fatigue, self.resonance = twin.fatigue, twin.resonance
        self.res_active = None        # resonance._active when ws.res_keys last mirrored it
        self.st = state._st
        dyn_out = np.zeros((7, n))
        contact = np.zeros(n, dtype=np.int8)
        modal_q = np.zeros((n, nm))
        x = np.zeros(1)
        self.kargs = kernel_args(model, state, x, x, dyn_out, contact, modal_q)
        self.block = np.zeros(4)      # duration, decay factor pinion, wheel; phase before
        self.out = np.zeros(5)        # d_p, d_w, last phase, last force, mean speed
        # cycle, contact-loss samples, resonance hit, resonance keys changed
        self.iout = np.zeros(4, dtype=np.int64)
        counters = []
        for f in twin.fatigue:
            rc = f._counter
            counters += [rc._stack, rc._depth, rc._cand, rc._dir, rc._started, f._touched,
                         f.closed, f.cycles, f._residue, f._sn, f._scal, f._prefix, f._valid,
                         *cycle_buffers(n, f.teeth)]
        res = twin.resonance
        fields = (
            dyn_out, contact, modal_q, model.base_radius_pinion,
            LOW_LOAD_FRACTION * model.rated_force, tab.phase_split, int(tab.n_a), int(tab.n_b),
            tab.table, np.ascontiguousarray(tab.modal_stress), np.zeros((n, 2, 2)),
            np.zeros((n, 2)), np.zeros(n), np.zeros((8, n)), np.zeros(n, dtype=np.bool_),
            int(twin._teeth[0]), int(twin._teeth[1]), np.zeros((n, 2), dtype=np.int64),
            np.zeros((n, 2), dtype=np.int64),
            *counters,
            np.ascontiguousarray(res._freq, dtype=np.float64), int(res.teeth),
            np.zeros((_MAX_HARMONICS, max(res._freq.size, 1)), dtype=np.bool_), LIFE_CLAMP,
            self.block, np.zeros(4), self.out, self.iout)
        assert len(fields) == len(_FIELDS)
        self.fields = dict(zip(_FIELDS, fields))     # the same objects, for inspection
        self.ws = _new_workspace(fields)
        # The compiled entry points of the three calls for exactly these argument types (the
        # dispatchers' own code, loaded from their caches): calling them directly skips the
        # per-argument type resolution (~2 us a block for ~70 arguments, measured).
        # advance_windows passes only these types (float64 C writable aligned inputs, new
        # result arrays, int window/cycle/harmonics, float band).
        self.kernel = _kernel.compile(tuple(numba.typeof(a) for a in self.kargs))
        self.check = _check_block.compile(
            tuple(numba.typeof(a) for a in (x, x, self.st, self.block)))
        self.post = _advance_windows.compile(tuple(numba.typeof(a) for a in (
            self.ws, x, x, 1, np.zeros((1, _N_QUANTITIES, _N_STATS)),
            np.zeros(1, dtype=np.bool_), np.zeros(1, dtype=np.bool_), 0, 0.1, 1)))
        self.kargs[TORQUE_ARG] = self.kargs[SPEED_ARG] = None

    def set_block(self, n, dt, fatigue):
        """Set the fatigue step constants for blocks of n samples (as ToothDamage.update)."""
        duration = n * dt
        self.block[0] = duration
        for g, f in enumerate(fatigue):
            self.block[1 + g] = 1.0 - math.exp(-duration / f.time_constant)
        self.block_key = (n, fatigue[0].time_constant, fatigue[1].time_constant)

    def run_kernel(self, torque, speed):
        """Run dynamics._kernel on the block (state arrays updated in place)."""
        ka = self.kargs
        ka[TORQUE_ARG] = torque
        ka[SPEED_ARG] = speed
        self.kernel(*ka)


@numba.njit(cache=True, nogil=True)
def _check_block(torque, speed, st, block):
    """
    Return the least speed, or NaN for non-finite input (then nothing is changed).

    When the input is good: the held samples of a first block (NaN in st[4], st[5]) become
    the first samples, as dynamics.advance does, and block[3] keeps the phase before.
    """
    smin = math.inf
    for k in range(torque.shape[0]):
        if not (math.isfinite(torque[k]) and math.isfinite(speed[k])):
            return math.nan
        if speed[k] < smin:
            smin = speed[k]
    if smin >= 0.0:
        if math.isnan(st[4]):
            st[4] = torque[0]
        if math.isnan(st[5]):
            st[5] = speed[0]
        block[3] = st[1]
    return smin


@numba.njit(cache=True, nogil=True)
def _advance_windows(ws, torque, speed, window, values, low_w, loss_w, cycle, band,
                     harmonics):
    """
    Twin.advance after the dynamics, + window_values, in one call; return 0 (3: bad tooth).

    dynamics._kernel has filled ws.dyn_out, contact, modal_q. Results: ws.out (d_p, d_w,
    last phase, last force, mean speed), ws.iout (mesh cycle, contact-loss samples, resonance
    hit), the fatigue counters and scal_p / scal_w (rate, damage) in place, values, low_w,
    loss_w.
    """
    n = torque.shape[0]
    dyn = ws.dyn_out
    # dynamics._block: static force, low load, dynamic factor.
    ser = ws.series
    low = ws.low
    rb1 = ws.rb1
    thr = ws.low_force
    for k in range(n):
        fs = torque[k] / rb1
        lo = abs(fs) < thr
        low[k] = lo
        ser[0, k] = dyn[5, k]
        ser[1, k] = fs
        ser[2, k] = 1.0 if lo else dyn[5, k] / fs
        ser[6, k] = dyn[2, k]
        ser[7, k] = dyn[3, k]
    pairs = ws.pairs[:n]
    root = ws.root
    hertz = ws.hertz
    _estimate(dyn[1, :n], dyn[5, :n], ws.modal_q[:n], ws.split, ws.n_a, ws.n_b, ws.table,
              ws.psi, pairs, root[:n], hertz[:n])
    for k in range(n):
        ser[3, k] = root[k, 0]
        ser[4, k] = root[k, 1]
        ser[5, k] = hertz[k]
    # Last NaN guard (Twin.advance's _finite): dynamic factor 1.0, the rest 0.0.
    for q in range(8):
        fill = 1.0 if q == 2 else 0.0
        for k in range(n):
            if not math.isfinite(ser[q, k]):
                ser[q, k] = fill
    teeth1 = ws.teeth1[:n]
    teeth2 = ws.teeth2[:n]
    blk = ws.block
    cycle = _pair_teeth(dyn[1, :n], blk[3], cycle, ws.z1, ws.z2, teeth1, teeth2)
    d_p = _damage_update(teeth1, pairs[:, :, 0], ws.stack_p, ws.depth_p, ws.cand_p, ws.dir_p,
                         ws.started_p, ws.touched_p, ws.closed_p, ws.cycles_p, ws.residue_p,
                         ws.sn_p, ws.prefix_p, ws.valid_p, ws.och_p, ws.orng_p, ws.omax_p)
    if d_p < 0.0:
        return 3
    d_w = _damage_update(teeth2, pairs[:, :, 1], ws.stack_w, ws.depth_w, ws.cand_w, ws.dir_w,
                         ws.started_w, ws.touched_w, ws.closed_w, ws.cycles_w, ws.residue_w,
                         ws.sn_w, ws.prefix_w, ws.valid_w, ws.och_w, ws.orng_w, ws.omax_w)
    if d_w < 0.0:
        return 3
    # ToothDamage.update's smoothed rate and life_remaining (Python's max(x, 0.0) semantics).
    sp = ws.scal_p
    sw = ws.scal_w
    rate_p, life_p = _rate_life(d_p, sp[1], sp[0], blk[0], blk[1])
    rate_w, life_w = _rate_life(d_w, sw[1], sw[0], blk[0], blk[2])
    sp[0] = rate_p
    sp[1] = d_p
    sw[0] = rate_w
    sw[1] = d_w
    # Warning inputs: mean speed as numpy sums it, resonance hit, contact-loss samples.
    mean = _numpy_sum(speed, n) / n
    hit, changed = _resonance_keys(mean, ws.res_teeth, ws.res_freq, harmonics, band,
                                   ws.res_keys)
    cont = ws.contact
    sep = 0
    for k in range(n):
        if cont[k] != 1:
            sep += 1
    # Window table and flags.
    sc = ws.scalars
    sc[0] = d_p
    sc[1] = d_w
    sc[2] = life_p
    sc[3] = life_w
    _window_table(values, window, ser, torque, speed, sc, ws.life_clamp)
    for w in range(n // window):
        a = False
        b = False
        for k in range(w * window, (w + 1) * window):
            a = a or low[k]
            b = b or cont[k] != 1
        low_w[w] = a
        loss_w[w] = b
    out = ws.out
    out[0] = d_p
    out[1] = d_w
    out[2] = dyn[1, n - 1]
    out[3] = ser[0, n - 1]
    out[4] = mean
    iout = ws.iout
    iout[0] = cycle
    iout[1] = sep
    iout[2] = 1 if hit else 0
    iout[3] = 1 if changed else 0
    return 0


def _cache_depends_on(dispatcher, *modules):
    """
    Make dispatcher's on-disk cache stale when the source of any of modules changes.

    numba only watches the file that defines a function, but _advance_windows's cached code
    contains compiled copies of _estimate, _damage_update and _window_table from other files:
    without this an edit there would keep running the old code here. Private numba API
    (IndexDataCacheFile._source_stamp): on another numba version this does nothing and the
    test suite (bit-for-bit against advance) is the guard.
    """
    cache_file = getattr(getattr(dispatcher, '_cache', None), '_cache_file', None)
    if cache_file is None or not hasattr(cache_file, '_source_stamp'):
        return
    digest = hashlib.sha256()
    for mod in modules:
        with open(mod.__file__, 'rb') as fh:
            digest.update(fh.read())
    cache_file._source_stamp = (cache_file._source_stamp, digest.hexdigest())


@numba.njit(cache=True, nogil=True)
def _numpy_sum(a, n):
    """
    Return the sum of a[:n] in numpy's pairwise order (bit-identical to a[:n].sum()).

    numpy halves blocks above 128 values (at a multiple of 8) and sums each block of up to
    128 with eight interleaved partial sums. The halving is walked with an explicit stack:
    a cached recursive numba function crashes when another function calls it.
    """
    if n <= 128:
        return _pairwise_block(a, 0, n)
    los = np.empty(64, dtype=np.int64)
    ns = np.empty(64, dtype=np.int64)
    stage = np.empty(64, dtype=np.int64)
    left = np.empty(64)
    top = 0
    los[0] = 0
    ns[0] = n
    stage[0] = 0
    ret = 0.0
    while top >= 0:
        m = ns[top]
        if m <= 128:
            ret = _pairwise_block(a, los[top], m)
            top -= 1
            continue
        h = m // 2
        h -= h % 8
        if stage[top] == 0:          # sum the first half
            stage[top] = 1
            top += 1
            los[top] = los[top - 1]
            ns[top] = h
            stage[top] = 0
        elif stage[top] == 1:        # first half in ret: sum the second
            left[top] = ret
            stage[top] = 2
            top += 1
            los[top] = los[top - 1] + h
            ns[top] = m - h
            stage[top] = 0
        else:                        # both halves done
            ret = left[top] + ret
            top -= 1
    return ret


@numba.njit(cache=True, nogil=True)
def _pairwise_block(a, lo, n):
    """Return numpy's pairwise sum of a[lo:lo + n] for n <= 128 (one unrolled block)."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0 = a[lo]
    r1 = a[lo + 1]
    r2 = a[lo + 2]
    r3 = a[lo + 3]
    r4 = a[lo + 4]
    r5 = a[lo + 5]
    r6 = a[lo + 6]
    r7 = a[lo + 7]
    i = 8
    while i < n - n % 8:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


#: Harmonics the compiled resonance check handles (ResonanceChecker default 4); beyond it
#: advance_windows asks ResonanceChecker.check every block.
_MAX_HARMONICS = 8


@numba.njit(cache=True, nogil=True)
def _resonance_keys(speed, teeth, freq, harmonics, band, keys):
    """
    Return (any hit, hit set changed) of ResonanceChecker.check(speed), same arithmetic.

    keys (_MAX_HARMONICS, modes) bool: the hit set of the previous call, replaced by this
    one's (harmonic h - 1, mode m).
    """
    if harmonics > keys.shape[0]:
        return True, True            # not mirrored here: ask ResonanceChecker.check
    f_z = teeth * abs(speed) / (2.0 * math.pi)
    ok = math.isfinite(f_z) and f_z > 0.0
    hit = False
    changed = False
    for h in range(1, keys.shape[0] + 1):
        for m in range(freq.shape[0]):
            now = ok and h <= harmonics and abs(h * f_z / freq[m] - 1.0) <= band
            if now != keys[h - 1, m]:
                changed = True
                keys[h - 1, m] = now
            hit = hit or now
    return hit, changed


_cache_depends_on(_advance_windows, fatigue_module, stress_module, windows_module)
