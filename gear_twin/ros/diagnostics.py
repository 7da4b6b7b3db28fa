"""The node's health: input statistics, /diagnostics, get_status and the reset / clear services."""

import json
import math
import time

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from gear_twin.model.settling import SETTLING_TOLERANCE
from gear_twin.twin.inputs import REJECT_REASONS
from gear_twin.twin.kernels import TYPICAL_COLD_S


#: Input queue (subscription depth / input period) below which /diagnostics warns (s).
MIN_INPUT_QUEUE_S = 0.1


def _core_name(core):
    return type(core).__module__ + '.' + type(core).__name__


def _fmt(v):
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return f'{v:.6g}'
    return str(v)


def _time_msg(stamp_ns):
    sec, nsec = divmod(int(stamp_ns), 1000000000)
    return TimeMsg(sec=sec, nanosec=nsec)


def _first_line(exc):
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


class DiagnosticsMixin:
    """Statistics, status, /diagnostics and the services of TwinNode (a mixin)."""

    def _stats_reset(self):
        now = time.monotonic()
        self._stat_t0 = now
        self._stat_compute = 0.0
        self._stat_core = 0.0
        self._stat_steps = 0
        self._stat_accepted = [0, 0]
        self._stat_rejected = 0
        self._stat_lost = [0, 0, 0]
        self._stat_gaps = 0
        self._windows_out = 0
        self._core_errors = 0
        self._core_error = ''
        self._lag_warnings = 0

    def _srv_reset(self, request, response):
        if self._ready:
            self._core.reset()      # (while loading, the kernel thread resets it when done)
        self._sync.reset(time.monotonic())
        self._last_warnings = ()
        self._last_keys = ()
        self._last_active_keys = ()
        response.success = True
        response.message = 'twin state, fatigue damage and input time base reset'
        self.get_logger().info(response.message)
        return response

    def _srv_clear(self, request, response):
        for s in self._sync.streams:
            s.counts = dict.fromkeys(REJECT_REASONS, 0)
            s.events = dict.fromkeys(s.events, 0)
        self._sync.events = dict.fromkeys(self._sync.events, 0)
        self._sync.skipped_steps = 0
        self._sync.gap_steps = 0
        for s in self._sync.streams:
            s.lost_estimated = 0
            s.holes = 0
        self._transport_lost = {k: (None if v is None else 0)
                                for k, v in self._transport_lost.items()}
        self._restarts = 0
        self._stats_reset()
        response.success = True
        response.message = 'rejection and event counters cleared'
        return response

    def _srv_status(self, request, response):
        response.success = True
        response.message = json.dumps(self.status(), sort_keys=True)
        return response

    def status(self):
        """Return a plain dict of the node's state (also the get_status service's JSON)."""
        sync = self._sync
        now = time.monotonic()
        stale = sync.stale(now)
        span = max(now - self._stat_t0, 1e-9)
        return {
            'state': self._state,
            'compile_s': self._compile_s,
            'start_error': self.start_error or '',
            'kernels_cached': '{}/{}'.format(*self._kernels_cached),
            'lost_estimated': {s.name: s.lost_estimated for s in sync.streams},
            'holes': {s.name: s.holes for s in sync.streams},
            'transport_lost': dict(self._transport_lost),
            'input_period_s': {s.name: (s.period_ns * 1e-9 if s.period_ns else None)
                               for s in sync.streams},
            'input_queue_s': self._input_queue_s(),
            'restarts': self._restarts,
            'settling_s': self._settle_steps / self._rate,
            'settling_tolerance': SETTLING_TOLERANCE,
            'gap_skipped_s': sync.gap_steps / self._rate,
            'twin_time_s': sync.n_done / self._rate,
            'stamp_ns': sync.stamp_of(sync.n_done),
            'lag_s': sync.lag(),
            'stale': {'torque': stale[0], 'speed': stale[1]},
            'accepted': {'torque': sync.torque.accepted, 'speed': sync.speed.accepted},
            'rejected': {s.name: {r: c for r, c in s.counts.items() if c}
                         for s in sync.streams},
            'events': dict(sync.torque.events, **{'speed_' + k: v for k, v in
                                                  sync.speed.events.items()},
                           **sync.events),
            'skipped_s': sync.skipped_steps / self._rate,
            'windows_published': self._windows_out,
            'publish_errors': self._publish_errors,
            'compute_s_per_s': self._stat_compute / span,
            'core_s_per_s': self._stat_core / span,
            'real_time_factor': self._stat_steps / self._rate / span,
            'internal_rate_hz': self._rate,
            'output_rate_hz': self._rate / self._window,
            'core': _core_name(self._core),
            'basis_file': self._basis_file,
            'config_hash': self._hash,
            'gearset': self._gearset.name,
            'recording': self._record_path if self._recorder is not None else '',
            'record_error': self._record_error or '',
            'viewer_error': self._viewer_status() or '',
            'record_dropped': int(getattr(self._recorder, 'dropped', 0) or 0)
            if self._recorder is not None else self._dropped_closed,
        }

    def _input_queue_s(self):
        """Seconds of input the subscription queue holds at the learned period (None: unknown)."""
        periods = [s.period_ns for s in self._sync.streams if s.period_ns]
        if not periods:
            return None
        return self._p['input_qos_depth'] * min(periods) * 1e-9

    def _depth_for(self, seconds):
        periods = [s.period_ns for s in self._sync.streams if s.period_ns]
        return int(math.ceil(seconds / (min(periods) * 1e-9)))

    def _publish_diagnostics(self, reset_stats=True):
        sync = self._sync
        now = time.monotonic()
        span = max(now - self._stat_t0, 1e-9)
        stale = sync.stale(now)
        acc = [sync.torque.accepted, sync.speed.accepted]
        rates = [(a - b) / span for a, b in zip(acc, self._stat_accepted)]
        rejected = sync.rejected()
        n_rej = sum(rejected.values())
        lag = sync.lag()
        rtf = self._stat_steps / self._rate / span
        name = self.get_fully_qualified_name()
        hw = self._gearset.name

        level, msgs = DiagnosticStatus.OK, []
        if stale[0] or stale[1]:
            level = DiagnosticStatus.WARN
            msgs.append('stale: ' + ', '.join(n for n, s in zip(('torque', 'speed'), stale)
                                              if s) + ' (outputs flagged)')
        if n_rej > self._stat_rejected:
            level = DiagnosticStatus.WARN
            msgs.append(f'{n_rej - self._stat_rejected} input(s) rejected')
        lost = [st.lost_estimated for st in sync.streams]
        transport = [v for v in self._transport_lost.values() if v is not None]
        n_transport = sum(transport)
        new_lost = [a - b for a, b in zip(lost + [n_transport], self._stat_lost)]
        if any(new_lost):
            level = DiagnosticStatus.WARN
            msgs.append(f'input samples lost: torque {new_lost[0]}, speed {new_lost[1]} (holes'
                        ' in the stamps: windows flagged hole_interpolated)'
                        + (f', {new_lost[2]} reported lost by the middleware'
                           if new_lost[2] else ''))
        n_gaps = sum(st.events['gap'] for st in sync.streams)
        if n_gaps > self._stat_gaps:
            level = DiagnosticStatus.WARN
            msgs.append(f'{n_gaps - self._stat_gaps} input gap(s) longer than'
                        f' {sync.config.max_gap:g} s: twin restarted in equilibrium after it')
        queue_s = self._input_queue_s()
        if queue_s is not None and queue_s < MIN_INPUT_QUEUE_S:
            level = DiagnosticStatus.WARN
            msgs.append(f'input queue holds only {queue_s * 1e3:.0f} ms at the input rate: raise'
                        f' input_qos_depth to >= {self._depth_for(MIN_INPUT_QUEUE_S)}')
        inputs = DiagnosticStatus(level=level, name=f'{name}: inputs', hardware_id=hw,
                                  message='; '.join(msgs) or 'ok')
        kv = [('torque_rate_hz', rates[0]), ('speed_rate_hz', rates[1]),
              ('torque_stale', stale[0]), ('speed_stale', stale[1]),
              ('torque_accepted', acc[0]), ('speed_accepted', acc[1])]
        kv += [(f'rejected_{r}', c) for r, c in rejected.items()]
        kv += [('event_' + k, sync.torque.events[k] + sync.speed.events[k])
               for k in sync.torque.events]
        kv += [('event_time_reset', sync.events['time_reset']),
               ('event_gap_restart', sync.events['gap_restart']),
               ('lost_estimated_torque', lost[0]), ('lost_estimated_speed', lost[1]),
               ('holes_torque', sync.torque.holes), ('holes_speed', sync.speed.holes),
               ('transport_lost', n_transport if transport else 'unavailable'),
               ('torque_period_s', (sync.torque.period_ns or 0.0) * 1e-9),
               ('speed_period_s', (sync.speed.period_ns or 0.0) * 1e-9),
               ('input_qos_depth', self._p['input_qos_depth']),
               ('input_queue_s', queue_s if queue_s is not None else 'unknown')]
        inputs.values = [KeyValue(key=k, value=_fmt(v)) for k, v in kv]

        level, msgs = DiagnosticStatus.OK, []
        if lag > 0.5 * self._p['max_lag']:
            level = DiagnosticStatus.WARN
            msgs.append(f'lag {lag:.3f} s')
        if self._lag_warnings:
            level = DiagnosticStatus.WARN
            msgs.append(f'skipped {sync.skipped_steps / self._rate:.3f} s of input in'
                        f' {sync.events["skip"]} skip(s)')
        if self._core_errors:
            level = DiagnosticStatus.ERROR
            msgs.append(f'{self._core_errors} failed core block(s), last: {self._core_error}')
        if self._state == 'starting':
            level = max(level, DiagnosticStatus.WARN)
            so_far = time.perf_counter() - self._start_t0
            msgs.insert(0, ('starting: compiling the twin kernels' if self._cold else
                            'starting: loading the twin kernels') + f' ({so_far:.0f} s so far'
                        + (f', usually ~{TYPICAL_COLD_S:.0f} s' if self._cold else '')
                        + '); inputs are buffered, no outputs yet')
        elif self._state == 'failed':
            level = DiagnosticStatus.ERROR
            msgs.insert(0, f'start-up failed: {self.start_error}')
        twin = DiagnosticStatus(level=level, name=f'{name}: twin', hardware_id=hw,
                                message='; '.join(msgs) or 'ok')
        twin.values = [KeyValue(key=k, value=_fmt(v)) for k, v in (
            ('state', self._state),
            ('compile_s', self._compile_s if self._compile_s is not None else ''),
            ('kernels_cached', '{}/{}'.format(*self._kernels_cached)),
            ('restarts', self._restarts), ('settling_s', self._settle_steps / self._rate),
            ('gap_skipped_s', sync.gap_steps / self._rate),
            ('lag_s', lag), ('real_time_factor', rtf),
            ('compute_s_per_s', self._stat_compute / span),
            ('core_s_per_s', self._stat_core / span),
            ('twin_time_s', sync.n_done / self._rate),
            ('windows_published', self._windows_out),
            ('skips', sync.events['skip']), ('skipped_s', sync.skipped_steps / self._rate),
            ('internal_rate_hz', self._rate), ('output_rate_hz', self._rate / self._window),
            ('core', _core_name(self._core)), ('basis_file', self._basis_file or 'none'),
            ('gearset_config', self._gearset_file), ('config_hash', self._hash))]

        if self._recorder is not None:
            # The recorder's error returns to None after a successful retry (new split file).
            rec_err = self._recorder.error
            self._record_error = f'bag: {rec_err}' if rec_err else None
        viewer_err = self._viewer_status()
        err = self._record_error or viewer_err
        rec = DiagnosticStatus(
            level=DiagnosticStatus.ERROR if err else DiagnosticStatus.OK,
            name=f'{name}: recording', hardware_id=hw,
            message=err or ('recording' if self._recorder is not None else 'not recording'))
        rec.values = [KeyValue(key='record', value=_fmt(self._recorder is not None)),
                      KeyValue(key='bag', value=self._record_path
                               if self._recorder is not None else ''),
                      KeyValue(key='bag_dropped', value=_fmt(
                          int(getattr(self._recorder, 'dropped', 0) or 0)
                          if self._recorder is not None else self._dropped_closed)),
                      KeyValue(key='bag_error', value=self._record_error or ''),
                      KeyValue(key='rerun_path', value=self._p['rerun_path']),
                      KeyValue(key='rerun_address', value=self._p['rerun_address']),
                      KeyValue(key='rerun_error', value=viewer_err or '')]
        msg = DiagnosticArray(status=[inputs, twin, rec])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)
        if not reset_stats:
            return
        self._stat_t0 = now
        self._stat_compute = 0.0
        self._stat_core = 0.0
        self._stat_steps = 0
        self._stat_accepted = acc
        self._stat_rejected = n_rej
        self._stat_lost = lost + [n_transport]
        self._stat_gaps = n_gaps
