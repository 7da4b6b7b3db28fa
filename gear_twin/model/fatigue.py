"""
Fatigue of the tooth root: streaming rainflow counting, S-N curve, Miner damage.

Rainflow: the ASTM E1049-85 (2017) four-point method on reversals, streaming. Every channel
(one per tooth) keeps its residue (the open reversals) and its last, not yet confirmed turning
point between blocks, so counting a history in many blocks gives exactly the cycles of one block.
Closed cycles are counted as full cycles when they close; the residue is counted as half cycles
(ASTM 5.4.4 end rule) only for the provisional damage, never accumulated, so it is recounted
correctly when later samples close it. The kernel is compiled with numba (no per-sample Python).

Library choice: the `rainflow` package (PyPI, 3.x) is a pure-Python generator over one whole
series: it has no resumable residue state and runs Python per sample. fatpack returns a residue
but quantises reversals against the range of each block, so its counts depend on the blocking.
Neither meets the real-time, block-invariant requirement, hence this small compiled kernel,
checked against the worked example of ASTM E1049.

S-N curve from ISO 6336-3 (case-hardened steel): the root stress the tooth endures for N cycles
is sigma_Flim Y_ST Y_NT(N) for pulsating load (R = 0): static limit 2.5 sigma_FE at <= 1e3
cycles, slope (3e6 / N)^0.115 to the knee at 3e6 cycles, then (3e6 / N)^0.02 (0.85 at 1e10).
A cycle of range S and maximum S_max counts with the Smith-Watson-Topper equivalent pulsating
stress S_eq = sqrt(max(S_max, 0) S) (= S for R = 0 cycles, the tooth-passage cycles).
"""

from dataclasses import dataclass
import math

from gear_twin.model.iso6336 import Y_ST
import numba
import numpy as np


# ---------------------------------------------------------------------------------------------
# S-N curve

@dataclass(frozen=True)
class SNCurve:
    """
    Three-region S-N curve of the tooth root in terms of the pulsating root stress (Pa).

    N(S) = n_knee (s_knee / S)^k1 for s_knee < S <= s_static (at least n_static cycles),
    N(S) = n_knee (s_knee / S)^k2 below the knee; S above s_static fails in one cycle.
    """

    s_knee: float         # endurance stress at the knee sigma_FE Y_NT(n_knee) (Pa)
    n_knee: float = 3e6   # knee (cycles)
    k1: float = 1.0 / 0.115   # finite-life exponent (-)
    k2: float = 1.0 / 0.02    # long-life exponent (-); inf: true endurance limit
    s_static: float = 0.0     # static limit (Pa); 0: 2.5 s_knee
    n_static: float = 1e3

    def __post_init__(self):
        for name in ('s_knee', 'n_knee', 'k1', 'k2', 'n_static'):
            v = getattr(self, name)
            if not (v > 0.0):
                raise ValueError(f'SNCurve.{name} = {v!r}: must be > 0')
        if self.s_static == 0.0:
            object.__setattr__(self, 's_static', self.s_knee * (self.n_knee / self.n_static)
                               ** (1.0 / self.k1))

    @classmethod
    def from_material(cls, material, optimum=False):
        """
        Build the ISO 6336-3 curve of case-hardened steel from sigma_Flim (Pa).

        material.fatigue_exponent_f > 0 replaces the finite-life exponent 1/0.115.
        """
        k1 = material.fatigue_exponent_f or 1.0 / 0.115
        s_knee = material.sigma_f_lim * Y_ST
        s_static = 2.5 * s_knee
        n_static = 3e6 * (s_knee / s_static) ** k1
        return cls(s_knee=s_knee, n_knee=3e6, k1=k1, k2=math.inf if optimum else 50.0,
                   s_static=s_static, n_static=n_static)

    def cycles_to_failure(self, stress):
        """Return N (cycles) for pulsating root stress stress (Pa, array-friendly; inf at 0)."""
        s = np.asarray(stress, dtype=float)
        with np.errstate(divide='ignore', over='ignore'):
            ratio = self.s_knee / np.maximum(s, 1e-300)
            n = np.where(s > self.s_knee, self.n_knee * ratio ** self.k1,
                         self.n_knee * ratio ** self.k2 if math.isfinite(self.k2) else np.inf)
        n = np.where(s > self.s_static, 1.0, n)
        n = np.where(s <= 0.0, np.inf, n)
        return n if n.ndim else float(n)

    def damage(self, stress_range, stress_max=None, count=1.0):
        """Return Miner damage sum(count / N(S_eq)) of cycles (arrays; S_eq by SWT)."""
        r = np.abs(np.asarray(stress_range, dtype=float))
        smax = r if stress_max is None else np.asarray(stress_max, dtype=float)
        s_eq = np.sqrt(np.maximum(smax, 0.0) * r)
        n = self.cycles_to_failure(s_eq)
        return float(np.sum(np.asarray(count, dtype=float) / n))


