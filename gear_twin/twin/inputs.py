"""
Stamped input streams of the twin: validation, rejection by reason, stale detection, resampling.

Pure Python/numpy (no ROS), used by the node and reusable by replay. Two scalar streams,
input-shaft torque (N m) and input-shaft speed (rad/s), arrive with header stamps (integer ns)
at their own, possibly irregular rates. :class:`InputSync` validates every sample, keeps the
accepted ones in bounded buffers and resamples both onto the twin's fixed internal grid.

Rules (each rejection is counted by the reason named in :data:`REJECT_REASONS`, first match wins):

* ``non_finite``: NaN or Inf value.
* ``wrong_frame``: ``frame_id`` differs from the configured one (empty configured frame: any).
* ``stamp_future``: stamp more than ``max_future`` s ahead of the receiver's clock (0 disables).
* ``stamp_duplicate``: stamp equal to the newest accepted stamp of the stream.
* ``stamp_out_of_order``: older than the newest accepted stamp by less than ``backward_jump`` s.
* ``stamp_backwards``: older by ``backward_jump`` s or more (a clock reset). When every stream
  has sent only such samples for ``stale_timeout`` s, :meth:`InputSync.maybe_resync` restarts the
  time base (event ``time_reset``) so the twin follows the new clock.
* ``reverse_speed``: negative speed. The twin's mesh phase runs forward only (the dynamics core
  requires speed >= 0), and on a unidirectional rig a negative reading is far more often a sign
  error than a real reversal. For a stage that really runs in reverse, feed the negated speed and
  torque: spur teeth cut by a symmetric rack make reverse running the mirror image of forward
  running. (``StreamLimits(allow_negative=True)`` accepts negative values for other cores.)
  Zero speed is always valid: the stage stands still, the mesh phase stops and the mesh still
  carries the static load.
* ``speed_limit`` / ``torque_limit``: magnitude beyond ``rating.max_speed_factor`` x rated speed or
  ``rating.max_torque_factor`` x rated torque (negative torque, the coast flank, is valid).
* ``missing_field``: a JointState without the named joint or its velocity/effort (set by the node).
* ``malformed``: a message whose bytes cannot be decoded (set by the node).
* ``overflow``: the stream's bounded buffer is full (the other stream lags far behind).

Events that are counted but do not reject data: ``burst`` (``burst_count`` messages received
within ``burst_window`` s of wall time), ``gap`` (accepted samples more than ``max_gap`` s apart),
``time_reset`` (see above).

Holes (samples lost in transport, never received). Each stream learns its nominal period from the
stamps themselves: the lower quartile of its last :data:`PERIOD_HISTORY` stamp intervals (robust
to holes and to bursts of late arrivals: the stamps are the sender's); a quartile beyond
``hole_periods`` x the current period replaces it only when fewer than 1 in 20 of those
intervals are still one current period long (heavy loss keeps the period, a rate change does
not). An accepted sample more than ``hole_periods`` nominal periods after the previous one
closes a hole of ``round(interval / period) - 1`` samples, counted in ``lost_estimated`` (the
first estimate, after :data:`PERIOD_MIN_INTERVALS` intervals, also counts the holes among
those). The hole's
stamp span is kept until the grid has passed it, and every block whose grid steps lie inside a
hole carries it in :attr:`Resampled.holes` (the node flags those windows ``hole_interpolated``).
A hole longer than ``max_gap`` is a pause of the stream, not a loss: it counts a ``gap`` event,
and when the grid reaches it :meth:`InputSync.take` does not interpolate across it but restarts
the time base after it (``restart_pending``, see below).

Restarts. ``restart_pending`` is True at the start, after :meth:`InputSync.reset`, a time reset
and a long gap: the consumer then starts its dynamics from the quasi-static equilibrium of
:meth:`InputSync.values_at` the current grid step, and clears it (:meth:`InputSync.restarted`).

Resampling. The grid origin is the first instant both streams cover (rounded up to a whole grid
step when the step is an integer number of ns); grid step k >= 1 sits at ``origin + k / rate``.
``linear`` interpolates each stream linearly between its samples; ``hold`` keeps the value of the
newest sample at or before each grid instant (zero-order hold). Either way the grid advances only
up to the newest stamp that every live stream covers, so the result depends on the stamps alone,
not on arrival order or timing, and equals an offline resampling of the same samples. A stream is
stale when no sample was accepted for ``stale_timeout`` s of wall time (or none ever arrived); it
is then held at its last value, the grid follows the live streams and the steps are flagged stale.
"""

