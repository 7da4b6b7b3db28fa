"""
Rerun recordings of the twin: time series, gear surfaces coloured by von Mises, modes, warnings.

`RerunLogger` owns an explicit `rerun.RecordingStream` (never the global one) that writes an
`.rrd` file and/or streams to a running viewer over gRPC. Everything temporal is sent with
`send_columns` on the timeline `stamp` (the block time or the message stamps, see `log_block`),
so a block of a million samples costs one columnar send per series instead of a million `log`
calls; small blocks are queued and sent together.

Entity layout (all values SI, as the twin computes and the node publishes them):
- `series/...`: one scalar series per entity (torque, speed, mesh frequency, dynamic and static
  mesh force, dynamic factor, deflection, contact state, root stresses, contact stress); block
  scalars `series/damage/*` and `series/life/*` (log10) at each block's last stamp. Values are
  in the engineering unit named in each series' name (kN, MPa, um, rpm; `Series.display`), the
  ROS topics stay SI; every series is drawn with the MinMax aggregation (envelopes, not means)
  and the final blueprint's y-ranges contain all the data with head room for the legends.
- `world/pinion`, `world/wheel`: the axis frames (static translation); `.../rotor`: the rotation
  by the mesh phase (a child, so the translation is never lost); `.../rotor/surface`: the
  basis's surface mesh, vertex colours = the per-vertex peak von Mises field over each update
  interval (`max_mesh_hz` updates per simulated second); `.../circles`: base and tip circles;
  `world/contact_lines`: the contact lines of the loaded pairs at the update's sample;
  `world/geometry/line_of_action`: line of action T1-T2 and path of contact A-E; the colour
  scale is the image `legend/von_mises` (with MPa ticks) beside the 3D view and in its title.
  The field is quasi-static, sum over pairs of (pair force) x (FE unit field at its s), with the
  dynamic mesh force (no modal stress tensors; see `von_mises_field`).
- `modes/mode_NN_<f>Hz_<gear>`: mode shapes animated over the sequence timeline `mode_phase`,
  all in one view (the first visible, the others switched on in the blueprint tree);
  `modes/table`.
- `warnings`: `TextLog` entries, stamped where their condition occurred in the block, and one
  `resonance peak` entry at each resonance crossing's largest K (`ResonanceWatch`).

Frame of the scene = frame of the basis's FE mesh (gear_twin.fe.mesh, docs/architecture.md):
z along both axes, pinion axis through the origin, wheel axis through (a, 0, 0); the pinion
drives counter-clockwise about +z, so the line of action runs from T1 (pinion base circle,
y < 0) to T2 and a tooth pair's contact point moves from A to E along it. The surfaces are
stored in the meshed position, where the reference teeth (tooth 0 of each gear) touch at
`reference_contact_s` (mesh metadata); the viewer turns each gear from there so that the
reference pair touches at s_0 = phase p_b, and puts the second pair's load on the tooth ahead.
"""

import logging
import math
from pathlib import Path
import threading
import time

from gear_twin.viz.blueprint import (blueprint, colour_bar, data_range, mode_entity, mode_label,
                                     mode_table_markdown)
from gear_twin.viz.rrd import compact_rrd, grpc_url, probe_viewer
from gear_twin.viz.series import (_BLOCK_ENTITIES, BLOCK_SERIES, EPOCH_THRESHOLD_NS, GEAR_NAMES,
                                  LEGEND_HEADROOM, MODE_TIMELINE, PEAK_PHASE_BINS, PLOTS, RPM,
                                  SERIES, TIMELINE)
from gear_twin.viz.surfaces import (_get, _mesh_metadata, _quaternions_z, colormap,
                                    default_vm_max, gear_surfaces, load_share, mesh_geometry,
                                    pack_rgba, reference_contact_s, scalar_column,
                                    von_mises_field)
import numpy as np
import pyarrow as pa
import rerun as rr

_LOG = logging.getLogger(__name__)