# ---------------------------------------------------------------------------------------------
# Streaming rainflow kernel

@numba.njit(cache=True)
def _feed(channels, values, stack, depth, cand, direction, started,
          out_channel, out_range, out_max):
    """
    Feed samples (channel, value) into per-channel four-point rainflow states.

    Appends every closed full cycle as (channel, range, max) to the out arrays and returns
    how many. A full residue stack drops its oldest reversal as a half cycle (count marked by
    a negative channel id, -1 - channel).
    """
    n_out = 0
    cap = stack.shape[1]
    for i in range(values.shape[0]):
        c = channels[i]
        x = values[i]
        if not started[c]:
            started[c] = True
            cand[c] = x
            direction[c] = 0
            continue
        d = direction[c]
        if d == 0:
            if x != cand[c]:
                stack[c, 0] = cand[c]
                depth[c] = 1
                direction[c] = 1 if x > cand[c] else -1
                cand[c] = x
            continue
        dx = x - cand[c]
        if dx * d > 0.0:
            cand[c] = x
            continue
        if dx == 0.0:
            continue
        # cand is a reversal.
        if depth[c] == cap:
            a = stack[c, 0]
            b = stack[c, 1]
            out_channel[n_out] = -1 - c
            out_range[n_out] = abs(a - b)
            out_max[n_out] = max(a, b)
            n_out += 1
            for k in range(cap - 1):
                stack[c, k] = stack[c, k + 1]
            depth[c] -= 1
        stack[c, depth[c]] = cand[c]
        depth[c] += 1
        direction[c] = -d
        cand[c] = x
        while depth[c] >= 4:
            k = depth[c]
            a = stack[c, k - 4]
            b = stack[c, k - 3]
            cc = stack[c, k - 2]
            dd = stack[c, k - 1]
            inner = abs(b - cc)
            if inner <= abs(a - b) and inner <= abs(cc - dd):
                out_channel[n_out] = c
                out_range[n_out] = inner
                out_max[n_out] = max(b, cc)
                n_out += 1
                stack[c, k - 3] = dd
                depth[c] = k - 2
            else:
                break
    return n_out


@numba.njit(cache=True)
def _inverse_life(s, s_knee, n_knee, k1, k2, s_static):
    """Return 1 / N(s) of SNCurve.cycles_to_failure (same formula, scalar, compiled)."""
    if not s > 0.0:
        return 0.0
    if s > s_static:
        return 1.0
    ratio = s_knee / max(s, 1e-300)
    if s > s_knee:
        return 1.0 / (n_knee * ratio ** k1)
    if math.isinf(k2):
        return 0.0
    return 1.0 / (n_knee * ratio ** k2)