from collections import deque
from dataclasses import dataclass
import math

from gear_twin.model.params import ConfigError
import numba
import numpy as np

REJECT_REASONS = ('non_finite', 'wrong_frame', 'stamp_future', 'stamp_duplicate',
                  'stamp_out_of_order', 'stamp_backwards', 'reverse_speed', 'speed_limit',
                  'torque_limit', 'missing_field', 'malformed', 'overflow')
EVENTS = ('burst', 'gap', 'time_reset')
INTERPOLATIONS = ('linear', 'hold')
_INITIAL_CAPACITY = 4096     # samples per stream buffer before it grows
#: Stamp intervals a stream keeps to learn its nominal period.
PERIOD_HISTORY = 64
#: Intervals needed before the first period estimate (and hole detection).
PERIOD_MIN_INTERVALS = 8
_PERIOD_EVERY = 16           # re-estimate the period after this many new intervals
PERIOD_MATCH = 0.05           # an interval within 5 % of the period is one period
_MAX_HOLES = 4096            # hole spans kept per stream (the oldest are dropped)


@dataclass(frozen=True)
class StreamLimits:
    """Value limits of one stream, in the stream's SI unit."""

    abs_max: float                  # reject |value| > abs_max
    abs_max_reason: str             # reason counted for that
    allow_negative: bool = True     # False: reject value < 0 with negative_reason
    negative_reason: str = 'reverse_speed'

    def __post_init__(self):
        if not (self.abs_max > 0.0):
            raise ConfigError(f'input limit abs_max = {self.abs_max!r}: allowed range (0, inf]')
        for r in (self.abs_max_reason, self.negative_reason):
            if r not in REJECT_REASONS:
                raise ConfigError(f'input limit reason {r!r}: allowed {", ".join(REJECT_REASONS)}')


def limits_from_gearset(gearset, allow_reverse=False):
    """Return (torque, speed) StreamLimits from the gear set's rating."""
    r = gearset.rating
    torque = StreamLimits(r.max_torque_factor * r.torque, 'torque_limit')
    speed = StreamLimits(r.max_speed_factor * r.speed, 'speed_limit',
                         allow_negative=bool(allow_reverse))
    return torque, speed


@dataclass(frozen=True)
class InputConfig:
    """Resampling and validation settings (times in s, rate in Hz)."""

    rate: float                     # internal grid rate of the twin (Hz)
    interpolation: str = 'linear'   # linear | hold
    stale_timeout: float = 0.5      # wall time without accepted samples before a stream is stale
    max_future: float = 1.0         # reject stamps this far ahead of the receiver clock; 0: off
    backward_jump: float = 1.0      # older by at least this: stamp_backwards, else out_of_order
    max_gap: float = 0.5            # count a gap event when accepted samples are further apart
    burst_count: int = 200          # this many messages ...
    burst_window: float = 0.01      # ... within this wall time count one burst event
    max_samples: int = 100000       # bounded buffer per stream (samples)
    frame_id: str = ''              # required header frame_id; empty: accept any
    hole_periods: float = 1.5       # an interval beyond this many nominal periods is a hole

    def __post_init__(self):
        def check(name, value, low, high):
            if not (isinstance(value, (int, float)) and math.isfinite(value)
                    and low <= value <= high):
                raise ConfigError(f'{name} = {value!r}: allowed range [{low:g}, {high:g}]')
        check('internal rate', self.rate, 100.0, 1e7)
        if self.interpolation not in INTERPOLATIONS:
            raise ConfigError(f'interpolation = {self.interpolation!r}: allowed'
                              f' {", ".join(INTERPOLATIONS)}')
        check('stale_timeout', self.stale_timeout, 1e-3, 3600.0)
        check('max_future', self.max_future, 0.0, 1e6)
        check('backward_jump', self.backward_jump, 0.0, 1e6)
        check('max_gap', self.max_gap, 1e-6, 1e6)
        check('burst_count', self.burst_count, 2, 1e6)
        check('burst_window', self.burst_window, 0.0, 10.0)
        check('max_samples', self.max_samples, 16, 1e8)
        check('hole_periods', self.hole_periods, 1.01, 1e6)


