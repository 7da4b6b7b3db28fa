"""
Compiled window pipeline of the pair model: Twin.advance_windows for a PairTable model.

The pair model (stiffness_model ``ltca``) publishes what the single-stiffness fast path of
gear_twin.twin.twin publishes, from its own per-pair results: the pair kernel
(model/pair_kernel.py), then in one compiled call the per-pair root and Hertz stress
(pair_stress._estimate_pairs), the tooth of every slot (pair m = mesh cycle +
tooth_offset[j]), the damage of each tooth (fatigue._damage_update, slots fed two per row as
Twin.advance feeds them), the remaining life, the warning inputs and the window statistics
(windows._window_table). The same compiled functions on the same numbers as Twin.advance +
windows.window_values: bit-identical results (test/test_pair_windows.py), without the
per-sample Python of that path. No ROS imports.
"""

import math

from gear_twin.model import fatigue as fatigue_module
from gear_twin.model import pair_stress as pair_stress_module
from gear_twin.model.dynamics import (LOW_LOAD_FRACTION, pair_kernel_args, PAIR_SPEED_ARG,
                                      PAIR_TORQUE_ARG)
from gear_twin.model.fatigue import _damage_update, _rate_life, cycle_buffers
from gear_twin.model.pair_kernel import pair_kernel
from gear_twin.model.pair_stress import _estimate_pairs
from gear_twin.twin import windows as windows_module
from gear_twin.twin.twin import (_cache_depends_on, _check_block, _MAX_HARMONICS, _numpy_sum,
                                 _resonance_keys)
from gear_twin.twin.windows import _window_table, LIFE_CLAMP, QUANTITIES, STATS
import numba
from numba.core import types
from numba.core.typing.typeof import typeof_impl
from numba.experimental import structref
import numpy as np


@structref.register
class _PairWorkspaceType(types.StructRef):
    """Numba type of _PairWorkspace."""

    def preprocess_fields(self, fields):
        """Drop literal types: the fields hold values."""
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class _PairWorkspace(structref.StructRefProxy):
    """Everything the compiled pair pipeline reads or writes, as one argument."""


#: Fields of _PairWorkspace: the pair kernel's outputs, the per-pair stress tables
#: (pair_stress.PairStressTables) and outputs, the series, the tooth ids and stresses as the
#: fatigue counters are fed (rows of two slots), the two ToothDamage counters (their own
#: arrays, updated in place), the resonance modes, block constants and outputs.
_FIELDS = (
    'dyn_out', 'pair_out', 'contact', 'modal_q', 'rb1', 'low_force',
    'cph', 'position', 'tooth_offset', 's_unit', 'root_unit', 's_hertz', 'hertz_unit',
    's_modal', 'static_modal', 'modal_stress', 'pairs', 'root', 'hertz', 'series', 'low',
    'z1', 'z2', 'teeth1', 'teeth2', 'stress1', 'stress2',
    'stack_p', 'depth_p', 'cand_p', 'dir_p', 'started_p', 'touched_p', 'closed_p', 'cycles_p',
    'residue_p', 'sn_p', 'scal_p', 'prefix_p', 'valid_p', 'och_p', 'orng_p', 'omax_p',
    'stack_w', 'depth_w', 'cand_w', 'dir_w', 'started_w', 'touched_w', 'closed_w', 'cycles_w',
    'residue_w', 'sn_w', 'scal_w', 'prefix_w', 'valid_w', 'och_w', 'orng_w', 'omax_w',
    'res_freq', 'res_teeth', 'res_keys', 'life_clamp', 'block', 'scalars', 'out', 'iout')

structref.define_proxy(_PairWorkspace, _PairWorkspaceType, list(_FIELDS))


@typeof_impl.register(_PairWorkspace)
def _typeof_workspace(val, c):
    """Return the numba type of a _PairWorkspace directly (the generic path tries a buffer)."""
    return val._type


@numba.njit(cache=True)
def _new_workspace(fields):
    """Return a _PairWorkspace of the fields (tuple in _FIELDS order); compiled once, cached."""
    return _PairWorkspace(*fields)