@numba.njit(cache=True)
def _damage_update(teeth, stress, stack, depth, cand, direction, started, touched, closed,
                   cycles, residue, sn, prefix, valid, out_channel, out_range, out_max):
    """
    Count stress (K, 2) of teeth (K, 2) (pair 0 then pair 1 per sample) and update the damage.

    closed/cycles accumulate the closed cycles per tooth; residue holds the half-cycle damage
    of each tooth's open residue, recomputed only for the teeth fed here. Non-finite stress
    samples are skipped. Returns the damage (closed + residue) of the worst tooth, or -1 (and
    changes nothing) when a tooth id is outside [0, n_teeth), -2 when the cycle buffers
    out_channel (int64), out_range, out_max are shorter than 2 K + n_teeth + 2.

    prefix (n_teeth, capacity), valid (n_teeth,): running sums of each residue's half cycles
    between stacked reversals, prefix[c, j] after j of them, of which the first valid[c] are
    still those of the current stack. The residue sum continues from there in the same order,
    so it is bit-identical to summing from the start and costs only the reversals that
    changed (a tooth keeps ~20 reversals open over its passage).
    """
    s_knee, n_knee, k1, k2, s_static = sn[0], sn[1], sn[2], sn[3], sn[4]
    n_teeth = closed.shape[0]
    for k in range(teeth.shape[0]):
        for j in range(2):
            if teeth[k, j] < 0 or teeth[k, j] >= n_teeth:
                return -1.0              # state untouched: the caller raises
    # The samples go straight into the four-point states (the body of _feed, pair 0 then
    # pair 1 of each sample), without staging (channel, value) copies. Written out here on
    # purpose: the same step as an inline='always' helper shared with _feed made the twin's
    # compiled pipeline 7.7 -> 29 us per 1 ms window (bench/twin_fast.py, measured).
    cap = 2 * teeth.shape[0] + n_teeth + 2
    if out_range.shape[0] < cap or out_max.shape[0] < cap or out_channel.shape[0] < cap:
        return -2.0
    n = 0
    depth_cap = stack.shape[1]
    for k in range(teeth.shape[0]):
        for j in range(2):
            x = stress[k, j]
            if not math.isfinite(x):
                continue
            c = teeth[k, j]
            touched[c] = True
            if not started[c]:
                started[c] = True
                cand[c] = x
                direction[c] = 0
                continue
            dr = direction[c]
            if dr == 0:
                if x != cand[c]:
                    stack[c, 0] = cand[c]
                    depth[c] = 1
                    direction[c] = 1 if x > cand[c] else -1
                    cand[c] = x
                    valid[c] = 0
                continue
            dx = x - cand[c]
            if dx * dr > 0.0:
                cand[c] = x
                continue
            if dx == 0.0:
                continue
            if depth[c] == depth_cap:
                a = stack[c, 0]
                b = stack[c, 1]
                out_channel[n] = -1 - c
                out_range[n] = abs(a - b)
                out_max[n] = max(a, b)
                n += 1
                for i in range(depth_cap - 1):
                    stack[c, i] = stack[c, i + 1]
                depth[c] -= 1
                valid[c] = 0
            stack[c, depth[c]] = cand[c]
            # The half cycles up to reversal depth - 1 still stand (they end at or before it).
            if valid[c] > depth[c] - 1:
                valid[c] = depth[c] - 1
            depth[c] += 1
            direction[c] = -dr
            cand[c] = x
            while depth[c] >= 4:
                kd = depth[c]
                a = stack[c, kd - 4]
                b = stack[c, kd - 3]
                cc = stack[c, kd - 2]
                dd = stack[c, kd - 1]
                inner = abs(b - cc)
                if inner <= abs(a - b) and inner <= abs(cc - dd):
                    out_channel[n] = c
                    out_range[n] = inner
                    out_max[n] = max(b, cc)
                    n += 1
                    stack[c, kd - 3] = dd
                    depth[c] = kd - 2
                    if valid[c] > kd - 4:
                        valid[c] = kd - 4
                else:
                    break
    for i in range(n):
        ch = out_channel[i]
        cnt = 1.0
        if ch < 0:
            ch = -1 - ch
            cnt = 0.5
        s_eq = math.sqrt(max(out_max[i], 0.0) * out_range[i])
        closed[ch] += cnt * _inverse_life(s_eq, s_knee, n_knee, k1, k2, s_static)
        cycles[ch] += cnt
    worst = 0.0
    for c in range(closed.shape[0]):
        if touched[c]:
            touched[c] = False
            r = 0.0
            kd = depth[c]
            if kd > 0:
                # Half cycles 1 .. kd - 1 between stacked reversals (prefix sums kept), then
                # the last one to the candidate point: the order of summing the original way.
                j0 = min(valid[c], kd - 1)
                if j0 < 0:
                    j0 = 0
                r = prefix[c, j0]
                prev = stack[c, j0]
                for j in range(j0 + 1, kd + 1):
                    if j == kd and direction[c] == 0:
                        break
                    x = stack[c, j] if j < kd else cand[c]
                    s_eq = math.sqrt(max(max(x, prev), 0.0) * abs(x - prev))
                    r += 0.5 * _inverse_life(s_eq, s_knee, n_knee, k1, k2, s_static)
                    if j < kd:
                        prefix[c, j] = r
                    prev = x
                valid[c] = kd - 1
            residue[c] = r
        d = closed[c] + residue[c]
        if d > worst:
            worst = d
    return worst


@numba.njit(cache=True)
def _residue_half_cycles(stack, depth, cand, direction, out_range, out_max, out_channel):
    """Write the residue half cycles (reversals + the last point) of every channel."""
    n = 0
    for c in range(stack.shape[0]):
        k = depth[c]
        if k == 0:
            continue
        prev = stack[c, 0]
        for j in range(1, k + 1):
            x = stack[c, j] if j < k else cand[c]
            if j == k and direction[c] == 0:
                break
            out_range[n] = abs(x - prev)
            out_max[n] = max(x, prev)
            out_channel[n] = c
            n += 1
            prev = x
    return n


