"""The node's hot path: raw input callbacks, ingestion, resampling, the twin's advance, output."""

import math
import re
import struct
import time

from diagnostic_msgs.msg import DiagnosticStatus
from gear_twin.bag.messages import decode_joint_state, decode_stamped_z, encode_diagnostic_array
from gear_twin.model.settling import restart_dynamics
from gear_twin.ros.diagnostics import _first_line
from gear_twin.twin.windows import FLAGS, window_values
from geometry_msgs.msg import TwistStamped, WrenchStamped
import numpy as np
from rclpy._rclpy_pybind11 import RCLError
from rclpy.exceptions import InvalidHandle
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState


_NUMBER = re.compile(r'[-+]?\d+(\.\d*)?(e[-+]?\d+)?')


_MAX_BATCH = 10000     # messages ingested per callback before the twin advances


_STALE_TORQUE, _STALE_SPEED = FLAGS['torque_stale'], FLAGS['speed_stale']


_LOW_LOAD, _CONTACT_LOSS = FLAGS['low_load'], FLAGS['contact_loss']


_SKIPPED_BEFORE = FLAGS['skipped_before']


_HOLE, _SETTLING = FLAGS['hole_interpolated'], FLAGS['settling']


class HotPathMixin:
    """Inputs in, windows out: the real-time path of TwinNode (a mixin)."""

    def _clock_ns(self):
        return self.get_clock().now().nanoseconds if self._use_sim_time else time.time_ns()

    def _on_torque(self, data):
        self._drain(data, self._subs[0], self._sync.torque, 'torque', WrenchStamped)

    def _on_speed(self, data):
        self._drain(data, self._subs[1], self._sync.speed, 'speed', TwistStamped)

    def _on_joint_state(self, data):
        self._drain(data, self._subs[0], None, 'joint_states', JointState)

    def _drain(self, data, sub, stream, topic, msg_type):
        """Ingest this message and every one already queued behind it, then advance once."""
        t0 = time.perf_counter()
        now = time.monotonic()
        clock = self._clock_ns()
        ingest = self._ingest_joint_state if stream is None else self._ingest_stamped
        self._ingest_one(data, stream, topic, msg_type, ingest, now, clock)
        if self._drain_queue:
            self._ingest_queued(sub, stream, topic, msg_type, ingest, now, clock)
        self._process(now)
        self._stat_compute += time.perf_counter() - t0

    def poll(self):
        """
        Take every input message queued on the subscriptions, then advance and publish once.

        What :class:`TwinExecutor` calls every tick instead of one callback per message (the
        callbacks, for other executors, do the same through ``_drain``). Return the number of
        messages taken.
        """
        t0 = time.perf_counter()
        now = time.monotonic()
        clock = self._clock_ns()
        got = 0
        for sub, stream, topic, msg_type, ingest in self._poll_plan:
            got += self._ingest_queued(sub, stream, topic, msg_type, ingest, now, clock)
        if got:
            self._process(now)
            self._stat_compute += time.perf_counter() - t0
        return got

    def _ingest_queued(self, sub, stream, topic, msg_type, ingest, now, clock):
        """Take and ingest up to _MAX_BATCH queued messages of sub; return how many."""
        handle = sub.handle
        got = 0
        with handle:
            for _ in range(_MAX_BATCH):
                taken = handle.take_message(msg_type, True)
                if taken is None:
                    break
                self._ingest_one(taken[0], stream, topic, msg_type, ingest, now, clock)
                got += 1
        return got

    def _ingest_one(self, data, stream, topic, msg_type, ingest, now, clock):
        if self._recorder is not None:
            self._record(topic, data)
        ingest(data, stream, msg_type, now, clock)

    def drain(self):
        """
        Take and process every input still queued, flushing the last partial block.

        For shutdown (gear_twin_node calls it after SIGTERM/SIGINT, before destroy_node): input
        that DDS delivered but no callback took yet is still recorded and computed. Outputs
        are published while the context is valid. Return the number of messages taken.
        """
        if not self._ready:
            pending = sum(len(st) for st in self._sync.streams)
            self.get_logger().warning(
                f'stopped while {self._state}: {pending} buffered input sample(s) not computed')
            return 0
        try:
            got = self.poll()
            now = time.monotonic()
            for _ in range(100000):     # _process advances at most max_steps per call
                before = self._sync.n_done
                self._process(now, flush=True)
                if self._sync.n_done == before:
                    break
        except (InvalidHandle, RCLError) as exc:
            self.get_logger().warning(f'drain at shutdown stopped: {_first_line(exc)}')
            return 0
        return got

    def _ingest_stamped(self, data, stream, msg_type, now, clock):
        try:
            d = decode_stamped_z(data)
            if d is None:
                m = deserialize_message(data, msg_type)
                v = m.wrench.torque.z if msg_type is WrenchStamped else m.twist.angular.z
                d = (m.header.stamp.sec * 1000000000 + m.header.stamp.nanosec,
                     m.header.frame_id.encode(), v)
        except (struct.error, IndexError, ValueError, TypeError, RuntimeError):
            # RuntimeError: rclpy's RMWError for bytes its deserializer refuses
            stream.reject('malformed')
            return
        frame = None
        if self._frame_bytes:
            frame = self._p['input_frame_id'] if d[1] == self._frame_bytes else d[1].decode(
                errors='replace')
        stream.push(d[0], d[2], now, frame, clock)

    def _ingest_joint_state(self, data, stream, msg_type, now, clock):
        sync = self._sync
        try:
            d = decode_joint_state(data, self._joint_bytes)    # direct CDR: 2.7 us vs 15 us
            if d is None:
                d = self._joint_state_slow(data)
        except Exception:   # noqa: B902 -- undecodable bytes from the wire
            sync.torque.reject('malformed')
            sync.speed.reject('malformed')
            return
        stamp, frame, effort, velocity = d
        if self._frame_bytes:
            frame = self._p['input_frame_id'] if frame == self._frame_bytes else \
                frame.decode(errors='replace')
        else:
            frame = None
        if effort is not None:
            sync.torque.push(stamp, effort, now, frame, clock)
        else:
            sync.torque.reject('missing_field')
        if velocity is not None:
            sync.speed.push(stamp, velocity, now, frame, clock)
        else:
            sync.speed.reject('missing_field')

    def _joint_state_slow(self, data):
        """Decode a JointState rclpy's way (payloads decode_joint_state does not read)."""
        m = deserialize_message(data, JointState)
        stamp = m.header.stamp.sec * 1000000000 + m.header.stamp.nanosec
        try:
            i = list(m.name).index(self._p['joint_name'])
        except ValueError:
            i = None
        effort = float(m.effort[i]) if i is not None and i < len(m.effort) else None
        velocity = float(m.velocity[i]) if i is not None and i < len(m.velocity) else None
        return stamp, m.header.frame_id.encode(), effort, velocity

    def _process(self, now, flush=False):
        """
        Advance the twin over every whole window both inputs cover and publish them.

        Waits for compute_block worth of input unless flush (the 10 Hz housekeeping timer
        flushes what is left when the input pauses).
        """
        if not self._ready:
            return          # kernels still loading: inputs stay buffered (bounded, counted)
        sync = self._sync
        m = self._window
        avail = sync.available(now)
        if avail < m or (avail < self._min_block and not flush):
            return
        lag = sync.lag() if avail > 2 * m else 0.0     # only worth a skip when behind
        if lag > self._p['max_lag'] and avail > 2 * m:
            skip = ((avail - m) // m) * m
            sync.skip(skip)
            self._skipped_pending = True
            self._lag_warnings += 1
            self.get_logger().warning(
                f'twin {lag:.3f} s behind the newest input (max_lag {self._p["max_lag"]:g} s):'
                f' skipped {skip / self._rate:.3f} s of input', throttle_duration_sec=1.0)
            avail = sync.available(now)
        budget = self._max_steps
        while avail >= m and budget >= m:
            if sync.restart_pending:
                self._restart(sync)
            n = min(avail, budget) // m * m
            self._advance(sync.take(n, now), n // m)
            budget -= n
            avail = sync.available(now)

    def _restart(self, sync):
        """Start the dynamics in the equilibrium of the input at the next grid step."""
        values = sync.values_at(sync.n_done)
        sync.restarted()
        if values is None:
            return
        try:
            restart_dynamics(self._core, *values)
        except (ValueError, RuntimeError) as exc:
            self._core_errors += 1
            self._core_error = f'equilibrium start failed: {exc}'
            return
        self._restarts += 1
        self._settle_end = sync.n_done + self._settle_steps
        stamp = sync.stamp_of(sync.n_done) * 1e-9
        text = (f'in the static equilibrium of torque {values[0]:.6g} N m, speed'
                f' {values[1]:.6g} rad/s at stamp {stamp:.3f} s (windows flagged settling for'
                f' {self._settle_steps / self._rate * 1e3:.1f} ms)')
        if self._restarts == 1:
            self.get_logger().info(f'running: first inputs, twin started {text}')
        else:
            self.get_logger().info(f'restarted {text}', throttle_duration_sec=1.0)

    def _advance(self, res, n_windows):
        self._stat_steps += len(res.torque)
        m = self._window
        block = None
        try:
            t0 = time.perf_counter()
            if self._fast and self._viewer is None:
                win = self._core.advance_windows(res.torque, res.speed, m)
                vals, low, loss, new_warnings = (win.values, win.low_load, win.contact_loss,
                                                 win.warnings)
                self._stat_core += time.perf_counter() - t0
            else:
                block = self._core.advance(res.torque, res.speed)
                self._stat_core += time.perf_counter() - t0
                vals = window_values(block, n_windows)
                low_load = getattr(block, 'low_load', None)
                if low_load is None:
                    low_load = np.abs(np.asarray(block.force_static)) < 0.01 * self._rated_static
                low = np.asarray(low_load).reshape(n_windows, m).any(axis=1)
                loss = (np.asarray(block.contact).reshape(n_windows, m) != 1).any(axis=1)
                new_warnings = getattr(block, 'warnings', ())
            ok = math.isfinite(vals.sum()) or bool(np.isfinite(vals).all())
            problem = 'non-finite values'
        except Exception as exc:   # noqa: B902 -- a core failure must not stop the node
            ok, problem = False, f'{type(exc).__name__}: {exc}'
        if not ok:
            self._core_errors += 1
            self._core_error = problem
            self.get_logger().error(f'twin core failed ({problem}): state reset, window(s)'
                                    ' not published', throttle_duration_sec=1.0)
            self._core.reset()
            return
        flags = 0
        if res.stale_torque:
            flags |= _STALE_TORQUE
        if res.stale_speed:
            flags |= _STALE_SPEED
        buf = self._out_buf
        buf[2] = m / self._rate
        pub_force = self._pub_force.handle.publish_raw
        pub_window = self._pub_window.handle.publish_raw
        wrench, array = self._wrench.encode, self._array.encode
        sync = self._sync
        recording = self._recorder is not None
        holes = res.holes
        settle_end = self._settle_end
        for w in range(n_windows):
            stamp = sync.stamp_of(res.n0 + (w + 1) * m)
            f = flags
            if low[w]:
                f |= _LOW_LOAD
            if loss[w]:
                f |= _CONTACT_LOSS
            if res.n0 + w * m < settle_end:
                f |= _SETTLING
            if holes:
                start = sync.stamp_of(res.n0 + w * m)
                if any(a < stamp and b > start for a, b in holes):
                    f |= _HOLE
            if self._skipped_pending:
                f |= _SKIPPED_BEFORE
                self._skipped_pending = False
            sec, nsec = divmod(stamp, 1000000000)
            buf[0] = sec
            buf[1] = nsec
            buf[3] = f
            row = vals[w]
            buf[4:] = row.reshape(-1)
            b_force = wrench(stamp, float(row[0, 0]))
            b_window = array(buf)
            try:
                with self._pub_force.handle, self._pub_window.handle:
                    pub_force(b_force)
                    pub_window(b_window)
            except (InvalidHandle, RCLError):     # shut down under us: still record it
                self._publish_errors += 1
            if recording:
                self._record('mesh_force', b_force)
                self._record('window', b_window)
        self._windows_out += n_windows
        if self._viewer is not None and block is not None:
            try:
                self._viewer.log_block(block, stamp_end_ns=int(stamp))
            except Exception as exc:   # noqa: B902 -- the viewer must never stop the twin
                self._viewer_error = f'rerun logging failed: {exc}'
                self._viewer = None
        keys = getattr(self._core, 'active_keys', None)
        if keys is not None and keys == self._last_active_keys and not new_warnings and (
                not keys or res.stamp_end - self._last_text_check_ns < 1e9):
            return      # same conditions, texts looked at less than 1 s ago: nothing to do
        self._last_active_keys = keys
        self._last_text_check_ns = res.stamp_end
        warnings = tuple(getattr(self._core, 'active_warnings', None) or new_warnings or ())
        if warnings != self._last_warnings:
            # The texts carry live numbers (rpm, %): republish a changed text at most once a
            # second, a new or cleared condition at once. A condition is the core's key (mode
            # and harmonic, contact loss, damage): the texts without their numbers cannot tell
            # harmonic 1 from harmonic 2 of the same mode, which hid that change for up to 1 s
            # (for ever when the inputs stopped).
            if keys is None:
                keys = tuple(_NUMBER.sub('#', w) for w in warnings)
            if keys != self._last_keys or res.stamp_end - self._last_resonance_ns >= 1e9:
                self._publish_resonance(warnings, res.stamp_end, keys != self._last_keys)
                self._last_keys = keys

    def _publish_resonance(self, warnings, stamp_ns, changed=True):
        self._last_warnings = warnings
        self._last_resonance_ns = stamp_ns
        name = self.get_fully_qualified_name() + ': resonance'
        hw = self._gearset.name
        if warnings:
            statuses = [(DiagnosticStatus.WARN[0], name, str(w), hw, ()) for w in warnings]
            for w in warnings:
                if changed:
                    self.get_logger().warning(str(w))
                if changed and self._viewer is not None:
                    try:
                        self._viewer.log_warning(stamp_ns * 1e-9, str(w))
                    except Exception:   # noqa: B902
                        pass
        else:
            statuses = [(DiagnosticStatus.OK[0], name, 'no resonance warning', hw, ())]
        # encoded here, padding zeroed: the topic and the bag get byte-deterministic CDR
        data = encode_diagnostic_array(stamp_ns, statuses)
        self._pub_resonance.publish(data)
        if self._recorder is not None:
            self._record('resonance', data)

    def _housekeeping(self):
        t0 = time.perf_counter()
        now = time.monotonic()
        if self._sync.maybe_resync(now):
            self.get_logger().warning('input stamps jumped backwards on every stream: time'
                                      ' base restarted (twin state kept)')
        last = max((st.last_receive or 0.0) for st in self._sync.streams)
        self._process(now, flush=now - last >= self._p['compute_block'])
        self._stat_compute += time.perf_counter() - t0
