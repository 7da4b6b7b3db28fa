"""
gear_twin_replay: run the twin over a recorded bag, offline and as fast as possible, or paced.

Offline (default). The torque and speed samples of a bag (MCAP file or rosbag2 directory, MCAP or
sqlite3) are decoded in bulk (numpy over whole chunks), validated with the node's rules
(:mod:`gear_twin.twin.inputs`: non-finite, duplicate / out-of-order / backwards stamps, reverse
speed, limits from the rating; counted by reason), resampled onto the twin's internal grid exactly
as :class:`gear_twin.twin.inputs.InputSync` does (same origin, same formula, bit-identical values)
and fed to the twin in large blocks. Outputs are the node's: ``mesh_force`` (WrenchStamped) and
``window`` (Float64MultiArray, instant/peak/min/mean per window, see :mod:`gear_twin.ros.node`),
``resonance`` (DiagnosticArray, on change), encoded byte-identically to the node, at
``output_rate`` windows per second (default 100 Hz for replay; the node's default is 1 kHz: the
peak column keeps every extreme either way). The output bag holds the selected inputs (their
recorded bytes and receive times) and the outputs, each logged at the receive time of the input
that completed its window (when the live node would have published it). Differences from a live
node: no wall-clock checks (stale inputs, future stamps, bursts, lag skipping) and no time-base
restart: samples after a backwards clock jump are counted as ``stamp_backwards``.

Paced publishing (``--paced``) is :mod:`gear_twin.bag.paced`.
"""

import math
from pathlib import Path
import sys
import time

from gear_twin import bag
from gear_twin.bag.inputs import choose_topics, decode_inputs, ReplayError, validate
from gear_twin.bag.replay_report import ReplaySummary, resonance_rows, write_warnings_file
from gear_twin.model.settling import restart_dynamics, settling_steps
from gear_twin.twin.inputs import limits_from_gearset, REJECT_REASONS
import numpy as np

DEFAULT_OUTPUT_RATE = 100.0     # Hz, output windows per second of the replay
DEFAULT_BLOCK_SECONDS = 2.0     # twin time advanced per core call (s)


# --------------------------------------------------------------------------------------------
# output encoding (byte-identical to the node's encoders, vectorised)
# --------------------------------------------------------------------------------------------

class _Outputs:
    """Vectorised encoders of the node's output messages, built from the node's templates."""

    def __init__(self, frame_id):
        from gear_twin.bag.messages import ArrayEncoder, WrenchEncoder
        wrench = WrenchEncoder(frame_id)
        self.force_template = np.frombuffer(wrench.encode(0, 0.0), np.uint8)
        body = bag.cdr_header(bag.MessageBlock.from_array('', '', [0],
                                                          self.force_template[None, :]))[1]
        self.force_x = 4 + int(body[0])
        array = ArrayEncoder()
        self.length = array.length
        self.window_template = np.frombuffer(array.encode(np.zeros(array.length)), np.uint8)
        self.values_at = len(self.window_template) - 8 * array.length

    def force(self, stamps, fx):
        rows = np.tile(self.force_template, (len(stamps), 1))
        sec, nsec = np.divmod(stamps, 1_000_000_000)
        rows[:, 4:8] = sec.astype('<i4').view(np.uint8).reshape(-1, 4)
        rows[:, 8:12] = nsec.astype('<u4').view(np.uint8).reshape(-1, 4)
        rows[:, self.force_x:self.force_x + 8] = np.asarray(fx, '<f8').view(np.uint8).reshape(
            -1, 8)
        return rows

    def window(self, values):
        rows = np.tile(self.window_template, (len(values), 1))
        rows[:, self.values_at:] = np.ascontiguousarray(values, '<f8').view(np.uint8)
        return rows


def _resonance_cdr(warnings, stamp_ns, name, hardware_id):
    from gear_twin.bag.messages import encode_diagnostic_array
    if warnings:
        statuses = [(1, name, str(w), hardware_id, ()) for w in warnings]     # WARN
    else:
        statuses = [(0, name, 'no resonance warning', hardware_id, ())]       # OK
    return encode_diagnostic_array(stamp_ns, statuses)


# --------------------------------------------------------------------------------------------
# the offline replay
# --------------------------------------------------------------------------------------------