class RainflowCounter:
    """
    Streaming four-point rainflow counter over n_channels independent signals.

    feed(channels, values) consumes samples in time order (channel ids int, values float) and
    returns the cycles closed by them as (channel, range, max) arrays; residue() returns the
    half cycles of what is still open. The state survives between calls; reset() clears it.
    """

    def __init__(self, n_channels=1, capacity=4096):
        """Create an empty counter with a residue stack of capacity reversals per channel."""
        if n_channels < 1 or capacity < 8:
            raise ValueError(f'RainflowCounter: n_channels = {n_channels}, capacity = '
                             f'{capacity}: need >= 1 and >= 8')
        self.n_channels = int(n_channels)
        self._stack = np.zeros((self.n_channels, int(capacity)))
        self._depth = np.zeros(self.n_channels, dtype=np.int64)
        self._cand = np.zeros(self.n_channels)
        self._dir = np.zeros(self.n_channels, dtype=np.int64)
        self._started = np.zeros(self.n_channels, dtype=np.bool_)
        self.reset()

    def reset(self):
        """Forget all samples and residues (in place: the state arrays keep their identity)."""
        self._stack[:] = 0.0
        self._depth[:] = 0
        self._cand[:] = 0.0
        self._dir[:] = 0
        self._started[:] = False

    def feed(self, channels, values):
        """Count samples; return (channel, range, max, count) of the cycles they close."""
        values = np.ascontiguousarray(values, dtype=float).ravel()
        channels = np.ascontiguousarray(
            np.broadcast_to(np.asarray(channels, dtype=np.int64).ravel()
                            if np.ndim(channels) else np.int64(channels), values.shape))
        if values.size and (channels.min() < 0 or channels.max() >= self.n_channels):
            raise ValueError('RainflowCounter.feed: channel id outside [0, n_channels)')
        if not np.all(np.isfinite(values)):
            raise ValueError('RainflowCounter.feed: non-finite value')
        m = values.size + self.n_channels + 2
        ch = np.empty(m, dtype=np.int64)
        rng = np.empty(m)
        mx = np.empty(m)
        n = _feed(channels, values, self._stack, self._depth, self._cand, self._dir,
                  self._started, ch, rng, mx)
        ch, rng, mx = ch[:n], rng[:n], mx[:n]
        count = np.where(ch < 0, 0.5, 1.0)
        return np.where(ch < 0, -1 - ch, ch), rng, mx, count

    def residue(self):
        """Return (channel, range, max) of the open half cycles (ASTM end-of-history rule)."""
        m = int(self._depth.sum()) + self.n_channels
        rng = np.empty(m)
        mx = np.empty(m)
        ch = np.empty(m, dtype=np.int64)
        n = _residue_half_cycles(self._stack, self._depth, self._cand, self._dir, rng, mx, ch)
        return ch[:n], rng[:n], mx[:n]


def rainflow_cycles(series):
    """
    Count a whole history: return (ranges, means, counts) per ASTM E1049 (residue as halves).

    Convenience for tests and offline use; the twin uses RainflowCounter directly.
    """
    counter = RainflowCounter(1, capacity=max(8, len(series) + 2))
    _, r, mx, cnt = counter.feed(0, series)
    _, r2, mx2 = counter.residue()
    ranges = np.concatenate([r, r2])
    maxima = np.concatenate([mx, mx2])
    counts = np.concatenate([cnt, np.full(r2.size, 0.5)])
    return ranges, maxima - 0.5 * ranges, counts


# ---------------------------------------------------------------------------------------------
# Damage of the teeth

def cycle_buffers(samples, teeth):
    """Return the scratch (channel, range, max) arrays _damage_update needs for a block."""
    cap = 2 * int(samples) + int(teeth) + 2
    return np.empty(cap, dtype=np.int64), np.empty(cap), np.empty(cap)


@numba.njit(cache=True, nogil=True)
def _rate_life(d, last, rate, duration, decay):
    """
    Return (smoothed damage rate, remaining life) after damage went from last to d.

    Over duration s (<= 0: rate unchanged) the rate moves by decay = 1 - exp(-duration / tau)
    towards the block's rate max(d - last, 0) / duration; life = max(1 - d, 0) / rate, inf
    while the rate is 0. ToothDamage and the twin's compiled pipeline both use it.
    """
    if duration > 0.0:
        inc = d - last
        if 0.0 > inc:
            inc = 0.0
        inc = inc / duration
        rate += decay * (inc - rate)
    if rate <= 0.0:
        return rate, math.inf
    rest = 1.0 - d
    if 0.0 > rest:
        rest = 0.0
    return rate, rest / rate


