"""The node's recording control: the MCAP bag recorder and the rerun logger, started live."""

from pathlib import Path
import time


class RecordingMixin:
    """Start and stop the bag recorder and the rerun logger (a mixin of TwinNode)."""

    def _start_recording(self):
        """Start the bag recorder; return None or the error text."""
        if self._recorder is not None:
            return None
        try:
            from gear_twin.bag import BagRecorder
        except Exception as exc:   # noqa: B902 -- report any import failure in diagnostics
            self._record_error = f'gear_twin.bag unavailable ({exc})'
            return self._record_error
        base = self._p['record_dir'] or 'gear_twin_bag'
        path, k = Path(base), 1
        while path.exists():
            k += 1
            path = Path(f'{base}_{k}')
        split = self._p['record_split_seconds'] or None
        try:
            rec = BagRecorder(str(path), split_seconds=split)
            for name, type_name in self._inputs:
                rec.add_topic(self._topic_names[name], type_name, self._in_qos)
            for name, type_name in (('mesh_force', 'geometry_msgs/msg/WrenchStamped'),
                                    ('window', 'std_msgs/msg/Float64MultiArray')):
                rec.add_topic(self._topic_names[name], type_name, self._out_qos)
            rec.add_topic(self._topic_names['resonance'], 'diagnostic_msgs/msg/DiagnosticArray',
                          self._latched_qos)
        except Exception as exc:   # noqa: B902
            self._record_error = f'cannot start recording to {path}: {exc}'
            self.get_logger().error(self._record_error)
            return self._record_error
        if rec.error or not rec.recording:
            # the recorder never raises: an unwritable directory is its error (no file open)
            self._record_error = f'cannot start recording to {path}: {rec.error}'
            self.get_logger().error(self._record_error)
            try:
                rec.close()
            except Exception:   # noqa: B902
                pass
            return self._record_error
        self._recorder = rec
        self._record_path = str(path)
        self._record_error = None
        self.get_logger().info(f'recording to {path}')
        return None

    def _record(self, name, data):
        try:
            self._recorder.write(self._topic_names[name], data, time.time_ns())
        except Exception as exc:   # noqa: B902 -- recording must never stop the twin
            self._record_error = f'recording failed: {exc}'
            self._stop_recording()

    def _stop_recording(self):
        rec, self._recorder = self._recorder, None
        if rec is not None:
            self._dropped_closed = int(getattr(rec, 'dropped', 0) or 0)
            try:
                rec.close()
            except Exception as exc:   # noqa: B902
                self._record_error = f'closing the bag failed: {exc}'

    def _start_viewer(self, path, address='', mesh_hz=25.0, series_hz=0.0):
        try:
            from gear_twin.viz.logger import RerunLogger
            self._viewer = RerunLogger(basis=self._basis, path=path or None,
                                       address=address or None, max_mesh_hz=mesh_hz,
                                       gearset=self._gearset, max_series_hz=series_hz or None)
        except Exception as exc:   # noqa: B902 -- report in diagnostics, keep running
            self._viewer_error = f'rerun viewer unavailable ({exc})'
            self.get_logger().error(self._viewer_error)
            return
        if self._viewer.error:
            self.get_logger().error(f'rerun: {self._viewer.error}')

    def _viewer_status(self):
        """Return the viewer's error text for /diagnostics (ours, else the logger's own)."""
        if self._viewer_error:
            return self._viewer_error
        v = self._viewer
        return getattr(v, 'error', None) if v is not None else None

    def _srv_record(self, request, response):
        from rclpy.parameter import Parameter
        res = self.set_parameters([Parameter('record', Parameter.Type.BOOL, request.data)])[0]
        response.success = res.successful
        response.message = (('recording to ' + self._record_path) if request.data else
                            'recording stopped') if res.successful else res.reason
        return response