def stamp_holes(stamps, hole_periods=1.5):
    """
    Return (samples missing, (K, 2) hole spans in ns) of one stream's accepted stamps.

    The offline form of the node's rule (gear_twin.twin.inputs): the nominal period is the lower
    quartile of the stamp intervals (here of the whole recording); an interval beyond
    hole_periods periods is a hole of round(interval / period) - 1 samples.
    """
    st = np.asarray(stamps, np.int64)
    if st.size < 3:
        return 0, np.zeros((0, 2), np.int64)
    d = np.diff(st)
    period = float(np.sort(d)[(d.size - 1) // 4])
    if period <= 0:
        return 0, np.zeros((0, 2), np.int64)
    big = np.flatnonzero(d > hole_periods * period)
    lost = int(np.maximum(np.round(d[big] / period) - 1, 1).sum()) if big.size else 0
    return lost, np.stack([st[big], st[big + 1]], axis=1)


def window_steps(rate, output_rate):
    """Grid steps per output window (the node's rule: whole steps within 1 %)."""
    steps = rate / float(output_rate)
    n = max(1, int(round(steps)))
    if abs(n - steps) > 0.01 * steps:
        raise ReplayError(f'output rate {output_rate:g} Hz does not divide the internal rate '
                          f'{rate:g} Hz into whole steps within 1 %')
    return n


def _grid(t_stamps, s_stamps, rate):
    """Origin (ns), integer step (ns) or None, and the number of grid steps both cover."""
    step = 1e9 / rate
    step_ns = int(round(step)) if abs(step - round(step)) < 1e-9 else None
    first = max(int(t_stamps[0]), int(s_stamps[0]))
    if step_ns is not None:
        first = -(-first // step_ns) * step_ns
    dt = min(int(t_stamps[-1]), int(s_stamps[-1])) - first
    if dt < 0:
        return first, step_ns, 0
    n = dt // step_ns if step_ns is not None else int(math.floor(dt * rate * 1e-9 + 1e-9))
    return first, step_ns, int(n)


def _stamp_of(origin, step_ns, rate, n):
    n = np.asarray(n, np.int64)
    if step_ns is not None:
        return origin + n * step_ns
    return origin + np.round(n * (1e9 / rate)).astype(np.int64)


def _core_label(core):
    name = getattr(core, 'name', None)
    return name if isinstance(name, str) else type(core).__module__ + '.' + type(core).__name__


def replay_bag(bag_path, gearset, basis=None, out_dir=None, rerun_path=None, torque_topic=None,
               speed_topic=None, joint_state_topic=None, joint_name='input_shaft',
               output_rate=DEFAULT_OUTPUT_RATE, interpolation='linear', allow_reverse=False,
               backward_jump=1.0, namespace=None, output_frame_id='gear_mesh',
               block_seconds=DEFAULT_BLOCK_SECONDS, compression='zstd', progress=False,
               rerun_series_hz=1000.0, core=None, observer=None):
    """
    Replay a bag through the twin as fast as possible; return a ReplaySummary.

    bag_path: MCAP file or rosbag2 directory. gearset: a GearSet (params.load_gearset).
    basis: ModalBasis or None. out_dir: output bag directory (inputs + outputs), or None.
    rerun_path: .rrd file or None. Topics are chosen by choose_topics. output_rate: output
    windows per second (Hz). namespace: of the output topics (default: the torque topic's).
    core: a ready twin core (default: gear_twin.twin.factory.make_core(gearset, basis)).
    observer: optional object told what the summary does not hold (gear_twin.bag.fleet uses it):
    ``observer.accepted(torque_stamps, speed_stamps)`` once with the accepted stamps (int64 ns)
    and ``observer.block(block)`` with every computed TwinBlock, in order.
    Raises ReplayError when there is nothing to replay.
    """
    wall0 = time.perf_counter()
    errors = []
    bag_path = Path(bag_path)
    if out_dir is not None and Path(out_dir).is_dir() and any(Path(out_dir).iterdir()):
        raise ReplayError(f'output directory {out_dir} is not empty: choose a new --out')
    read_problems = []
    if bag_path.is_dir():
        bag.read_metadata(bag_path, read_problems)      # a malformed one: named, files read
    try:
        infos = bag.bag_topics(bag_path)
    except (OSError, ValueError) as exc:
        raise ReplayError(f'cannot read {bag_path}: {exc}') from None
    if not infos:
        from gear_twin.bag.info import bag_info
        why = '; '.join(bag_info(bag_path).problems) or 'it holds no topic'
        raise ReplayError(f'cannot replay {bag_path}: {why}')
    types = {t: i.type_name for t, i in infos.items()}
    choice = choose_topics(types, torque_topic, speed_topic, joint_state_topic)
    from gear_twin.bag.info import expected_counts
    listed, source = expected_counts(bag_path)
    input_topics = [t for t in (choice.torque, choice.speed, choice.joint_states) if t]
    input_counts = dict.fromkeys(input_topics, 0)
    total_in = sum(infos[t].count for t in (choice.torque, choice.speed, choice.joint_states)
                   if t is not None)
    bar = _bar(progress, total_in, 'decode')
    report = bag.ReadReport()
    torque, speed, decode_counts, n_msgs = decode_inputs(bag_path, choice, joint_name, report,
                                                         bar, input_counts)
    if bar is not None:
        bar.close()
    t_limits, s_limits = limits_from_gearset(gearset, allow_reverse=allow_reverse)
    t_ok, t_counts = validate(torque, t_limits, backward_jump)
    s_ok, s_counts = validate(speed, s_limits, backward_jump)
    rejected = {r: t_counts[r] + s_counts[r] for r in REJECT_REASONS}
    for reason, c in decode_counts.items():
        rejected[reason] += c
    ts, tv, tl = torque.stamp[t_ok], torque.value[t_ok], torque.log[t_ok]
    ss, sv, sl = speed.stamp[s_ok], speed.value[s_ok], speed.log[s_ok]
    if len(ts) == 0 or len(ss) == 0:
        raise ReplayError(f'{bag_path}: no accepted {"torque" if len(ts) == 0 else "speed"} '
                          f'sample ({report.describe()}; rejected: '
                          f'{ {k: v for k, v in rejected.items() if v} })')
    if observer is not None:
        observer.accepted(ts, ss)

    if core is None:
        from gear_twin.twin.factory import make_core
        core = make_core(gearset, basis)
    rate = float(core.rate)
    win = window_steps(rate, output_rate)
    origin, step_ns, n_grid = _grid(ts, ss, rate)
    n_use = n_grid // win * win
    per_block = win * max(1, int(round(block_seconds * rate / win)))
    t_rel = (ts - origin) * 1e-9
    s_rel = (ss - origin) * 1e-9
    grid = (origin, step_ns, rate, win)
    settle_windows = -(-settling_steps(core) // win)
    stage = _OutputStage(gearset, basis, grid, n_use // win, rerun_path, rerun_series_hz,
                         errors, resonance=getattr(core, 'resonance', None))
    lost = {}
    spans = []
    for name, st in (('torque', ts), ('speed', ss)):
        n_lost, sp = stamp_holes(st)
        lost[name] = n_lost
        spans.append(sp)
    stage.set_holes(np.concatenate(spans))
    if out_dir is not None and n_use:
        stage.open_bag(Path(out_dir), bag_path, choice, infos, namespace, output_frame_id,
                       compression, core, _publish_times(ts, tl, ss, sl, n_use // win, grid))
    worker = stage.start()
    bar = _bar(progress, len(ts) + len(ss), 'twin')
    done_inputs = 0

    def resample(n0, n):
        k = np.arange(n0 + 1, n0 + n + 1, dtype=np.float64) / rate
        if interpolation == 'linear':
            return np.interp(k, t_rel, tv), np.interp(k, s_rel, sv)
        return (tv[np.maximum(np.searchsorted(t_rel, k + 1e-12, 'right') - 1, 0)],
                sv[np.maximum(np.searchsorted(s_rel, k + 1e-12, 'right') - 1, 0)])

    def restart(n0):
        """Start the dynamics in the equilibrium of the input at grid step n0 (settling)."""
        x = n0 / rate
        if interpolation == 'linear':
            tq0, sp0 = float(np.interp(x, t_rel, tv)), float(np.interp(x, s_rel, sv))
        else:
            tq0 = float(tv[max(int(np.searchsorted(t_rel, x + 1e-12, 'right')) - 1, 0)])
            sp0 = float(sv[max(int(np.searchsorted(s_rel, x + 1e-12, 'right')) - 1, 0)])
        if restart_dynamics(core, tq0, sp0) and settle_windows:
            stage.settling.append((n0 // win, n0 // win + settle_windows))

    if n_use:
        restart(0)
    core_cpu = 0.0
    cpu0 = time.process_time()
    starts = range(0, n_use, per_block)
    grids = _prefetch((resample, (n0, min(per_block, n_use - n0))) for n0 in starts)
    try:
        for n0, (torque_grid, speed_grid) in zip(starts, grids):
            if stage.failure is not None:
                break
            n = min(per_block, n_use - n0)
            try:
                c0 = time.thread_time()
                block = core.advance(torque_grid, speed_grid)
                core_cpu += time.thread_time() - c0
                ok = all(np.isfinite(np.asarray(getattr(block, q), np.float64)).all()
                         for q in ('force_dynamic', 'dynamic_factor', 'root_stress_pinion',
                                   'root_stress_wheel', 'contact_stress'))
                problem = 'non-finite values'
            except Exception as exc:  # noqa: B902 - the node's rule: reset, skip the windows
                block, ok, problem = None, False, f'{type(exc).__name__}: {exc}'
            if not ok:
                errors.append(f'twin core failed at {n0 / rate:.3f} s ({problem}): state '
                              f'reset, {n // win} window(s) not written')
                core.reset()
                restart(n0 + n)
                block = None
            elif observer is not None:
                observer.block(block)
            stage.put(n0 // win, n // win, block)
            if bar is not None:
                end_ns = int(_stamp_of(origin, step_ns, rate, n0 + n))
                covered = int(np.searchsorted(ts, end_ns, 'right')
                              + np.searchsorted(ss, end_ns, 'right'))
                bar.update(covered - done_inputs)
                done_inputs = covered
    finally:
        stage.put(None, None, None)
        worker.join()
        if bar is not None:
            if stage.failure is None:
                bar.update(bar.total - done_inputs)     # the tail after the last window
            bar.close()
    if stage.failure is not None:
        raise stage.failure
    out_messages, out_bytes = stage.written, stage.out_bytes
    last = stage.last

    def scalar(name, default):
        return float(getattr(last, name, default)) if last is not None else default

    peaks = stage.peaks
    from gear_twin.twin.windows import LIFE_CLAMP, QUANTITIES, STATS
    shape = (len(stage.values), len(QUANTITIES), len(STATS))
    speed_mean = stage.values[:, 4:].reshape(shape)[
        :, [q for q, _ in QUANTITIES].index('speed'), list(STATS).index('mean')]
    table = resonance_rows(speed_mean[stage.valid], win / rate, getattr(core, 'resonance', None))
    warnings_file = None
    if out_dir is not None and (table or stage.warnings_seen) and Path(out_dir).is_dir():
        try:
            warnings_file = str(Path(out_dir) / 'resonance_warnings.csv')
            write_warnings_file(warnings_file, table, stage.warnings_seen)
        except OSError as exc:
            errors.append(f'cannot write {warnings_file}: {exc.strerror or exc}')
            warnings_file = None
    return ReplaySummary(
        bag=str(bag_path), topics=choice, input_messages=n_msgs,
        accepted={'torque': int(t_ok.sum()), 'speed': int(s_ok.sum())}, rejected=rejected,
        read_report=report.describe(), read_complete=report.complete,
        twin_seconds=n_use / rate, wall_seconds=time.perf_counter() - wall0,
        core_cpu_seconds=core_cpu, cpu_seconds=time.process_time() - cpu0,
        internal_rate=rate, output_rate=rate / win, windows=stage.windows_done,
        core=_core_label(core), settling_seconds=settle_windows * win / rate,
        lost_estimated=lost, hole_windows=stage.hole_count,
        settling_windows=stage.settling_count,
        peak_force_dynamic=peaks['force_dynamic'], peak_force_static=peaks['force_static'],
        peak_dynamic_factor=peaks['dynamic_factor'],
        max_root_stress_pinion=peaks['root_stress_pinion'],
        max_root_stress_wheel=peaks['root_stress_wheel'],
        max_contact_stress=peaks['contact_stress'],
        damage_pinion=scalar('damage_pinion', 0.0), damage_wheel=scalar('damage_wheel', 0.0),
        life_remaining_pinion=min(scalar('life_remaining_pinion', math.inf), LIFE_CLAMP),
        life_remaining_wheel=min(scalar('life_remaining_wheel', math.inf), LIFE_CLAMP),
        warnings=tuple(stage.warnings_seen), out_dir=None if out_dir is None else str(out_dir),
        out_messages=out_messages, out_bytes=out_bytes,
        rerun_path=str(rerun_path) if stage.rerun_ok else None, errors=tuple(errors),
        input_counts=input_counts,
        input_expected=(None if listed is None
                        else sum(listed.get(t, 0) for t in input_topics)),
        expected_source=source, bag_messages=None if listed is None else sum(listed.values()),
        read_problems=tuple(read_problems),
        resonance_table=table, warnings_file=warnings_file)


def _prefetch(calls, depth=2):
    """Evaluate (function, args) items in a thread, ``depth`` ahead of the consumer."""
    import queue
    import threading
    q = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def run():
        try:
            for fn, args in calls:
                if stop.is_set():
                    return
                q.put((True, fn(*args)))
        except BaseException as exc:  # noqa: B902 - re-raised in the consumer
            q.put((False, exc))
        q.put((True, done))

    threading.Thread(target=run, name='gear_twin_replay_resample', daemon=True).start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is done:
                return
            yield item
    finally:
        stop.set()
        while not q.empty():
            q.get_nowait()


class _OutputStage:
    """
    Window statistics, rerun logging and the output bag, in a thread beside the twin.

    The twin's kernels release the GIL, so this work (numpy reductions, zstd, file I/O)
    overlaps with the next core block on a second core. Input blocks of the source bag are
    re-read lazily and written together with the outputs published before their last
    receive time, so the output bag's chunks follow the recording's time.
    """

    def __init__(self, gearset, basis, grid, n_windows, rerun_path, rerun_series_hz, errors,
                 resonance=None):
        import queue
        from gear_twin.model.geometry import pair_geometry
        from gear_twin.twin.windows import FLAGS, LIFE_CLAMP, QUANTITIES, STATS, window_values
        self._flags = FLAGS
        self._clamp = LIFE_CLAMP
        self._window_values = window_values
        self.gearset = gearset
        self.grid = grid
        self.values = np.zeros((n_windows, 4 + len(QUANTITIES) * len(STATS)))
        self.valid = np.zeros(n_windows, bool)
        self.rated_static = gearset.rating.torque / pair_geometry(gearset).pinion.base_radius
        self.errors = errors
        self.queue = queue.Queue(maxsize=3)
        self.failure = None
        self.peaks = dict.fromkeys(('force_dynamic', 'force_static', 'dynamic_factor',
                                    'root_stress_pinion', 'root_stress_wheel',
                                    'contact_stress'), 0.0)
        self.last = None
        self.settling = []          # (first, end) window index of each settling stretch
        self.settling_count = 0
        self.hole_count = 0
        self._hole_start = self._hole_end = np.zeros(0, np.int64)
        self.warnings_seen = []
        self._last_warnings = ()
        self.resonance = []
        self.windows_done = 0
        self.written = 0
        self.out_bytes = 0
        self.rec = None
        self.viewer = None
        self.rerun_ok = False
        if rerun_path:
            try:
                from gear_twin.viz.logger import RerunLogger
                # The twin's own resonance checker names the crossings the viewer marks at
                # their peaks; a replay's file is compacted at close (few large chunks).
                self.viewer = RerunLogger(basis=basis, path=rerun_path, gearset=gearset,
                                          max_series_hz=rerun_series_hz, resonance=resonance,
                                          compact=True)
                self.rerun_ok = True
            except Exception as exc:  # noqa: B902 - report and carry on without it
                errors.append(f'rerun recording unavailable: {exc}')

    def set_holes(self, spans):
        """Hole spans (K, 2) of stamps (ns): windows overlapping one get hole_interpolated."""
        spans = np.asarray(spans, np.int64).reshape(-1, 2)
        order = np.argsort(spans[:, 0], kind='stable')
        self._hole_start = spans[order, 0]
        self._hole_end = np.maximum.accumulate(spans[order, 1]) if len(spans) else spans[:, 1]

    def open_bag(self, out_dir, bag_path, choice, infos, namespace, frame_id, compression,
                 core, log_times):
        from gear_twin.model.params import config_hash
        self.names = _output_names(choice, namespace)
        rec = bag.BagRecorder(out_dir, compression=compression, background=False,
                              compression_level=1, chunk_bytes=4 << 20, chunk_crc=False,
                              custom_data={'source_bag': str(bag_path),
                                           'producer': 'gear_twin_replay',
                                           'config_hash': config_hash(self.gearset),
                                           'core': _core_label(core)})
        if rec.error:
            self.errors.append(f'output bag: {rec.error}')
            rec.close()
            return
        self.inputs = [t for t in (choice.torque, choice.speed, choice.joint_states) if t]
        for t in self.inputs:
            rec.add_topic(t, choice.types[t], infos[t].qos or [_qos('best_effort', 100)])
        rec.add_topic(self.names['mesh_force'], 'geometry_msgs/msg/WrenchStamped',
                      _qos('reliable', 100))
        rec.add_topic(self.names['window'], 'std_msgs/msg/Float64MultiArray',
                      _qos('reliable', 100))
        rec.add_topic(self.names['resonance'], 'diagnostic_msgs/msg/DiagnosticArray',
                      _qos('reliable', 1, 'transient_local'))
        self.rec = rec
        self.out_dir = out_dir
        self.encoder = _Outputs(frame_id)
        self.log_times = log_times
        self.source = iter(bag.iter_blocks(bag_path, topics=set(self.inputs)))
        self.pending = next(self.source, None)
        self.next_out = 0
        self.res_written = 0

    def start(self):
        import threading
        thread = threading.Thread(target=self._run, name='gear_twin_replay_out', daemon=True)
        thread.start()
        return thread

    def put(self, w0, nw, block):
        while True:
            if self.failure is not None and w0 is not None:
                return
            try:
                self.queue.put((w0, nw, block), timeout=0.5)
                return
            except Exception:  # noqa: B902 - queue.Full: check for a failed worker, retry
                continue

    def _run(self):
        try:
            while True:
                w0, nw, block = self.queue.get()
                if w0 is None:
                    break
                if block is not None:
                    self._process(w0, nw, block)
                self.windows_done = w0 + nw
                if self.rec is not None:
                    self._write_until(self.log_times[w0 + nw - 1])
            if self.rec is not None:
                self._write_until(None)
                self.rec.close()
                if self.rec.error:
                    self.errors.append(f'output bag: {self.rec.error}')
                self.out_bytes = sum(p.stat().st_size for p in self.out_dir.glob('*.mcap'))
        except BaseException as exc:  # noqa: B902 - handed to the main thread
            self.failure = exc
            while True:       # drain so the producer never blocks
                try:
                    if self.queue.get(timeout=0.1)[0] is None:
                        break
                except Exception:  # noqa: B902 - queue.Empty
                    continue
        finally:
            if self.viewer is not None:
                try:
                    self.viewer.close()
                    if self.viewer.error:             # e.g. the compaction failed
                        self.errors.append(f'rerun recording: {self.viewer.error}')
                except Exception as exc:  # noqa: B902
                    self.errors.append(f'closing the rerun recording failed: {exc}')

    def _process(self, w0, nw, block):
        origin, step_ns, rate, win = self.grid
        vals = self._window_values(block, nw)
        stamps = _stamp_of(origin, step_ns, rate, np.arange(w0 + 1, w0 + nw + 1) * win)
        fs = np.abs(np.asarray(block.force_static)).reshape(nw, win).min(axis=1)
        contact = np.asarray(block.contact).reshape(nw, win)
        flags = (np.where(fs < 0.01 * self.rated_static, self._flags['low_load'], 0)
                 + np.where((contact != 1).any(axis=1), self._flags['contact_loss'], 0))
        w_idx = np.arange(w0, w0 + nw)
        settling = np.zeros(nw, bool)
        for lo, hi in list(self.settling):
            settling |= (w_idx >= lo) & (w_idx < hi)
        flags = flags + np.where(settling, self._flags['settling'], 0)
        self.settling_count += int(settling.sum())
        if self._hole_start.size:
            starts = _stamp_of(origin, step_ns, rate, np.arange(w0, w0 + nw) * win)
            i = np.searchsorted(self._hole_start, stamps, 'left') - 1
            hole = (i >= 0) & (self._hole_end[np.maximum(i, 0)] > starts)
            flags = flags + np.where(hole, self._flags['hole_interpolated'], 0)
            self.hole_count += int(hole.sum())
        rows = self.values[w0:w0 + nw]
        rows[:, 0], rows[:, 1] = np.divmod(stamps, 1_000_000_000)
        rows[:, 2] = win / rate
        rows[:, 3] = flags
        rows[:, 4:] = vals.reshape(nw, -1)
        self.valid[w0:w0 + nw] = True
        keep = np.repeat(~settling, win)      # the settling windows stay out of the peaks
        for q in self.peaks:
            arr = np.asarray(getattr(block, q), np.float64)
            if arr.size == keep.size and not keep.all():
                arr = arr[keep]
            if arr.size:
                self.peaks[q] = max(self.peaks[q], float(np.max(np.abs(arr))))
        self.last = block
        if self.viewer is not None:
            try:
                self.viewer.log_block(block, stamp_end_ns=int(stamps[-1]))
            except Exception as exc:  # noqa: B902
                self.errors.append(f'rerun logging failed: {exc}')
                self.viewer = None
                self.rerun_ok = False
        warnings = tuple(str(w) for w in (getattr(block, 'warnings', ()) or ()))
        if warnings != self._last_warnings:
            self.resonance.append((w0 + nw - 1, int(stamps[-1]), warnings))
            self._last_warnings = warnings
            self.warnings_seen += [w for w in warnings if w not in self.warnings_seen]

    def _outputs(self, upto):
        """Blocks of the computed outputs with window index < upto not yet written."""
        lo, hi = self.next_out, upto
        self.next_out = max(lo, hi)
        blocks = []
        if hi > lo:
            sel = np.arange(lo, hi)[self.valid[lo:hi]]
            if len(sel):
                t = self.log_times[sel]
                enc = self.encoder
                stamps = self.values[sel, 0].astype(np.int64) * 1_000_000_000 + self.values[
                    sel, 1].astype(np.int64)
                blocks += [bag.MessageBlock.from_array(self.names['mesh_force'], '', t,
                                                       enc.force(stamps, self.values[sel, 4])),
                           bag.MessageBlock.from_array(self.names['window'], '', t,
                                                       enc.window(self.values[sel]))]
        res = [r for r in self.resonance[self.res_written:] if r[0] < hi]
        if res:
            self.res_written += len(res)
            name = f'{self.names["resonance"]}: resonance'
            blocks.append(bag.MessageBlock.from_payloads(
                self.names['resonance'], '', [self.log_times[w] for w, _, _ in res],
                [_resonance_cdr(ws, st, name, self.gearset.name) for _, st, ws in res]))
        return blocks

    def _write_until(self, t_log):
        """Write source input blocks ending before t_log (None: all) with the outputs."""
        while self.pending is not None and (t_log is None or self.pending.t_ns.max() <= t_log):
            t_max = int(self.pending.t_ns.max())
            upto = int(np.searchsorted(self.log_times[:self.windows_done], t_max, 'right'))
            self.written += self.rec.write_blocks([self.pending] + self._outputs(upto),
                                                  sort=False)
            self.pending = next(self.source, None)
        if t_log is None:
            self.written += self.rec.write_blocks(self._outputs(self.windows_done), sort=False)


def _publish_times(ts, tl, ss, sl, n_windows, grid):
    """Receive time of the input that completed each window (when the node would publish)."""
    origin, step_ns, rate, win = grid
    ends = _stamp_of(origin, step_ns, rate, np.arange(1, n_windows + 1) * win)
    # the node publishes a window once the newest stamp of each stream has reached its end
    it = np.minimum(np.searchsorted(ts, ends, 'left'), len(ts) - 1)
    i_s = np.minimum(np.searchsorted(ss, ends, 'left'), len(ss) - 1)
    return np.maximum(np.maximum.accumulate(tl)[it], np.maximum.accumulate(sl)[i_s])


def _output_names(choice, namespace):
    if namespace is None:
        ref = choice.torque or choice.joint_states or '/torque'
        namespace = ref.rstrip('/').rsplit('/', 1)[0]
    namespace = '/' + namespace.strip('/') if namespace.strip('/') else ''
    return {n: f'{namespace}/{n}' for n in ('mesh_force', 'window', 'resonance')}


def _qos(reliability, depth, durability='volatile'):
    zero = {'sec': 0, 'nsec': 0}
    return {'history': 'keep_last', 'depth': depth, 'reliability': reliability,
            'durability': durability, 'deadline': zero, 'lifespan': zero,
            'liveliness': 'automatic', 'liveliness_lease_duration': zero,
            'avoid_ros_namespace_conventions': False}


def _bar(progress, total, desc):
    if not progress:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc=desc, unit='msg', unit_scale=True, dynamic_ncols=True,
                file=sys.stderr)