class ToothDamage:
    """
    Miner damage of every tooth of one gear from its tooth-root stress history.

    The signal counted is each tooth's own root stress: at each sample the stress of the tooth
    in pair 0 and of the tooth in pair 1 go to those teeth's channels, so each tooth sees its
    passage through the mesh (a 0 -> peak -> 0 pulsating cycle once per revolution) with the
    dynamic sub-cycles inside it, exactly as its fillet does. damage is the largest tooth damage;
    the damage rate is smoothed over time_constant seconds for the remaining-life estimate.
    """

    def __init__(self, teeth, curve, time_constant=1.0):
        """Create counters for teeth channels against the S-N curve curve."""
        self.teeth = int(teeth)
        self.curve = curve
        self.time_constant = float(time_constant)
        self._counter = RainflowCounter(self.teeth)
        self.closed = np.zeros(self.teeth)    # damage of closed cycles per tooth
        self.cycles = np.zeros(self.teeth)    # closed cycles counted per tooth
        self._residue = np.zeros(self.teeth)  # half-cycle damage of each open residue
        self._touched = np.zeros(self.teeth, dtype=np.bool_)
        self._sn = np.zeros(5)
        self._scal = np.zeros(2)              # smoothed damage rate, last damage
        # Running residue sums per tooth (see _damage_update): prefix[c, 0] stays 0.
        self._prefix = np.zeros(self._counter._stack.shape)
        self._valid = np.zeros(self.teeth, dtype=np.int64)
        self._cycle_buffers = cycle_buffers(0, self.teeth)
        self.reset()

    def reset(self):
        """
        Zero damage and counters.

        In place: the state arrays keep their identity (Twin.advance_windows's compiled
        workspace refers to them).
        """
        self._counter.reset()
        # Every tooth starts unloaded: its history begins at 0 stress.
        self._counter.feed(np.arange(self.teeth), np.zeros(self.teeth))
        self.closed[:] = 0.0
        self.cycles[:] = 0.0
        self._valid[:] = 0
        self._residue[:] = 0.0
        self._touched[:] = False
        c = self.curve
        self._sn[:] = (c.s_knee, c.n_knee, c.k1, c.k2, c.s_static)
        self._rate = 0.0
        self._last_damage = 0.0

    @property
    def _rate(self):
        return float(self._scal[0])

    @_rate.setter
    def _rate(self, value):
        self._scal[0] = value

    @property
    def _last_damage(self):
        return float(self._scal[1])

    @_last_damage.setter
    def _last_damage(self, value):
        self._scal[1] = value

    def update(self, tooth, stress, duration):
        """
        Count stress (K, 2) of the teeth tooth (K, 2) in pair 0/1 over duration seconds.

        Returns the current damage of the worst tooth including its open residue. One compiled
        call: rainflow feed, Miner sum of the closed cycles and the residue of the teeth fed.
        """
        tooth = np.asarray(tooth, dtype=np.int64).reshape(-1, 2)
        stress = np.asarray(stress, dtype=float).reshape(-1, 2)
        if tooth.shape != stress.shape:
            raise ValueError(f'ToothDamage.update: tooth {tooth.shape} and stress'
                             f' {stress.shape} differ')
        rc = self._counter
        cap = 2 * tooth.shape[0] + self.teeth + 2
        if self._cycle_buffers[1].shape[0] < cap:
            self._cycle_buffers = cycle_buffers(tooth.shape[0], self.teeth)
        d = _damage_update(tooth, stress, rc._stack, rc._depth, rc._cand, rc._dir, rc._started,
                           self._touched, self.closed, self.cycles, self._residue, self._sn,
                           self._prefix, self._valid, *self._cycle_buffers)
        if d < 0.0:
            raise ValueError('ToothDamage.update: tooth id outside [0, teeth)')
        if duration > 0.0:
            decay = 1.0 - math.exp(-duration / self.time_constant)
            self._rate = _rate_life(d, self._last_damage, self._rate, duration, decay)[0]
        self._last_damage = d
        return d

    def damage_per_tooth(self):
        """Return Miner damage per tooth: closed cycles + open residue as half cycles."""
        return self.closed + self._residue

    @property
    def damage(self):
        """Return the Miner damage of the most damaged tooth (-)."""
        return self._last_damage

    @property
    def rate(self):
        """Return the smoothed damage rate of the most damaged tooth (1/s)."""
        return self._rate

    def life_remaining(self):
        """Return the remaining life (s) at the current damage rate (inf while it is 0)."""
        return _rate_life(self._last_damage, self._last_damage, self._rate, 0.0, 0.0)[1]