class StampedStream:
    """
    One validated, bounded buffer of (stamp ns, value) samples with its counters.

    Accepted stamps are strictly increasing. ``counts`` holds rejections by reason, ``events``
    the non-rejecting events, ``accepted`` the number of accepted samples, ``lost_estimated``
    the samples missing from holes in the stamps (``holes`` of them), ``period_ns`` the learned
    nominal period (None before :data:`PERIOD_MIN_INTERVALS` intervals), ``transport_lost``
    what the middleware reported lost (set by the node).
    """

    def __init__(self, name, limits, config):
        self.name = name
        self.limits = limits
        self.config = config
        self.counts = dict.fromkeys(REJECT_REASONS, 0)
        self.events = dict.fromkeys(('burst', 'gap'), 0)
        self.accepted = 0
        self.received = 0
        self.lost_estimated = 0
        self.holes = 0
        self.transport_lost = 0
        self._recent = deque(maxlen=int(config.burst_count))
        self._in_burst = False
        self.clear()

    def clear(self):
        """Drop all samples and the stamp history (counters are kept)."""
        # Samples live in [_lo, _hi) of two numpy buffers (grown up to max_samples, compacted
        # when full): the resampling kernel reads them without building arrays per block.
        cap = int(min(self.config.max_samples, _INITIAL_CAPACITY))
        self._ta = np.empty(cap, dtype=np.int64)
        self._va = np.empty(cap)
        self._lo = 0
        self._hi = 0
        self.first_stamp = None
        self.last_stamp = None
        self.last_value = None
        self.last_receive = None
        self.backwards_since = None
        self.period_ns = None
        self._intervals = deque(maxlen=PERIOD_HISTORY)
        self._new_intervals = 0
        self._early = []
        self.hole_spans = deque(maxlen=_MAX_HOLES)     # (stamp before, stamp after) ns
        self.long_gaps = deque(maxlen=_MAX_HOLES)      # the same, for holes beyond max_gap

    def __len__(self):
        """Return the number of buffered samples."""
        return self._hi - self._lo

    def reject(self, reason):
        """Count a rejection by reason (for checks made outside the stream) and return it."""
        self.received += 1
        self.counts[reason] += 1
        return reason

    def push(self, stamp_ns, value, receive_s, frame_id=None, clock_ns=None):
        """
        Validate one sample and buffer it.

        stamp_ns: header stamp (int ns); value: SI value; receive_s: receiver wall time (s);
        frame_id: header frame (None: not checked); clock_ns: receiver clock for the future check
        (None: not checked). Return None when accepted, else the rejection reason.
        """
        cfg = self.config
        self.received += 1
        recent = self._recent
        recent.append(receive_s)
        if len(recent) == recent.maxlen and receive_s - recent[0] <= cfg.burst_window:
            if not self._in_burst:
                self.events['burst'] += 1
                self._in_burst = True
        else:
            self._in_burst = False
        reason = None
        if not math.isfinite(value):
            reason = 'non_finite'
        elif cfg.frame_id and frame_id is not None and frame_id != cfg.frame_id:
            reason = 'wrong_frame'
        elif (clock_ns is not None and cfg.max_future > 0.0
              and stamp_ns > clock_ns + cfg.max_future * 1e9):
            reason = 'stamp_future'
        elif self.last_stamp is not None and stamp_ns <= self.last_stamp:
            if stamp_ns == self.last_stamp:
                reason = 'stamp_duplicate'
            elif self.last_stamp - stamp_ns < cfg.backward_jump * 1e9:
                reason = 'stamp_out_of_order'
            else:
                reason = 'stamp_backwards'
                if self.backwards_since is None:
                    self.backwards_since = receive_s
        elif value < 0.0 and not self.limits.allow_negative:
            reason = self.limits.negative_reason
        elif abs(value) > self.limits.abs_max:
            reason = self.limits.abs_max_reason
        elif self._hi - self._lo >= cfg.max_samples:
            reason = 'overflow'
        if reason is not None:
            self.counts[reason] += 1
            return reason
        if self.last_stamp is None:
            self.first_stamp = stamp_ns
        else:
            self._interval(self.last_stamp, stamp_ns)
        if self._hi == self._ta.shape[0]:
            self._make_room()
        self._ta[self._hi] = stamp_ns
        self._va[self._hi] = value
        self._hi += 1
        self.last_stamp = stamp_ns
        self.last_value = float(value)
        self.last_receive = receive_s
        self.backwards_since = None
        self.accepted += 1
        return None

    def _interval(self, prev_ns, stamp_ns):
        """Learn the period from one stamp interval; count a hole or a gap it closes."""
        cfg = self.config
        d = stamp_ns - prev_ns
        if d > cfg.max_gap * 1e9:
            self.events['gap'] += 1
            self.long_gaps.append((prev_ns, stamp_ns))
            return          # a pause of the stream: not a loss, not a period
        iv = self._intervals
        iv.append(d)
        self._new_intervals += 1
        if self.period_ns is None:
            early = self._early
            early.append((prev_ns, d))
            if len(early) < PERIOD_MIN_INTERVALS:
                return
            self._estimate_period()
            for p_ns, dk in early:      # the holes among the first intervals, this one too
                self._hole(p_ns, dk)
            early.clear()
            return
        if self._new_intervals >= _PERIOD_EVERY:
            self._estimate_period()
        self._hole(prev_ns, d)

    def _estimate_period(self):
        self._new_intervals = 0
        a = sorted(self._intervals)
        q = float(a[(len(a) - 1) // 4])
        p = self.period_ns
        if p is not None and q > self.config.hole_periods * p:
            # Heavy loss (e.g. a best-effort queue overflow) leaves fewer than a quarter of the
            # intervals at one period: the quartile is then a multiple of it. The period only
            # grows once intervals of the current one are no longer seen (a rate change).
            same = sum(1 for d in a if abs(d - p) <= PERIOD_MATCH * p)
            if same >= max(2, len(a) // 20):
                return
        self.period_ns = q

    def _hole(self, prev_ns, d):
        period = self.period_ns
        if d > self.config.hole_periods * period:
            lost = max(int(round(d / period)) - 1, 1)
            self.lost_estimated += lost
            self.holes += 1
            self.hole_spans.append((prev_ns, prev_ns + d))

    def stale(self, now_s, since_s):
        """Return True when no sample was accepted within stale_timeout (since_s: start time)."""
        last = self.last_receive if self.last_receive is not None else since_s
        return now_s - last > self.config.stale_timeout

    def _make_room(self):
        """Compact the buffers to the front, doubling them (up to max_samples) when needed."""
        n = self._hi - self._lo
        cap = self._ta.shape[0]
        if n > cap // 2:
            cap = int(min(max(2 * cap, 16), max(self.config.max_samples, n + 1)))
        ta, va = np.empty(cap, dtype=np.int64), np.empty(cap)
        ta[:n] = self._ta[self._lo:self._hi]
        va[:n] = self._va[self._lo:self._hi]
        self._ta, self._va, self._lo, self._hi = ta, va, 0, n

    def samples(self, origin_ns):
        """Return (t, v) arrays: buffered stamps in s relative to origin_ns, and values."""
        t = (self._ta[self._lo:self._hi] - origin_ns) * 1e-9
        return t, self._va[self._lo:self._hi].copy()

    def prune(self, t_ns):
        """Drop samples older than the newest one at or before t_ns (kept for interpolation)."""
        i = int(np.searchsorted(self._ta[self._lo:self._hi], t_ns, side='right')) - 1
        if i > 0:
            self._lo += i


@dataclass(frozen=True)
class Resampled:
    """One block of both inputs on the internal grid (steps n0 + 1 .. n0 + len)."""

    n0: int                 # grid steps consumed before this block
    stamp_end: int          # stamp of the last grid step (ns)
    torque: np.ndarray      # (n,) N m
    speed: np.ndarray       # (n,) rad/s
    stale_torque: bool      # torque was held (stale) in this block
    stale_speed: bool       # speed was held (stale) in this block
    holes: tuple = ()       # (stamp before, stamp after) ns of the holes the block spans


class InputSync:
    """
    Validated torque and speed streams resampled onto the twin's internal grid.

    ``push_torque``/``push_speed`` take single samples; ``available(now)`` says how many grid
    steps both streams cover; ``take(n, now)`` returns them as a :class:`Resampled` block.
    """

    def __init__(self, config, torque_limits, speed_limits, start_s=0.0):
        self.config = config
        self.torque = StampedStream('torque', torque_limits, config)
        self.speed = StampedStream('speed', speed_limits, config)
        self.streams = (self.torque, self.speed)
        self.events = dict.fromkeys(('skip', 'time_reset', 'gap_restart'), 0)
        self.skipped_steps = 0
        self.gap_steps = 0
        self.stale_steps = 0
        self._start_s = start_s
        step_ns = 1e9 / config.rate
        self._step_ns = int(round(step_ns)) if abs(step_ns - round(step_ns)) < 1e-9 else None
        self.reset(start_s)

    def reset(self, now_s=None):
        """Drop buffered samples and the time base (counters are kept)."""
        for s in self.streams:
            s.clear()
        self.origin_ns = None
        self.n_done = 0
        self.restart_pending = True
        if now_s is not None:
            self._start_s = now_s

    def restarted(self):
        """Tell the sync that the consumer restarted its dynamics (clears restart_pending)."""
        self.restart_pending = False

    def values_at(self, n):
        """
        Return (torque, speed) at grid step n (n <= the steps covered), by the resampling rule.

        The values a restart starts its equilibrium from (None before the origin).
        """
        if self.origin_ns is None and not self._ensure_origin():
            return None
        x = (self.stamp_of(n) - self.origin_ns) * 1e-9
        out = []
        for st in self.streams:
            t = (st._ta[st._lo:st._hi] - self.origin_ns) * 1e-9
            v = st._va[st._lo:st._hi]
            if self.config.interpolation == 'linear':
                out.append(float(np.interp(x, t, v)))
            else:
                out.append(float(v[max(int(np.searchsorted(t, x + 1e-12, 'right')) - 1, 0)]))
        return tuple(out)

    def _gap_restart(self):
        """
        Handle the long gaps (beyond max_gap) ahead of the grid; return the step limit.

        When the next grid step lies inside a long gap of any stream, the grid jumps to the
        end of the gap (event ``gap_restart``, ``restart_pending`` set). Return the last grid
        step before the next long gap still ahead (None: none), so no block crosses one.
        """
        nxt = self.stamp_of(self.n_done + 1)
        cur = self.stamp_of(self.n_done)
        target = None
        for st in self.streams:
            lg = st.long_gaps
            while lg and lg[0][1] <= cur:
                lg.popleft()
            if lg and lg[0][0] < nxt:
                target = lg[0][1] if target is None else max(target, lg[0][1])
        if target is not None:
            d = target - self.origin_ns
            if self._step_ns is not None:
                n_new = -(-d // self._step_ns)
            else:
                n_new = int(math.ceil(d * self.config.rate * 1e-9 - 1e-9))
            n_new = max(int(n_new), self.n_done)
            self.gap_steps += n_new - self.n_done
            self.n_done = n_new
            end = self.stamp_of(n_new)
            for st in self.streams:
                st.prune(end)
                while st.long_gaps and st.long_gaps[0][1] <= end:
                    st.long_gaps.popleft()
                while st.hole_spans and st.hole_spans[0][1] <= end:
                    st.hole_spans.popleft()
            self.events['gap_restart'] += 1
            self.restart_pending = True
        limit = None
        for st in self.streams:
            if st.long_gaps:
                a = st.long_gaps[0][0] - self.origin_ns
                n = a // self._step_ns if self._step_ns is not None else int(
                    math.floor(a * self.config.rate * 1e-9 + 1e-9))
                limit = n if limit is None else min(limit, n)
        return limit

    @property
    def rate(self):
        """Return the internal grid frequency in Hz."""
        return self.config.rate

    def push_torque(self, stamp_ns, value, receive_s, frame_id=None, clock_ns=None):
        """Validate and buffer one torque sample (N m); return None or the rejection reason."""
        return self.torque.push(stamp_ns, value, receive_s, frame_id, clock_ns)

    def push_speed(self, stamp_ns, value, receive_s, frame_id=None, clock_ns=None):
        """Validate and buffer one speed sample (rad/s); return None or the rejection reason."""
        return self.speed.push(stamp_ns, value, receive_s, frame_id, clock_ns)

    def stamp_of(self, n):
        """Stamp (int ns) of grid step n (step 0 is the origin)."""
        if self.origin_ns is None:
            return None
        if self._step_ns is not None:
            return self.origin_ns + n * self._step_ns
        return self.origin_ns + int(round(n * 1e9 / self.config.rate))

    def stale(self, now_s):
        """Return (torque_stale, speed_stale) at wall time now_s."""
        return (self.torque.stale(now_s, self._start_s), self.speed.stale(now_s, self._start_s))

    def _ensure_origin(self):
        if self.origin_ns is None and all(s.first_stamp is not None for s in self.streams):
            first = max(s.first_stamp for s in self.streams)
            if self._step_ns is not None:
                first = -(-first // self._step_ns) * self._step_ns
            self.origin_ns = int(first)
        return self.origin_ns is not None

    def covered_steps(self, now_s):
        """Return the grid index up to which every live stream has data (0 before the origin)."""
        if self.origin_ns is None and not self._ensure_origin():
            return 0
        # Called for every input batch: the two streams inline, no lists.
        tr, sp = self.torque, self.speed
        timeout = self.config.stale_timeout
        start = self._start_s
        t_live = now_s - (tr.last_receive if tr.last_receive is not None else start) <= timeout
        s_live = now_s - (sp.last_receive if sp.last_receive is not None else start) <= timeout
        if t_live and s_live:
            newest = min(tr.last_stamp, sp.last_stamp)
        elif t_live:
            newest = tr.last_stamp
        elif s_live:
            newest = sp.last_stamp
        else:
            return self.n_done
        dt = newest - self.origin_ns
        if self._step_ns is not None:
            return dt // self._step_ns
        return int(math.floor(dt * self.config.rate * 1e-9 + 1e-9))

    def available(self, now_s):
        """
        Return how many new grid steps can be taken at wall time now_s.

        When the next step lies in a gap longer than max_gap of any stream, the grid first
        jumps to the end of that gap (event ``gap_restart``, ``restart_pending`` set).
        """
        covered = self.covered_steps(now_s)
        if self.origin_ns is not None and (self.torque.long_gaps or self.speed.long_gaps):
            limit = self._gap_restart()
            covered = self.covered_steps(now_s) if limit is None else min(
                limit, self.covered_steps(now_s))
        n = covered - self.n_done
        return n if n > 0 else 0

    def lag(self):
        """Return the newest input stamp minus the stamp of the last step taken (s), or 0."""
        if self.origin_ns is None:
            return 0.0
        newest = max(s.last_stamp for s in self.streams if s.last_stamp is not None)
        return max(0.0, (newest - self.stamp_of(self.n_done)) * 1e-9)

    def take(self, n, now_s):
        """Resample the next n grid steps (n <= available) of both streams."""
        n = int(min(n, self.available(now_s)))
        n0 = self.n_done
        stale_t, stale_s = self.stale(now_s)
        tq, sp = np.empty(n), np.empty(n)
        tr, sr = self.torque, self.speed
        end = self.stamp_of(n0 + n)
        if n > 0:
            tr._lo, sr._lo = _resample2(
                tr._ta, tr._va, tr._lo, tr._hi, sr._ta, sr._va, sr._lo, sr._hi, self.origin_ns,
                n0, float(self.config.rate), self.config.interpolation == 'linear', end, tq, sp)
        self.n_done = n0 + n
        if stale_t or stale_s:
            self.stale_steps += n
        holes = ()
        if tr.hole_spans or sr.hole_spans:
            holes = self._holes(self.stamp_of(n0), end)
        return Resampled(n0, end, tq, sp, stale_t, stale_s, holes)

    def _holes(self, start_ns, end_ns):
        """Hole spans overlapping (start_ns, end_ns]; spans behind end_ns are dropped."""
        out = []
        for st in self.streams:
            spans = st.hole_spans
            for a, b in spans:
                if a >= end_ns:
                    break
                if b > start_ns:
                    out.append((a, b))
            while spans and spans[0][1] <= end_ns:
                spans.popleft()
        return tuple(sorted(out))

    def skip(self, n):
        """Skip n grid steps without computing them (the caller counts the warning)."""
        n = int(n)
        if n <= 0:
            return 0
        self.n_done += n
        end = self.stamp_of(self.n_done)
        for s in self.streams:
            s.prune(end)
            while s.hole_spans and s.hole_spans[0][1] <= end:
                s.hole_spans.popleft()
        self.events['skip'] += 1
        self.skipped_steps += n
        return n

    def maybe_resync(self, now_s):
        """Restart the time base when every stream has jumped backwards for stale_timeout s."""
        since = [s.backwards_since for s in self.streams]
        if all(b is not None for b in since) and \
                now_s - max(since) >= self.config.stale_timeout:
            self.reset()
            self.events['time_reset'] += 1
            return True
        return False

    def lost_estimated(self):
        """Return the samples missing from holes in the stamps, summed over both streams."""
        return self.torque.lost_estimated + self.speed.lost_estimated

    def rejected(self):
        """Return the rejection counts by reason summed over both streams."""
        return {r: self.torque.counts[r] + self.speed.counts[r] for r in REJECT_REASONS}


def warm_up():
    """Load (or compile) the resampling kernel now rather than on the first block of input."""
    ta, va, out = np.array([0, 10 ** 6], dtype=np.int64), np.zeros(2), np.empty(1)
    _resample2(ta, va, 0, 2, ta, va, 0, 2, 0, 0, 1000.0, True, 10 ** 6, out, out)


@numba.njit(cache=True, nogil=True)
def _resample_one(ta, va, lo, hi, origin_ns, n0, rate, linear, end_ns, out):
    """
    Resample samples [lo, hi) onto grid steps n0 + 1 .. n0 + len(out); return the pruned lo.

    Bit-identical to np.interp(k / rate, (ta - origin_ns) * 1e-9, va) for linear (numpy's
    arithmetic: slope * (x - x_j) + y_j, y_j on a node) and to the searchsorted hold rule.
    """
    m = hi - lo
    j = 0
    x0 = (ta[lo] - origin_ns) * 1e-9
    xl = (ta[hi - 1] - origin_ns) * 1e-9
    for i in range(out.shape[0]):
        x = (n0 + 1 + i) / rate
        if linear:
            if x < x0:
                out[i] = va[lo]
                continue
            if x >= xl:
                out[i] = va[hi - 1]
                continue
            while j + 1 < m and (ta[lo + j + 1] - origin_ns) * 1e-9 <= x:
                j += 1
            xj = (ta[lo + j] - origin_ns) * 1e-9
            if xj == x:
                out[i] = va[lo + j]
                continue
            xk = (ta[lo + j + 1] - origin_ns) * 1e-9
            slope = (va[lo + j + 1] - va[lo + j]) / (xk - xj)
            y = slope * (x - xj) + va[lo + j]
            if math.isnan(y):
                y = slope * (x - xk) + va[lo + j + 1]
                if math.isnan(y) and va[lo + j] == va[lo + j + 1]:
                    y = va[lo + j]
            out[i] = y
        else:
            xe = x + 1e-12
            while j < m and (ta[lo + j] - origin_ns) * 1e-9 <= xe:
                j += 1
            out[i] = va[lo + max(j - 1, 0)]
    # Prune: keep the newest sample at or before end_ns and everything after it.
    k = lo
    while k + 1 < hi and ta[k + 1] <= end_ns:
        k += 1
    return k


@numba.njit(cache=True, nogil=True)
def _resample2(ta1, va1, lo1, hi1, ta2, va2, lo2, hi2, origin_ns, n0, rate, linear, end_ns,
               out1, out2):
    """Resample both streams (see _resample_one); return their pruned start indices."""
    a = _resample_one(ta1, va1, lo1, hi1, origin_ns, n0, rate, linear, end_ns, out1)
    b = _resample_one(ta2, va2, lo2, hi2, origin_ns, n0, rate, linear, end_ns, out2)
    return a, b