class ResonanceWatch:
    """
    Find each resonance crossing's peak in the twin's samples, for a warning at its stamp.

    modes: objects with `name` and `frequency` (Hz), teeth: z1; a crossing of mode m by the
    harmonic h is a run of samples with |h f_z / f_m - 1| <= band (the twin's own warning
    condition, resonance.ResonanceChecker). While a crossing lasts its largest dynamic factor
    is kept; when it ends (or at finish) `update` / `finish` return (stamp ns, text) of that
    peak if it is one: larger than K at both ends of the crossing (a K rising or falling
    through the band is the flank of another resonance, not a peak of this one). A peak
    shared by overlapping bands is reported once, naming every band that holds its speed.
    Samples are screened in strides of about 1 ms (the stride's maximum K is kept, so the
    peak's stamp is the exact sample's).
    """

    def __init__(self, modes, teeth, harmonics=4, band=0.10):
        self.modes = tuple(modes)
        self.teeth = int(teeth)
        self.band = float(band)
        h = np.arange(1, int(harmonics) + 1, dtype=np.float64)
        f = np.array([m.frequency for m in self.modes], dtype=np.float64)
        self._pairs = [(m, int(k)) for m in range(f.size) for k in h]
        self._ratio = (np.repeat(1.0 / f, h.size) * np.tile(h, f.size)) if f.size else \
            np.zeros(0)
        self._open = {}        # pair -> [K peak, ns, speed rad/s, force N, K head, K tail]
        self._reported = set()

    def update(self, ns, speed, factor, force=None, stride=1):
        """Feed a block's samples; return [(ns, text)] of the crossings that ended in it."""
        n = ns.size
        if n == 0 or self._ratio.size == 0:
            return []
        stride = max(1, int(stride))
        m = -(-n // stride)
        k = np.pad(np.asarray(factor, np.float64), (0, m * stride - n),
                   constant_values=-np.inf)
        arg = np.argmax(k.reshape(m, stride), axis=1) + np.arange(m) * stride
        top = k[arg]                                               # K max per stride
        f_z = self.teeth * np.abs(np.asarray(speed, np.float64)[::stride]) / (2.0 * math.pi)
        inside = np.abs(f_z[:, None] * self._ratio[None, :] - 1.0) <= self.band   # (m, P)
        active = inside.any(axis=0)
        active[list(self._open)] = True
        found = []
        for p in np.flatnonzero(active):
            edges = np.flatnonzero(np.diff(np.r_[False, inside[:, p], False].astype(np.int8)))
            runs = list(zip(edges[::2], edges[1::2]))            # [start, stop) strides
            if p in self._open and (not runs or runs[0][0] != 0):
                found.append(self._close(p))                   # ended at the block start
            for a, b in runs:
                j = a + int(np.argmax(top[a:b]))
                i = arg[j]
                state = [float(top[j]), int(ns[i]), float(speed[i]),
                         float(force[i]) if force is not None else math.nan,
                         float(top[a]), float(top[b - 1])]
                old = self._open.get(p)
                if a == 0 and old is not None:                 # the crossing goes on
                    state[4] = old[4]
                    if old[0] >= state[0]:
                        state[:4] = old[:4]
                self._open[p] = state
                if b < m:
                    found.append(self._close(p))
        return self._texts(found)

    def finish(self):
        """Return the peaks of the crossings still open (the recording ends inside them)."""
        return self._texts([self._close(p) for p in list(self._open)])

    def _close(self, p):
        factor, ns, speed, force, head, tail = self._open.pop(p)
        return (ns, factor, speed, force) if factor > max(head, tail) else None

    def _texts(self, found):
        out = []
        for ns, factor, speed, force in sorted(f for f in found if f is not None):
            if ns in self._reported:                 # overlapping bands share their peak
                continue
            self._reported.add(ns)
            f_z = self.teeth * abs(speed) / (2.0 * math.pi)
            rel = f_z * self._ratio - 1.0
            near = [int(q) for q in np.argsort(np.abs(rel)) if abs(rel[q]) <= self.band]
            what = [f'{self._pairs[q][1]} x f_z at {self.modes[self._pairs[q][0]].name}'
                    f' ({self.modes[self._pairs[q][0]].frequency:.1f} Hz,'
                    f' {_percent(100.0 * rel[q])} %)' for q in near[:3]]
            if len(near) > 3:
                what.append(f'{len(near) - 3} more')
            load = f', F_d = {force / 1e3:.2f} kN' if math.isfinite(force) else ''
            out.append((ns, f'resonance peak: K = {factor:.2f}{load} at'
                            f' {abs(speed) * RPM:.0f} rpm ({"; ".join(what)})'))
        return out


def _percent(value):
    """Format a signed percentage with one decimal, never as -0.0."""
    return f'{round(value, 1) + 0.0:+.1f}'


class RerunLogger:
    """
    Write what the twin saw and computed to a rerun recording (file and/or live viewer).

    basis: a ModalBasis (surfaces, von Mises unit fields, modes), optional. path: `.rrd` file.
    address: live viewer (`host:port` or `rerun+http://host:port/proxy`); when nothing listens
    there the logger reports it in `error` and carries on with the file. max_mesh_hz: surface
    colour updates per simulated second (0 disables them). gearset: needed for the gear positions,
    the contact lines and the tooth-ahead map (without it only the static surfaces are shown).
    max_series_hz: None logs every sample; otherwise min/max decimation keeps about this many
    rows per second per series (every window's extremes, at their own stamps, so peaks survive).
    layout: 'twin' (time series, gears, modes, warnings) or 'basis' (modes only, gear_twin_view).

    Further options: vm_max (Pa) fixes the top of the von Mises colour scale (default: twice the
    FE root stress at the rated force, `default_vm_max`); mode_frames / mode_amplitude (fraction
    of the gear radius) shape the mode animation; time_kind 'auto' makes epoch stamps (> 1973)
    a rerun timestamp timeline and anything else a duration; series samples are queued and sent
    as one chunk per entity every batch_samples samples or max_latency s (wall clock);
    identical warnings closer than warning_interval s are logged once; connect_timeout (s) bounds
    the viewer probe, flush_timeout (s) the final flush. resonance: the twin's
    ResonanceChecker (modes, teeth, harmonics, band) for the crossing-peak warnings (default:
    resonance.modes_of the gear set and basis, band 0.10). compact: rewrite the file at close
    with `rerun rrd optimize` (few large chunks; the whole file passes through memory, so it is
    meant for replays, not for a node recording for hours).
    Counters `samples`, `rows`, `mesh_updates`, `warnings` and `error` feed /diagnostics.
    """

    def __init__(self, basis=None, path=None, address=None, max_mesh_hz=25.0, gearset=None, *,
                 max_series_hz=None, vm_max=None, mode_frames=16, mode_amplitude=0.08,
                 application_id='gear_twin', recording_id=None, connect_timeout=1.0,
                 flush_timeout=60.0, warning_interval=1.0, layout='twin', time_kind='auto',
                 batch_samples=16384, max_latency=0.25, resonance=None, compact=False):
        if path is None and address is None:
            raise ValueError('RerunLogger: give a file path and/or a viewer address')
        if max_mesh_hz is None or not (float(max_mesh_hz) >= 0.0):
            raise ValueError(f'max_mesh_hz = {max_mesh_hz!r}: must be >= 0 (0: no updates)')
        if max_series_hz is not None and not (float(max_series_hz) > 0.0):
            raise ValueError(f'max_series_hz = {max_series_hz!r}: must be > 0 or None')
        if layout not in ('twin', 'basis'):
            raise ValueError(f"layout = {layout!r}: must be 'twin' or 'basis'")
        if time_kind not in ('auto', 'duration', 'timestamp'):
            raise ValueError(f"time_kind = {time_kind!r}: must be 'auto', 'duration' or"
                             " 'timestamp'")
        if int(mode_frames) < 2:
            raise ValueError(f'mode_frames = {mode_frames!r}: must be >= 2')
        if int(batch_samples) < 1 or not float(max_latency) >= 0.0:
            raise ValueError(f'batch_samples = {batch_samples!r} must be >= 1 and max_latency ='
                             f' {max_latency!r} >= 0')
        if vm_max is not None and not float(vm_max) > 0.0:
            raise ValueError(f'vm_max = {vm_max!r}: must be > 0 Pa or None')
        self.path = None if path is None else str(path)
        self.address = None if address is None else grpc_url(address)
        self.max_mesh_hz = float(max_mesh_hz)
        self.max_series_hz = None if max_series_hz is None else float(max_series_hz)
        self.mode_frames = int(mode_frames)
        self.mode_amplitude = float(mode_amplitude)
        self.flush_timeout = float(flush_timeout)
        self.warning_interval = float(warning_interval)
        self.layout = layout
        self.batch_samples = int(batch_samples)
        self.max_latency = float(max_latency)
        self.time_kind = time_kind
        self._timestamps = None
        self._first_ns = 0
        self._mode_peaks = {}     # entity -> peak-deflected positions, waiting for a stamp
        self.error = None
        self.live = False
        self.samples = 0          # input samples received by log_block
        self.rows = 0             # scalar rows sent (all series)
        self.mesh_updates = 0
        self.warnings = 0
        self._lock = threading.Lock()
        self._closed = False
        self._geometry = mesh_geometry(gearset) if gearset is not None else None
        self._vm_max = None if vm_max is None else float(vm_max)
        self._basis = None
        self._surfaces = None
        self._reference_s = 0.0 if self._geometry is None else self._geometry.reference_s
        self._next_mesh_t = None
        self._queues = {}         # entity -> [(stamps ns, values)] not sent yet
        self._queued = 0
        self._last_send = time.monotonic()
        self._pending = {}        # entity -> partial decimation window (stamps ns, values)
        self._window = None
        self._last_warning = {}
        self._lut = colormap('turbo')
        self._lut_packed = pack_rgba(self._lut)
        self._extent = {}         # entity -> [min, max] of the display values sent
        self._peak_carry = None   # colour-peak candidates after the last surface update
        self.compact = bool(compact)
        self._watch = None
        if resonance is not None:
            self._watch = ResonanceWatch(resonance.modes, resonance.teeth,
                                         getattr(resonance, 'harmonics', 4),
                                         getattr(resonance, 'band', 0.10))
        elif gearset is not None and layout == 'twin':
            from gear_twin.model.resonance import modes_of
            self._watch = ResonanceWatch(modes_of(gearset, basis=basis), gearset.pinion.teeth)

        sinks = []
        if self.path is not None:
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(self.path))
        if self.address is not None:
            reason = probe_viewer(self.address, timeout=connect_timeout)
            if reason is None:
                sinks.append(rr.GrpcSink(self.address))
                self.live = True
            else:
                self._report(reason + ('; recording to file only' if sinks else
                                       '; nothing is recorded'))
        self.recording = rr.RecordingStream(application_id, recording_id=recording_id,
                                            default_enabled=bool(sinks))
        self.enabled = bool(sinks)
        if sinks:
            try:
                self.recording.set_sinks(*sinks)
            except RuntimeError as exc:            # e.g. the .rrd cannot be created
                raise OSError(f'rerun recording {self.path or self.address}: {exc}') from exc
        if self.enabled:
            self._send_properties(gearset, basis)
        if layout == 'twin':
            self._log_static_styling()
        self._log_geometry()
        if basis is not None:
            self.log_basis(basis)
        else:
            self._send_blueprint()

    # -- public API ---------------------------------------------------------------------------

    def log_basis(self, basis):
        """Log the basis: gear surfaces (static), animated mode shapes and the mode table."""
        with self._lock:
            self._basis = basis
            self._surfaces = None
            self._reference_s = reference_contact_s(basis, self._reference_s)
            if _get(basis, 'surface_vertices') is not None:
                centres = self._centres(basis)
                self._surfaces = gear_surfaces(
                    basis, centres,
                    teeth=None if self._geometry is None else self._geometry.teeth)
                self._log_surfaces(centres)
                self._log_modes(basis)
                self._send_mode_peaks()
                if self._geometry is not None and self.layout == 'twin':
                    if self._vm_max is None:
                        self._vm_max = default_vm_max(basis, self._surfaces,
                                                      self._geometry.rated_force)
                    self._log_colour_bar()
            if _get(basis, 'frequencies') is not None:
                self.recording.log('modes/table', rr.TextDocument(
                    mode_table_markdown(basis), media_type=rr.MediaType.MARKDOWN), static=True)
            self._send_blueprint()

    def log_block(self, block, stamp_end_ns=None):
        """
        Log one TwinBlock (or any object with the same array fields) at its stamps.

        Without stamp_end_ns the timeline is the block's own time `t` (s). With it (int, ns: the
        stamp the node puts on the block's last published message) the samples are placed at
        stamp_end_ns - (t[-1] - t), so the recording's timeline is the message stamps.
        """
        with self._lock:
            if self._closed:
                raise RuntimeError('RerunLogger.log_block after close()')
            t = np.asarray(block.t, dtype=np.float64)
            if t.ndim != 1:
                raise ValueError(f'block.t: expected a 1-D array, got shape {t.shape}')
            if t.size == 0:
                return
            arrays = {}
            for series in SERIES:
                value = getattr(block, series.field, None)
                if value is None:
                    continue
                value = np.asarray(value, dtype=np.float64)
                if value.shape != t.shape:
                    raise ValueError(f'block.{series.field}: shape {value.shape} differs from'
                                     f' block.t {t.shape}')
                arrays[series.entity] = value if series.scale == 1.0 else series.display(value)
            ns = self._stamps_ns(t, stamp_end_ns)
            self.samples += t.size
            if self.enabled:
                for entity, value in arrays.items():
                    self._queues.setdefault(entity, []).append((ns, value))
                    self._grow_extent(entity, value)
                self._queue_block_scalars(block, ns[-1:])
                self._queued += t.size
                if (self._queued >= self.batch_samples
                        or time.monotonic() - self._last_send >= self.max_latency):
                    self._drain()
                if self.max_mesh_hz > 0.0:
                    self._log_mesh_state(block, t, ns)
            for text in getattr(block, 'warnings', ()) or ():
                self._warning(self._warning_stamp(str(text), block, t, ns), str(text), 'WARN')
            speed = getattr(block, 'speed', None)
            factor = getattr(block, 'dynamic_factor', None)
            if self._watch is not None and speed is not None and factor is not None:
                dt = (t[-1] - t[0]) / (t.size - 1) if t.size > 1 else 1e-3
                for stamp, text in self._watch.update(
                        ns, np.asarray(speed, np.float64), np.asarray(factor, np.float64),
                        getattr(block, 'force_dynamic', None),
                        stride=max(1, int(round(1e-3 / dt)) if dt > 0.0 else 1)):
                    self._warning(stamp, text, 'WARN')

    def log_warning(self, t, text, level='WARN'):
        """Log a warning (or `level` INFO/ERROR) text entry at stamp t (s)."""
        with self._lock:
            self._warning(int(round(float(t) * 1e9)), str(text), level)

    def flush(self):
        """Send the queued series and flush the sinks (a partial decimation window waits)."""
        with self._lock:
            if self.enabled and not self._closed:
                self._drain()
            self._flush()

    def close(self):
        """Flush the decimation buffer and all sinks, then disconnect; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            if self.enabled and self._watch is not None:
                for stamp, text in self._watch.finish():    # crossings open at the end
                    self._warning(stamp, text, 'WARN')
            self._closed = True
            if self.enabled:
                self._drain(final=True)
                self._send_blueprint(final=True)  # now with y-ranges that contain the data
            self._flush()
            try:
                self.recording.disconnect()
            except RuntimeError as exc:
                self._report(f'rerun disconnect failed: {exc}')
            if self.enabled and self.compact and self.path is not None:
                reason = compact_rrd(self.path)
                if reason:
                    self._report(reason)

    def __enter__(self):
        """Return self (use as a context manager that closes on exit)."""
        return self

    def __exit__(self, *exc):
        """Close the recording."""
        self.close()

    # -- internals ----------------------------------------------------------------------------

    def _report(self, message):
        self.error = message
        _LOG.warning('gear_twin.viz.logger: %s', message)

    def _flush(self):
        if not self.enabled:
            return
        try:
            self.recording.flush(timeout_sec=self.flush_timeout)
        except RuntimeError as exc:
            self._report(f'rerun flush failed: {exc}')

    def _send_blueprint(self, final=False):
        """
        Send the layout: at the start only to a live viewer, always at close (with y-ranges).

        A file gets one blueprint, the final one (the viewer would otherwise pick between
        several stores).
        """
        if self.enabled and (final or self.live):
            self.recording.send_blueprint(
                blueprint(self._basis, series=self.layout == 'twin', ranges=self.ranges(),
                          vm_max=self._vm_max if self._surfaces is not None else None,
                          mesh_hz=self.max_mesh_hz),
                make_active=True, make_default=True)

    def ranges(self):
        """Return {plot origin: (lo, hi)}: y-ranges containing everything sent so far."""
        out = {}
        for row in PLOTS:
            for view in row:
                ext = [e for entity, e in self._extent.items()
                       if entity == view.origin or entity.startswith(view.origin + '/')]
                if ext:
                    out[view.origin] = data_range(
                        min(e[0] for e in ext), max(e[1] for e in ext),
                        LEGEND_HEADROOM * view.legend)
        return out

    def _grow_extent(self, entity, value):
        """Widen the entity's [min, max] by the finite display values (1-D array)."""
        if value.size == 0:
            return
        lo, hi = float(np.min(value)), float(np.max(value))
        if not (math.isfinite(lo) and math.isfinite(hi)):
            finite = value[np.isfinite(value)]
            if finite.size == 0:
                return
            lo, hi = float(finite.min()), float(finite.max())
        old = self._extent.get(entity)
        self._extent[entity] = [lo, hi] if old is None else [min(old[0], lo), max(old[1], hi)]

    def _warning_stamp(self, text, block, t, ns):
        """
        Stamp (ns) of a block warning: where its condition occurred in the block.

        The twin makes its resonance texts at the block's mean speed: they are stamped at the
        sample nearest that speed. Contact loss: the first sample off the drive flank. Anything
        else: the block's last sample.
        """
        speed = getattr(block, 'speed', None)
        contact = getattr(block, 'contact', None)
        if text.startswith('resonance') and speed is not None and np.size(speed) == t.size:
            v = np.asarray(speed, np.float64)
            return int(ns[int(np.argmin(np.abs(v - v.sum() / v.size)))])
        if text.startswith('contact loss') and contact is not None and \
                np.size(contact) == t.size:
            off = np.flatnonzero(np.asarray(contact) != 1)
            if off.size:
                return int(ns[off[0]])
        return int(ns[-1])

    def _log_colour_bar(self):
        """Log the von Mises colour scale as an image with tick labels (`legend/von_mises`)."""
        image, positions, labels = colour_bar(self._lut, self._vm_max)
        self.recording.log('legend/von_mises', rr.Image(image), static=True)
        self.recording.log('legend/von_mises/ticks', rr.Points2D(
            positions, labels=labels, show_labels=True, radii=[1.0],
            colors=[(90, 90, 90)]), static=True)        # readable on light and dark

    def _send_properties(self, gearset, basis):
        """Name the recording and store what it was made from (gear set, hashes, versions)."""
        from gear_twin import __version__
        name = getattr(gearset, 'name', None) or 'gear set'
        self.recording.send_recording_name(f'gear_twin {self.layout}: {name}')
        values = {'gear_twin_version': __version__, 'rerun_sdk_version': rr.__version__,
                  'gear_set': name}
        if gearset is not None:
            from gear_twin.model.params import config_hash
            values['config_hash'] = config_hash(gearset)
        if basis is not None:
            values['basis_fe_hash'] = str(_get(basis, 'config_hash', ''))
        self.recording.send_property('gear_twin', rr.AnyValues(**values))

    def _log_static_styling(self):
        for series in SERIES + BLOCK_SERIES:
            # MinMax: a zoomed-out plot shows the envelope of the samples under each pixel, so
            # the mesh-period swings and the resonance peaks stay visible (the viewer's default,
            # MinMaxAverage, draws their average).
            self.recording.log(series.entity, rr.SeriesLines(
                colors=[series.color], names=[series.name], widths=[1.5],
                aggregation_policy=rr.components.AggregationPolicy.MinMax), static=True)

    def _centres(self, basis):
        """Axis positions (2, 3): gear set, else the basis's mesh metadata, else centroids."""
        if self._geometry is not None:
            return np.array([[0.0, 0.0, 0.0], [self._geometry.centre_distance, 0.0, 0.0]])
        a = _mesh_metadata(basis).get('centre_distance')
        if isinstance(a, (int, float)) and a > 0.0:
            return np.array([[0.0, 0.0, 0.0], [float(a), 0.0, 0.0]])
        vertices = np.asarray(_get(basis, 'surface_vertices'), dtype=np.float64)
        owner = np.asarray(_get(basis, 'surface_vertex_gear'))
        centres = np.zeros((2, 3))
        for g in range(2):
            if np.any(owner == g):
                centres[g, :2] = vertices[owner == g, :2].mean(axis=0)
        return centres

    def _log_geometry(self):
        """Log the static pair geometry: gear frames, base and tip circles, line of action."""
        g = self._geometry
        if g is None:
            return
        rec = self.recording
        rec.log('world/wheel', rr.Transform3D(translation=[g.centre_distance, 0.0, 0.0]),
                static=True)
        angle = np.linspace(0.0, 2.0 * math.pi, 361)
        ring = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], axis=-1)
        for k, name in enumerate(GEAR_NAMES):
            rec.log(f'world/{name}/circles', rr.LineStrips3D(
                [ring * g.base_radius[k], ring * g.tip_radius[k]],
                colors=[(120, 120, 120), (180, 180, 180)], radii=[0.0002, 0.0002],
                labels=[f'{name} base circle', f'{name} tip circle'], show_labels=False),
                static=True)
        t2 = g.t1 + g.line_of_action * g.direction
        a_e = g.contact_point(np.array([0.0, g.path_of_contact]))
        rec.log('world/geometry/line_of_action', rr.LineStrips3D(
            [[g.t1, t2], a_e], colors=[(150, 150, 150), (255, 200, 0)],
            radii=[0.0002, 0.0006], labels=['line of action T1-T2', 'path of contact A-E'],
            show_labels=False), static=True)

    def _log_surfaces(self, centres):
        """Log both surfaces (static, relative to their axes) and the axis positions."""
        for name, surface, centre in zip(GEAR_NAMES, self._surfaces, centres):
            self.recording.log(f'world/{name}', rr.Transform3D(translation=centre), static=True)
            if surface.vertices.shape[0]:
                self.recording.log(f'world/{name}/rotor/surface', rr.Mesh3D(
                    vertex_positions=surface.vertices, triangle_indices=surface.triangles,
                    vertex_normals=surface.normals), static=True)

    def _log_modes(self, basis):
        shapes = _get(basis, 'surface_mode_shapes')
        freq = _get(basis, 'frequencies')
        if shapes is None or freq is None:
            return
        shapes = np.asarray(shapes)
        mode_gear = _get(basis, 'mode_gear')
        frames = np.arange(self.mode_frames)
        wave = np.sin(2.0 * math.pi * frames / self.mode_frames)
        for i in range(shapes.shape[0]):
            g = int(mode_gear[i]) if mode_gear is not None else 0
            surface = self._surfaces[g]
            if surface.vertices.shape[0] == 0:
                continue
            phi = np.asarray(shapes[i][surface.vertex_index], dtype=np.float64)
            magnitude = np.linalg.norm(phi, axis=1)
            peak = float(magnitude.max())
            if not peak > 0.0:
                continue
            size = float(np.max(np.linalg.norm(surface.vertices[:, :2], axis=1)))
            scale = self.mode_amplitude * size / peak
            positions = (surface.vertices[None, :, :]
                         + (scale * wave)[:, None, None] * phi[None, :, :]).astype(np.float32)
            entity = mode_entity(basis, i)
            colours = self._lut[np.clip((255.0 * magnitude / peak).astype(int), 0, 255)]
            self.recording.log(entity, rr.Mesh3D.from_fields(
                triangle_indices=surface.triangles, vertex_normals=surface.normals,
                vertex_colors=colours), static=True)
            self.recording.send_columns(
                entity, indexes=[rr.TimeColumn(MODE_TIMELINE, sequence=frames)],
                columns=rr.Mesh3D.columns(
                    vertex_positions=positions.reshape(-1, 3)).partition(
                        np.full(self.mode_frames, surface.vertices.shape[0])))
            if self.layout == 'twin':
                # Also shown on the `stamp` timeline (deflected at its peak) once the first stamp
                # fixes that timeline's type: the twin recording opens on `stamp`.
                self._mode_peaks[entity] = (surface.vertices + scale * phi).astype(np.float32)
            top = surface.vertices[np.argmax(surface.vertices[:, 1])]
            self.recording.log(f'{entity}/label', rr.Points3D(
                [top], labels=[mode_label(basis, i)], show_labels=True, radii=[0.0005],
                colors=[(255, 255, 255)]), static=True)

    def _queue_block_scalars(self, block, ns_end):
        """
        Queue the block scalars (damage, remaining life) at the block's last stamp.

        Remaining life is capped at the `window` topic's LIFE_CLAMP (1e15 s; inf while nothing
        is damaged), so the plot reads as the topic does; zero damage has no log10: not logged.
        """
        from gear_twin.twin.windows import LIFE_CLAMP
        for series in BLOCK_SERIES:
            value = getattr(block, series.field, None)
            if value is None:
                continue
            value = float(value)
            if series.field.startswith('life_remaining') and not value < LIFE_CLAMP:
                value = LIFE_CLAMP
            shown = series.display(np.array([value]))
            if np.isfinite(shown[0]):
                self._queues.setdefault(series.entity, []).append((ns_end, shown))
                self._grow_extent(series.entity, shown)

    def _drain(self, final=False):
        """
        Send the queued samples: one columnar chunk per entity for all queued blocks.

        Small blocks (a live node's windows) are batched up to `batch_samples` or
        `max_latency` seconds, so the per-call cost of rerun is paid per batch, not per block.
        final also sends the last, partial decimation window.
        """
        queues, self._queues, self._queued = self._queues, {}, 0
        self._last_send = time.monotonic()
        columns = {}
        for entity, parts in queues.items():
            if len(parts) == 1:
                ns, value = parts[0]
            else:
                ns = np.concatenate([p[0] for p in parts])
                value = np.concatenate([p[1] for p in parts])
            if self.max_series_hz is None or entity in _BLOCK_ENTITIES:
                key = id(ns)                            # blocks share one stamp array
                if key not in columns:
                    columns[key] = (ns, self._time_column(ns),
                                    np.arange(ns.size + 1, dtype=np.int32))
                _, time_column, offsets = columns[key]
                self.recording.send_columns(entity, indexes=[time_column],
                                            columns=[scalar_column(value, offsets)])
                self.rows += value.size
            else:
                self._decimate(entity, ns, value)
        if final:
            for entity, (ns, value) in self._pending.items():
                self._send_minmax(entity, ns, value, max(ns.size, 1))
            self._pending = {}

    def _decimate(self, entity, ns, value):
        """Send the full min/max windows of an entity's samples; keep the rest pending."""
        if self._window is None:
            dt = float(np.median(np.diff(ns))) * 1e-9 if ns.size > 1 else 0.0
            rate = 1.0 / dt if dt > 0.0 else self.max_series_hz
            self._window = max(1, int(round(2.0 * rate / self.max_series_hz)))
        old = self._pending.pop(entity, None)
        if old is not None:
            ns = np.concatenate([old[0], ns])
            value = np.concatenate([old[1], value])
        m = self._window
        n_full = (ns.size // m) * m
        if n_full < ns.size:
            self._pending[entity] = (ns[n_full:], value[n_full:])
        if n_full:
            self._send_minmax(entity, ns[:n_full], value[:n_full], m)

    def _send_minmax(self, entity, ns, value, m):
        """Send every window's minimum and maximum (in time order), at their own stamps."""
        n = ns.size // m
        if n == 0:
            return
        windows = value[:n * m].reshape(n, m)
        if not np.isfinite(windows).all():          # the twin never sends NaN; be safe anyway
            finite = np.isfinite(windows)
            low = np.argmin(np.where(finite, windows, np.inf), axis=1)
            high = np.argmax(np.where(finite, windows, -np.inf), axis=1)
        else:
            low = np.argmin(windows, axis=1)
            high = np.argmax(windows, axis=1)
        pick = np.sort(np.stack([low, high], axis=1), axis=1)
        index = (np.arange(n)[:, None] * m + pick).ravel()
        self._send_scalars(entity, ns[index], value[index])

    def _send_scalars(self, entity, ns, value):
        """Send one scalar series chunk at stamps ns (int64 ns)."""
        self.recording.send_columns(entity, indexes=[self._time_column(ns)],
                                    columns=[scalar_column(value)])
        self.rows += value.size

    def _warning(self, t, text, level):
        """Log text at stamp t (ns) unless the same text was logged less than an interval ago."""
        self._decide_time_kind(t)
        last = self._last_warning.get(text)
        if last is not None and 0 <= t - last < self.warning_interval * 1e9:
            return
        if len(self._last_warning) > 1000:           # texts with numbers in them: stay bounded
            self._last_warning.clear()
        self._last_warning[text] = t
        self.warnings += 1
        if self.enabled and not self._closed:
            self.recording.send_columns(
                'warnings', indexes=[self._time_column(np.array([t], np.int64))],
                columns=rr.TextLog.columns(text=[text], level=[level]))

    def _stamps_ns(self, t, stamp_end_ns):
        """Return the int64 ns stamps of the block's samples (see log_block)."""
        if stamp_end_ns is None:
            ns = np.round(t * 1e9).astype(np.int64)
        else:
            ns = int(stamp_end_ns) - np.round((t[-1] - t) * 1e9).astype(np.int64)
        self._decide_time_kind(int(ns[0]))
        return ns

    def _decide_time_kind(self, ns):
        """Fix the timeline type at the first stamp (rerun cannot change it later)."""
        if self._timestamps is None:
            self._timestamps = self.time_kind == 'timestamp' or (
                self.time_kind == 'auto' and ns > EPOCH_THRESHOLD_NS)
            self._first_ns = ns
        self._send_mode_peaks()

    def _send_mode_peaks(self):
        """Send the queued peak mode shapes on `stamp` at the first stamp of the recording."""
        if not self._mode_peaks or self._timestamps is None or not self.enabled:
            return
        peaks, self._mode_peaks = self._mode_peaks, {}
        column = self._time_column(np.array([self._first_ns], dtype=np.int64))
        for entity, positions in peaks.items():
            self.recording.send_columns(entity, indexes=[column], columns=rr.Mesh3D.columns(
                vertex_positions=positions).partition([positions.shape[0]]))

    def _time_column(self, ns):
        """Return the `stamp` TimeColumn of int64 ns values (duration, or epoch timestamp)."""
        if self._timestamps:
            return rr.TimeColumn(TIMELINE, timestamp=ns.astype('datetime64[ns]'))
        return rr.TimeColumn(TIMELINE, duration=ns.astype('timedelta64[ns]'))

    def _mesh_times(self, t):
        """Return the indices into t of the surface updates due in this block (1 / max_mesh_hz)."""
        period = 1.0 / self.max_mesh_hz
        if self._next_mesh_t is None:
            self._next_mesh_t = float(t[0])
        if self._next_mesh_t > t[-1]:
            return np.zeros(0, dtype=np.int64)
        times = np.arange(self._next_mesh_t, float(t[-1]) + 0.5 * period * 1e-9, period)
        self._next_mesh_t = float(times[-1]) + period
        return np.clip(np.searchsorted(t, times, side='left'), 0, t.size - 1)

    def _log_mesh_state(self, block, t, ns):
        g = self._geometry
        if g is None:
            return
        phase = getattr(block, 'mesh_phase', None)
        force = getattr(block, 'force_dynamic', None)
        if phase is None or force is None:
            return
        phase_all = np.mod(np.asarray(phase, dtype=np.float64), 1.0)
        force_all = np.clip(np.asarray(force, dtype=np.float64), 0.0, None)
        contact = getattr(block, 'contact', None)
        engaged_all = (np.ones(t.size, bool) if contact is None
                       else np.asarray(contact) != 0)
        index = self._mesh_times(t)
        colour = self._surfaces is not None and self._basis is not None
        if index.size == 0:
            if colour:
                self._carry_peaks(phase_all, force_all, engaged_all, index)
            return
        phase = phase_all[index]
        force = force_all[index]
        s = self._pair_s(phase)
        load = force[:, None] * load_share(self._basis, phase, np.isfinite(s[:, 1]))
        load = np.where(np.isfinite(s) & engaged_all[index][:, None], load, 0.0)
        stamps = [self._time_column(ns[index])]
        # Turn the meshed FE position (reference teeth touching at reference_s) so that the
        # reference pair touches at s_0 = phase p_b: roll length / base radius, wheel opposite.
        roll = phase * g.base_pitch - self._reference_s
        angles = (roll / g.base_radius[0], -roll / g.base_radius[1])
        # The rotation goes on a child of the translated axis frame: rerun 0.41 takes an
        # entity's transform from its latest row, so a temporal rotation on `world/wheel` would
        # drop its static translation and draw the wheel on top of the pinion.
        for name, angle in zip(GEAR_NAMES, angles):
            self.recording.send_columns(f'world/{name}/rotor', indexes=stamps,
                                        columns=rr.Transform3D.columns(
                                            quaternion=_quaternions_z(angle)))
        self._log_contact_lines(stamps, s, load)
        if colour:
            fields = self._peak_fields(phase_all, force_all, engaged_all, index)
            for name, surface, field in zip(GEAR_NAMES, self._surfaces, fields):
                nv = surface.vertices.shape[0]
                if nv == 0 or surface.vm_unit is None:
                    continue
                level = np.clip(field * np.float32(255.0 / self._vm_max), 0.0, 255.0)
                colours = self._lut_packed[np.nan_to_num(level).astype(np.intp)].ravel()
                self.recording.send_columns(
                    f'world/{name}/rotor/surface', indexes=stamps,
                    columns=[rr.ComponentColumn(
                        rr.Mesh3D.descriptor_vertex_colors(),
                        rr.components.ColorBatch(pa.array(colours)),
                        offsets=np.arange(0, colours.size + 1, nv, dtype=np.int32))])
        self.mesh_updates += index.size

    def _pair_s(self, phase):
        """Contact positions s (K, 2) of pairs 0, 1 at mesh phases (K,) (NaN: out of mesh)."""
        g = self._geometry
        s = (phase[:, None] + np.arange(2.0)[None, :]) * g.base_pitch
        return np.where(s <= g.path_of_contact * (1.0 + 1e-12), s, np.nan)

    def _candidates(self, phase, force, engaged, interval):
        """
        Per (update interval, mesh-phase bin): the sample of the largest load, as key arrays.

        The field is linear in the pair loads and depends on the mesh phase only through the
        contact positions, so its per-vertex peak over an interval is (up to the variation
        within one of PEAK_PHASE_BINS bins) the peak over these few samples.
        """
        load = np.where(engaged, force, 0.0)
        bins = np.minimum((phase * PEAK_PHASE_BINS).astype(np.int64), PEAK_PHASE_BINS - 1)
        key = interval * PEAK_PHASE_BINS + bins
        order = np.lexsort((load, key))
        last = np.r_[key[order][1:] != key[order][:-1], True]
        pick = order[last]
        return interval[pick], phase[pick], load[pick]

    def _carry_peaks(self, phase, force, engaged, index):
        """Keep the candidates of the samples after the block's last update for the next one."""
        start = int(index[-1]) + 1 if index.size else 0
        if start >= phase.size:
            return
        sl = slice(start, None)
        _, p, f = self._candidates(phase[sl], force[sl], engaged[sl],
                                   np.zeros(phase.size - start, np.int64))
        if self._peak_carry is not None:
            _, p, f = self._candidates(np.r_[self._peak_carry[0], p],
                                       np.r_[self._peak_carry[1], f],
                                       np.ones(self._peak_carry[0].size + p.size, bool),
                                       np.zeros(self._peak_carry[0].size + p.size, np.int64))
        self._peak_carry = (p, f)

    def _peak_fields(self, phase, force, engaged, index):
        """
        Per-vertex peak von Mises (K, Vg) of each gear over each update's interval.

        Update k covers the samples after update k - 1 up to and including its own (the first
        one of a block also the samples the previous block held after its last update).
        """
        n = phase.size
        interval = np.searchsorted(index, np.arange(n), side='left')   # sample -> update
        inside = interval < index.size
        iv, p, f = self._candidates(phase[inside], force[inside], engaged[inside],
                                    interval[inside])
        if self._peak_carry is not None:
            iv = np.r_[np.zeros(self._peak_carry[0].size, np.int64), iv]
            p = np.r_[self._peak_carry[0], p]
            f = np.r_[self._peak_carry[1], f]
            self._peak_carry = None
        self._carry_peaks(phase, force, engaged, index)
        s = self._pair_s(p)
        load = f[:, None] * load_share(self._basis, p, np.isfinite(s[:, 1]))
        load = np.where(np.isfinite(s), load, 0.0)
        s_grid = np.asarray(_get(self._basis, 's_grid'), dtype=np.float64)
        out = []
        for surface in self._surfaces:
            peak = np.zeros((index.size, surface.vertices.shape[0]), np.float32)
            out.append(peak)
            if surface.vm_pairs is None:
                continue
            for k0 in range(0, index.size, 8):       # 8 updates at a time: bounded memory
                lo, hi = np.searchsorted(iv, [k0, k0 + 8])
                if hi == lo:
                    continue
                part = iv[lo:hi]
                field = von_mises_field(surface, s_grid, s[lo:hi], load[lo:hi])
                starts = np.flatnonzero(np.r_[True, part[1:] != part[:-1]])
                peak[part[starts]] = np.maximum.reduceat(field, starts, axis=0)
        return out

    def _log_contact_lines(self, stamps, s, load):
        """Send the contact lines (one strip across the face width per loaded pair)."""
        g = self._geometry
        z = 0.5 * min(g.face_width)
        on = np.isfinite(s) & (load > 0.0)                   # (K, 2), row-major = strip order
        points = g.contact_point(s[on])                      # (M, 3)
        strips = np.stack([points - [0.0, 0.0, z], points + [0.0, 0.0, z]], axis=1)
        m = strips.shape[0]
        # No labels: at the mesh they would pile up on the line of action (the forces are in
        # the series plots).
        self.recording.send_columns(
            'world/contact_lines', indexes=stamps,
            columns=rr.LineStrips3D.columns(
                strips=list(strips),
                colors=np.full(m, 0xFF00FFFF, dtype=np.uint32),
                radii=np.full(m, 0.0008, np.float32)).partition(on.sum(axis=1)))