class PairFastPath:
    """
    The workspace of Twin.advance_windows for a pair model and blocks of up to n samples.

    kargs: the pair kernel's arguments as dynamics.advance passes them (the model's tables,
    the DynamicsState's own arrays, scratch made once; torque and speed set per call). ws: the
    pipeline's _PairWorkspace; the fatigue arrays are Twin.fatigue's own (shared, not copied).
    Same attributes as twin._FastPath where Twin.advance_windows reads them (st, block, out,
    iout, kernel, check, post, res_active, block_key, set_block).
    """

    def __init__(self, twin, n):
        """Build the workspace of twin (a pair model) for blocks of up to n samples."""
        model, tab, state = twin.model, twin.pair_tables, twin.state
        nm, nj = model.n_modes, model.pairs.n_slots
        self.n = n
        self.block_key = None
        self.model, self.tables, self.state = model, tab, state
        self.fatigue, self.resonance = twin.fatigue, twin.resonance
        self.res_active = None
        self.st = state._st
        dyn_out = np.zeros((8, n))
        pair_out = np.zeros((n, nj))
        contact = np.zeros(n, dtype=np.int8)
        modal_q = np.zeros((n, nm))
        x = np.zeros(1)
        self.kargs = pair_kernel_args(model, state, x, x, dyn_out, pair_out, contact, modal_q)
        # Rows of two slots per sample (an odd slot count padded with a NaN slot, which the
        # counter skips), as Twin.advance feeds ToothDamage.update.
        rows = n * ((nj + 1) // 2)
        self.block = np.zeros(4)      # duration, decay factor pinion, wheel; phase before
        self.out = np.zeros(5)        # d_p, d_w, last phase, last force, mean speed
        self.iout = np.zeros(4, dtype=np.int64)
        counters = []
        for f in twin.fatigue:
            rc = f._counter
            counters += [rc._stack, rc._depth, rc._cand, rc._dir, rc._started, f._touched,
                         f.closed, f.cycles, f._residue, f._sn, f._scal, f._prefix, f._valid,
                         *cycle_buffers(rows, f.teeth)]
        res = twin.resonance
        c = np.ascontiguousarray
        fields = (
            dyn_out, pair_out, contact, modal_q, model.base_radius_pinion,
            LOW_LOAD_FRACTION * model.rated_force, tab.cph, tab.position,
            c(tab.tooth_offset, dtype=np.int64), tab.s_unit, tab.root_unit, tab.s_hertz,
            tab.hertz_unit, tab.s_modal, tab.static_modal, tab.modal_stress,
            np.zeros((n, nj, 2)), np.zeros((n, 2)), np.zeros(n), np.zeros((8, n)),
            np.zeros(n, dtype=np.bool_), int(twin._teeth[0]), int(twin._teeth[1]),
            np.zeros((rows, 2), dtype=np.int64), np.zeros((rows, 2), dtype=np.int64),
            np.zeros((rows, 2)), np.zeros((rows, 2)),
            *counters,
            c(res._freq, dtype=np.float64), int(res.teeth),
            np.zeros((_MAX_HARMONICS, max(res._freq.size, 1)), dtype=np.bool_), LIFE_CLAMP,
            self.block, np.zeros(4), self.out, self.iout)
        assert len(fields) == len(_FIELDS)
        self.fields = dict(zip(_FIELDS, fields))
        self.ws = _new_workspace(fields)
        # Compiled entry points for exactly these argument types (skips the dispatchers'
        # per-call type resolution, as twin._FastPath does).
        self.kernel = pair_kernel.compile(tuple(numba.typeof(a) for a in self.kargs))
        self.check = _check_block.compile(
            tuple(numba.typeof(a) for a in (x, x, self.st, self.block)))
        self.post = _pair_windows.compile(tuple(numba.typeof(a) for a in (
            self.ws, x, x, 1, np.zeros((1, len(QUANTITIES), len(STATS))),
            np.zeros(1, dtype=np.bool_), np.zeros(1, dtype=np.bool_), 0, 0.1, 1)))
        self.kargs[PAIR_TORQUE_ARG] = self.kargs[PAIR_SPEED_ARG] = None

    def set_block(self, n, dt, fatigue):
        """Set the fatigue step constants for blocks of n samples (as ToothDamage.update)."""
        duration = n * dt
        self.block[0] = duration
        for g, f in enumerate(fatigue):
            self.block[1 + g] = 1.0 - math.exp(-duration / f.time_constant)
        self.block_key = (n, fatigue[0].time_constant, fatigue[1].time_constant)

    def run_kernel(self, torque, speed):
        """Run the pair kernel on the block (state arrays updated in place)."""
        ka = self.kargs
        ka[PAIR_TORQUE_ARG] = torque
        ka[PAIR_SPEED_ARG] = speed
        self.kernel(*ka)


@numba.njit(cache=True, nogil=True)
def _pair_windows(ws, torque, speed, window, values, low_w, loss_w, cycle, band, harmonics):
    """
    Twin.advance (pair model) after the pair kernel, + window_values; return 0 (3: bad tooth).

    The pair kernel has filled ws.dyn_out, pair_out, contact, modal_q. Results as
    twin._advance_windows: ws.out (d_p, d_w, last phase, last force, mean speed), ws.iout
    (mesh cycle, contact-loss samples, resonance hit, keys changed), the fatigue counters in
    place, values, low_w, loss_w. cycle is not used (the kernel counts the mesh cycles).
    """
    n = torque.shape[0]
    dyn = ws.dyn_out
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
    pairs = ws.pairs
    root = ws.root
    hertz = ws.hertz
    _estimate_pairs(dyn[1, :n], ws.pair_out[:n], ws.modal_q[:n], ws.cph, ws.position,
                    ws.s_unit, ws.root_unit, ws.s_hertz, ws.hertz_unit, ws.s_modal,
                    ws.static_modal, ws.modal_stress, pairs[:n], root[:n], hertz[:n])
    for k in range(n):
        ser[3, k] = root[k, 0]
        ser[4, k] = root[k, 1]
        ser[5, k] = hertz[k]
    for q in range(8):
        fill = 1.0 if q == 2 else 0.0
        for k in range(n):
            if not math.isfinite(ser[q, k]):
                ser[q, k] = fill
    # Tooth of slot j in mesh cycle m: pair m + tooth_offset[j]; two slots per row.
    off = ws.tooth_offset
    nj = off.shape[0]
    per = (nj + 1) // 2
    z1 = ws.z1
    z2 = ws.z2
    t1 = ws.teeth1
    t2 = ws.teeth2
    s1 = ws.stress1
    s2 = ws.stress2
    for k in range(n):
        mc = int(dyn[7, k])
        for j in range(2 * per):
            jj = j if j < nj else 0
            row = k * per + j // 2
            col = j % 2
            m = mc + off[jj]
            t1[row, col] = m % z1
            t2[row, col] = m % z2
            if j < nj:
                s1[row, col] = pairs[k, j, 0]
                s2[row, col] = pairs[k, j, 1]
            else:
                s1[row, col] = math.nan
                s2[row, col] = math.nan
    rows = n * per
    d_p = _damage_update(t1[:rows], s1[:rows], ws.stack_p, ws.depth_p, ws.cand_p, ws.dir_p,
                         ws.started_p, ws.touched_p, ws.closed_p, ws.cycles_p, ws.residue_p,
                         ws.sn_p, ws.prefix_p, ws.valid_p, ws.och_p, ws.orng_p, ws.omax_p)
    if d_p < 0.0:
        return 3
    d_w = _damage_update(t2[:rows], s2[:rows], ws.stack_w, ws.depth_w, ws.cand_w, ws.dir_w,
                         ws.started_w, ws.touched_w, ws.closed_w, ws.cycles_w, ws.residue_w,
                         ws.sn_w, ws.prefix_w, ws.valid_w, ws.och_w, ws.orng_w, ws.omax_w)
    if d_w < 0.0:
        return 3
    blk = ws.block
    sp = ws.scal_p
    sw = ws.scal_w
    rate_p, life_p = _rate_life(d_p, sp[1], sp[0], blk[0], blk[1])
    rate_w, life_w = _rate_life(d_w, sw[1], sw[0], blk[0], blk[2])
    sp[0] = rate_p
    sp[1] = d_p
    sw[0] = rate_w
    sw[1] = d_w
    mean = _numpy_sum(speed, n) / n
    hit, changed = _resonance_keys(mean, ws.res_teeth, ws.res_freq, harmonics, band,
                                   ws.res_keys)
    cont = ws.contact
    sep = 0
    for k in range(n):
        if cont[k] != 1:
            sep += 1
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
    iout[0] = int(dyn[7, n - 1])
    iout[1] = sep
    iout[2] = 1 if hit else 0
    iout[3] = 1 if changed else 0
    return 0


_cache_depends_on(_pair_windows, fatigue_module, pair_stress_module, windows_module)
