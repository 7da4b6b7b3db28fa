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
  scalars `series/damage/*` and `series/life/*` at each block's last stamp.
- `world/pinion`, `world/wheel`: gear frames (axis position, rotation by the mesh phase);
  `.../surface`: the basis's surface mesh, vertex colours = current von Mises field (throttled
  to `max_mesh_hz` updates per simulated second); `.../circles`: base and tip circles;
  `world/contact_lines`: the contact lines of the loaded pairs, labelled with their force;
  `world/geometry/line_of_action`: line of action T1-T2 and path of contact A-E.
  The field is quasi-static, sum over pairs of (pair force) x (FE unit field at its s), with the
  dynamic mesh force of the block (no modal stress tensors; see `von_mises_field`).
- `modes/mode_NN`: mode shapes animated over the sequence timeline `mode_phase`; `modes/table`.
- `warnings`: `TextLog` entries.

Frame of the scene = frame of the basis's FE mesh (gear_twin.fe.mesh, docs/architecture.md):
z along both axes, pinion axis through the origin, wheel axis through (a, 0, 0); the pinion
drives counter-clockwise about +z, so the line of action runs from T1 (pinion base circle,
y < 0) to T2 and a tooth pair's contact point moves from A to E along it. The surfaces are
stored in the meshed position, where the reference teeth (tooth 0 of each gear) touch at
`reference_contact_s` (mesh metadata); the viewer turns each gear from there so that the
reference pair touches at s_0 = phase p_b, and puts the second pair's load on the tooth ahead.
"""

from dataclasses import dataclass
import json
import logging
import math
from pathlib import Path
import socket
import threading
import time
from urllib.parse import urlsplit

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

TIMELINE = 'stamp'
MODE_TIMELINE = 'mode_phase'
DEFAULT_PORT = 9876
#: Stamps beyond this (ns, ~1973) are taken as ROS wall-clock/epoch time when time_kind='auto'.
EPOCH_THRESHOLD_NS = 100_000_000 * 1_000_000_000

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class Series:
    """One scalar time series: block attribute, entity path, legend name, colour (RGB)."""

    field: str
    entity: str
    name: str
    color: tuple


SERIES = (
    Series('torque', 'series/input/torque', 'input torque T1 (N m)', (31, 119, 180)),
    Series('speed', 'series/input/speed', 'pinion speed (rad/s)', (44, 160, 44)),
    Series('mesh_frequency', 'series/mesh/frequency', 'mesh frequency (Hz)', (148, 103, 189)),
    Series('force_dynamic', 'series/force/dynamic', 'dynamic mesh force F_d (N)', (214, 39, 40)),
    Series('force_static', 'series/force/static', 'static mesh force F_s (N)', (60, 60, 60)),
    Series('dynamic_factor', 'series/dynamic_factor', 'dynamic factor K = F_d / F_s (-)',
           (255, 127, 14)),
    Series('deflection', 'series/mesh/deflection', 'mesh deflection x (m)', (23, 190, 207)),
    Series('contact', 'series/mesh/contact', 'contact (1 drive, 0 open, -1 back)',
           (127, 127, 127)),
    Series('root_stress_pinion', 'series/stress/root_pinion', 'root stress pinion (Pa)',
           (31, 119, 180)),
    Series('root_stress_wheel', 'series/stress/root_wheel', 'root stress wheel (Pa)',
           (44, 160, 44)),
    Series('contact_stress', 'series/stress/contact', 'contact stress (Pa)', (214, 39, 40)),
)
BLOCK_SERIES = (
    Series('damage_pinion', 'series/damage/pinion', 'Miner damage pinion (-)', (31, 119, 180)),
    Series('damage_wheel', 'series/damage/wheel', 'Miner damage wheel (-)', (44, 160, 44)),
    Series('life_remaining_pinion', 'series/life/pinion', 'remaining life pinion (s)',
           (31, 119, 180)),
    Series('life_remaining_wheel', 'series/life/wheel', 'remaining life wheel (s)',
           (44, 160, 44)),
)
GEAR_NAMES = ('pinion', 'wheel')
_BLOCK_ENTITIES = frozenset(series.entity for series in BLOCK_SERIES)


def grpc_url(address):
    """
    Return the rerun gRPC URL for a viewer address.

    Accepts a full URL (`rerun+http://host:port/proxy`), `host:port`, `host` or a bare port.
    """
    address = str(address).strip()
    if not address:
        raise ValueError('rerun viewer address is empty')
    if '://' in address:
        return address
    if address.isdigit():
        return f'rerun+http://127.0.0.1:{address}/proxy'
    if ':' not in address:
        address = f'{address}:{DEFAULT_PORT}'
    return f'rerun+http://{address}/proxy'


def probe_viewer(url, timeout=1.0):
    """
    Check that something listens at the viewer URL's host and port.

    Returns None when a TCP connection succeeds within `timeout` (s), otherwise the reason. The
    rerun gRPC client would otherwise retry in the background and block the final flush.
    """
    parts = urlsplit(url)
    host = parts.hostname or '127.0.0.1'
    try:
        port = parts.port or DEFAULT_PORT
    except ValueError as exc:
        return f'bad address {url!r}: {exc}'
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as exc:
        return f'no rerun viewer at {url} ({exc})'


def colormap(name='turbo'):
    """Return a (256, 4) uint8 RGBA lookup table of a matplotlib colormap."""
    from matplotlib import colormaps
    lut = colormaps[name](np.linspace(0.0, 1.0, 256))
    return np.round(lut * 255.0).astype(np.uint8)


def pack_rgba(rgba):
    """Pack (..., 4) uint8 RGBA into rerun's uint32 0xRRGGBBAA colours."""
    c = np.asarray(rgba, dtype=np.uint32)
    return (c[..., 0] << 24) | (c[..., 1] << 16) | (c[..., 2] << 8) | c[..., 3]


def scalar_column(values, offsets=None):
    """
    Return the `Scalars:scalars` column of a 1-D float64 array, one scalar per row.

    Same column as `rr.Scalars.columns(scalars=values)`, built straight from the Arrow array
    (about 4x faster for a million samples, which matters at 50 kHz).
    """
    values = np.ascontiguousarray(values, dtype=np.float64)
    if offsets is None:
        offsets = np.arange(values.size + 1, dtype=np.int32)
    return rr.ComponentColumn(rr.Scalars.descriptor_scalars(),
                              rr.components.ScalarBatch(pa.array(values)), offsets=offsets)


def vertex_normals(vertices, triangles):
    """Area-weighted unit vertex normals (V, 3) of a triangle mesh."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    face = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    normals = np.zeros_like(v)
    for k in range(3):
        np.add.at(normals, tri[:, k], face)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return (normals / np.where(length > 0.0, length, 1.0)).astype(np.float32)


def _get(obj, name, default=None):
    """Attribute or mapping item `name` of obj (a dataclass, an npz file or a dict)."""
    if isinstance(obj, dict) or hasattr(obj, 'files'):
        try:
            return obj[name]
        except KeyError:
            return default
    return getattr(obj, name, default)


def _rotation_z(angle):
    """Return the rotation matrix (3, 3) by angle (rad) about +z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quaternions_z(angles):
    """Quaternions (K, 4), xyzw, of rotations by angles (rad) about +z."""
    half = 0.5 * np.asarray(angles, dtype=np.float64)
    q = np.zeros((half.size, 4))
    q[:, 2] = np.sin(half)
    q[:, 3] = np.cos(half)
    return q


@dataclass(frozen=True)
class MeshGeometry:
    """The pair's geometry in the scene frame (m, rad), from a GearSet."""

    centre_distance: float
    base_pitch: float
    path_of_contact: float
    teeth: tuple              # (z1, z2)
    base_radius: tuple        # (r_b1, r_b2)
    tip_radius: tuple         # (r_a1, r_a2)
    face_width: tuple         # (b1, b2)
    t1: np.ndarray            # tangent point T1 on the pinion base circle (3,)
    direction: np.ndarray     # unit direction of the line of action, T1 -> T2 (3,)
    approach_start: float     # T1A (m)
    line_of_action: float     # T1T2 (m)
    rated_force: float        # static normal force at the rated torque (N)
    reference_s: float        # s (m) where the reference teeth touch in the meshed position

    def contact_point(self, s):
        """Points (..., 3) of the path of contact at s (m) from A, z = 0."""
        s = np.asarray(s, dtype=np.float64)
        return self.t1 + (self.approach_start + s)[..., None] * self.direction


def mesh_geometry(gearset):
    """Return the MeshGeometry of a GearSet (pinion drives counter-clockwise about +z)."""
    from gear_twin.geometry import involute, pair_geometry
    g = pair_geometry(gearset)
    alpha = g.working_pressure_angle
    # Pinion tooth 0 is centred on +x (fe.mesh); its drive (+psi) flank starts on the base circle
    # at psi_b and meets the line of action at roll length r_b1 (psi_b + alpha_w) from T1.
    psi_b = (g.pinion.pitch_thickness / (2.0 * g.pinion.pitch_radius)
             + float(involute(gearset.pinion.pressure_angle)))
    direction = np.array([math.sin(alpha), math.cos(alpha), 0.0])
    r_w1 = g.pinion.working_pitch_radius
    t1 = np.array([r_w1, 0.0, 0.0]) - r_w1 * math.sin(alpha) * direction
    return MeshGeometry(
        centre_distance=g.centre_distance, base_pitch=g.base_pitch,
        path_of_contact=g.path_of_contact,
        teeth=(g.pinion.teeth, g.wheel.teeth),
        base_radius=(g.pinion.base_radius, g.wheel.base_radius),
        tip_radius=(g.pinion.tip_radius, g.wheel.tip_radius),
        face_width=(gearset.pinion.face_width, gearset.wheel.face_width),
        t1=t1, direction=direction, approach_start=g.approach_start,
        line_of_action=g.line_of_action,
        rated_force=gearset.rating.torque / g.pinion.base_radius,
        reference_s=g.pinion.base_radius * (psi_b + alpha) - g.approach_start)


@dataclass(frozen=True)
class GearSurface:
    """One gear's surface mesh in its own rotating frame (axis through the frame origin)."""

    vertex_index: np.ndarray   # (Vg,) indices into the basis's surface vertices
    vertices: np.ndarray       # (Vg, 3) float32, relative to the gear axis (m)
    triangles: np.ndarray      # (Tg, 3) uint32, into vertices
    normals: np.ndarray        # (Vg, 3) float32
    vm_unit: np.ndarray        # (S, Vg) float32 von Mises per newton at s (Pa/N), or None
    ahead: np.ndarray          # (Vg,) vertex that maps onto the tooth ahead, -1: none
    vm_pairs: np.ndarray       # (2, S, Vg) float32 unit fields of pair 0 / pair 1, or None


def gear_surfaces(basis, centres, teeth=None, directions=(1.0, -1.0)):
    """
    Split the basis's surface mesh into the two gears, each relative to its axis.

    centres: the two axis positions (2, 3) in the basis frame. teeth (z1, z2) enable the map
    `ahead`: vertex v of tooth k + 1 (the tooth ahead in the rotation sense `directions`) takes
    the field of the reference tooth at the nearest vertex of the rotated position, so the load of
    the second pair in contact lands on the right tooth (nearest vertex within two median edges).
    """
    from scipy.spatial import cKDTree
    vertices = np.asarray(_get(basis, 'surface_vertices'), dtype=np.float64)
    triangles = np.asarray(_get(basis, 'surface_triangles'), dtype=np.int64)
    owner = np.asarray(_get(basis, 'surface_vertex_gear'), dtype=np.int64)
    vm = _get(basis, 'surface_vm_unit')
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f'surface_vertices: expected (V, 3), got {vertices.shape}')
    if owner.shape != (len(vertices),):
        raise ValueError(f'surface_vertex_gear: expected ({len(vertices)},), got {owner.shape}')
    if triangles.size and (triangles.min() < 0 or triangles.max() >= len(vertices)):
        raise ValueError('surface_triangles: index out of range of surface_vertices')
    surfaces = []
    for g in range(2):
        index = np.flatnonzero(owner == g)
        local = np.full(len(vertices), -1, dtype=np.int64)
        local[index] = np.arange(index.size)
        keep = np.all(owner[triangles] == g, axis=1) if triangles.size else np.zeros(0, bool)
        tri = local[triangles[keep]].astype(np.uint32)
        v = vertices[index] - np.asarray(centres[g], dtype=np.float64)
        unit = None
        if vm is not None and index.size:
            unit = np.asarray(vm, dtype=np.float32)[:, g, :][:, index]
        ahead = np.full(index.size, -1, dtype=np.int64)
        if teeth is not None and index.size and tri.size:
            edges = np.linalg.norm(v[tri[:, 0]] - v[tri[:, 1]], axis=1)
            tol = 2.0 * float(np.median(edges))
            back = v @ _rotation_z(-directions[g] * 2.0 * math.pi / teeth[g]).T
            dist, near = cKDTree(v).query(back, distance_upper_bound=tol)
            ahead = np.where(np.isfinite(dist), near, -1)
        pairs = None
        if unit is not None:
            # Pair 1 loads the tooth ahead: vertex v takes the reference field at ahead[v].
            pairs = np.stack([unit, np.where(ahead >= 0, unit[:, np.maximum(ahead, 0)], 0.0)
                              .astype(np.float32)])
        surfaces.append(GearSurface(
            vertex_index=index, vertices=v.astype(np.float32), triangles=tri,
            normals=vertex_normals(v, tri) if tri.size else np.zeros_like(v, np.float32),
            vm_unit=unit, ahead=ahead, vm_pairs=pairs))
    return tuple(surfaces)


def interpolation_weights(grid, s):
    """Return indices i (..,) and weights w such that f(s) = (1 - w) f[i] + w f[i + 1]."""
    grid = np.asarray(grid, dtype=np.float64)
    s = np.clip(np.asarray(s, dtype=np.float64), grid[0], grid[-1])
    i = np.clip(np.searchsorted(grid, s, side='right') - 1, 0, max(grid.size - 2, 0))
    if grid.size < 2:
        return i, np.zeros_like(s)
    w = (s - grid[i]) / (grid[i + 1] - grid[i])
    return i, np.clip(w, 0.0, 1.0)


def von_mises_field(surface, s_grid, s, load):
    """
    Quasi-static von Mises field (K, Vg) in Pa of one gear under the pair loads.

    s (K, 2): contact positions of pairs j = 0, 1 (m, NaN: out of mesh); load (K, 2) normal force
    on each pair (N). Pair 0 loads the reference tooth, pair 1 the tooth ahead (map `ahead`).
    """
    k = s.shape[0]
    field = np.zeros((k, surface.vertices.shape[0]), dtype=np.float32)
    if surface.vm_pairs is None:
        return field
    last = len(s_grid) - 1
    for j in range(s.shape[1]):
        active = np.isfinite(s[:, j]) & (load[:, j] > 0.0)
        if not np.any(active):
            continue
        i, w = interpolation_weights(s_grid, np.where(active, s[:, j], s_grid[0]))
        f = load[:, j] * active
        table = surface.vm_pairs[j]
        field += (f * (1.0 - w)).astype(np.float32)[:, None] * table[i]
        field += (f * w).astype(np.float32)[:, None] * table[np.minimum(i + 1, last)]
    return field


def default_vm_max(basis, surfaces, rated_force):
    """
    Top of the von Mises colour scale (Pa): twice the FE root stress at the rated force.

    The root stress (`root_stress_unit`) converges with the mesh, the peak of the surface field
    at the loaded line does not (a line load is singular), so the scale is tied to the root:
    rated load sits mid-scale and dynamic peaks up to K = 2 stay readable. Without a root
    table: 1.5 x the largest unit field.
    """
    root = _get(basis, 'root_stress_unit')
    if root is not None and np.size(root) and np.max(np.abs(root)) > 0.0:
        return 2.0 * rated_force * float(np.max(np.abs(root)))
    peak = max((float(np.max(x.vm_unit)) for x in surfaces
                if x.vm_unit is not None and x.vm_unit.size), default=0.0)
    return 1.5 * rated_force * peak if peak > 0.0 else 1.0


def load_share(basis, phase, double_contact=None):
    """
    Fraction of the mesh force on pairs j = 0, 1 at the mesh phases (K, 2).

    From the basis's FE `load_share` over `phase_grid` when present, otherwise an equal split in
    double contact (`double_contact`, bool (K,)) and all on pair 0 in single contact.
    """
    phase = np.mod(np.asarray(phase, dtype=np.float64), 1.0)
    grid = _get(basis, 'phase_grid') if basis is not None else None
    share = _get(basis, 'load_share') if basis is not None else None
    if grid is not None and share is not None and len(grid) > 1:
        grid = np.asarray(grid, dtype=np.float64)
        share = np.asarray(share, dtype=np.float64)
        return np.stack([np.interp(phase, grid, share[:, j], period=1.0) for j in range(2)],
                        axis=-1)
    double = np.zeros(phase.shape, bool) if double_contact is None else double_contact
    return np.stack([np.where(double, 0.5, 1.0), np.where(double, 0.5, 0.0)], axis=-1)


def _mesh_metadata(basis):
    """Return the FE mesh metadata dict stored in the basis's mesh_stats JSON ({} if none)."""
    try:
        stats = json.loads(str(np.asarray(_get(basis, 'mesh_stats', '{}'))))
        meta = stats.get('mesh_metadata', {}) if isinstance(stats, dict) else {}
        return meta if isinstance(meta, dict) else {}
    except (TypeError, ValueError):
        return {}


def reference_contact_s(basis, default):
    """Return s (m) where the basis's reference teeth touch (its mesh metadata), or default."""
    try:
        return float(_mesh_metadata(basis)['reference_contact_s'])
    except (TypeError, ValueError, KeyError):
        return default


def mode_table_markdown(basis):
    """Return a markdown table of the basis's modes (number, frequency, gear, damping)."""
    freq = np.asarray(_get(basis, 'frequencies'), dtype=np.float64)
    gear = _get(basis, 'mode_gear')
    damping = _get(basis, 'modal_damping')
    lines = ['# Modal basis', '',
             f'config_hash: `{_get(basis, "config_hash", "?")}`', '',
             '| mode | frequency (Hz) | gear | damping ratio |', '|---:|---:|:---|---:|']
    for i, f in enumerate(freq):
        name = GEAR_NAMES[int(gear[i])] if gear is not None else '?'
        zeta = f'{float(damping[i]):.4f}' if damping is not None else '?'
        lines.append(f'| {i + 1} | {f:.2f} | {name} | {zeta} |')
    stats = _get(basis, 'mesh_stats')
    if stats is not None:
        lines += ['', f'mesh: `{str(np.asarray(stats))}`']
    lines += ['', f'Modes animate over the `{MODE_TIMELINE}` timeline (select it in the time '
              'panel); amplitude exaggerated, colour = displacement magnitude.']
    return '\n'.join(lines)


def mode_label(basis, i):
    """Return the view name of mode i: number, frequency and gear."""
    freq = float(np.asarray(_get(basis, 'frequencies'))[i])
    gear = _get(basis, 'mode_gear')
    name = f' {GEAR_NAMES[int(gear[i])]}' if gear is not None else ''
    return f'mode {i + 1}: {freq:.1f} Hz{name}'


def blueprint(basis=None, series=True, max_mode_views=20):
    """
    Return the layout: time series on the left; gears, modes and warnings on the right.

    series=False gives the layout of a basis-only recording (modes first, playing over
    `mode_phase`).
    """
    tabs = []
    if series:
        tabs.append(rrb.Spatial3DView(origin='world', name='Gears: von Mises (Pa) + contact'))
    if basis is not None:
        n = min(len(np.asarray(_get(basis, 'frequencies'))), max_mode_views)
        tabs += [rrb.Spatial3DView(origin=f'modes/mode_{i:02d}', name=mode_label(basis, i))
                 for i in range(n)]
        tabs.append(rrb.TextDocumentView(origin='modes/table', name='Mode table'))
    if not series:
        tabs.append(rrb.Spatial3DView(origin='world', name='Gear surfaces'))
        return rrb.Blueprint(
            rrb.Horizontal(rrb.Tabs(*tabs, name='Modal basis'),
                           rrb.TextDocumentView(origin='modes/table', name='Mode table'),
                           column_shares=[3, 1]),
            rrb.TimePanel(timeline=MODE_TIMELINE, play_state='playing', loop_mode='all'),
            collapse_panels=False)
    left = rrb.Vertical(
        rrb.TimeSeriesView(origin='series/force', name='Mesh force (N)'),
        rrb.TimeSeriesView(origin='series/dynamic_factor', name='Dynamic factor K (-)'),
        rrb.TimeSeriesView(origin='series/stress', name='Root and contact stress (Pa)'),
        rrb.Horizontal(
            rrb.TimeSeriesView(origin='series/input/torque', name='Torque (N m)'),
            rrb.TimeSeriesView(origin='series/input/speed', name='Speed (rad/s)'),
            rrb.TimeSeriesView(origin='series/mesh/frequency', name='Mesh frequency (Hz)')),
        rrb.Horizontal(
            rrb.TimeSeriesView(origin='series/damage', name='Miner damage (-)'),
            rrb.TimeSeriesView(origin='series/mesh/deflection', name='Deflection (m)'),
            rrb.TimeSeriesView(origin='series/mesh/contact', name='Contact (1, 0 open, -1)')),
        name='Time series')
    right = rrb.Vertical(
        rrb.Tabs(*tabs, name='3D'),
        rrb.TextLogView(origin='warnings', name='Warnings'),
        row_shares=[3, 1])
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[1, 1]),
                         rrb.TimePanel(timeline=TIMELINE), collapse_panels=False)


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
    the viewer probe, flush_timeout (s) the final flush.
    Counters `samples`, `rows`, `mesh_updates`, `warnings` and `error` feed /diagnostics.
    """

    def __init__(self, basis=None, path=None, address=None, max_mesh_hz=25.0, gearset=None, *,
                 max_series_hz=None, vm_max=None, mode_frames=16, mode_amplitude=0.08,
                 application_id='gear_twin', recording_id=None, connect_timeout=1.0,
                 flush_timeout=60.0, warning_interval=1.0, layout='twin', time_kind='auto',
                 batch_samples=16384, max_latency=0.25):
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
                arrays[series.entity] = value
            ns = self._stamps_ns(t, stamp_end_ns)
            self.samples += t.size
            if self.enabled:
                for entity, value in arrays.items():
                    self._queues.setdefault(entity, []).append((ns, value))
                self._queue_block_scalars(block, ns[-1:])
                self._queued += t.size
                if (self._queued >= self.batch_samples
                        or time.monotonic() - self._last_send >= self.max_latency):
                    self._drain()
                if self.max_mesh_hz > 0.0:
                    self._log_mesh_state(block, t, ns)
            for text in getattr(block, 'warnings', ()) or ():
                self._warning(int(ns[-1]), str(text), 'WARN')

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
            self._closed = True
            if self.enabled:
                self._drain(final=True)
            self._flush()
            try:
                self.recording.disconnect()
            except RuntimeError as exc:
                self._report(f'rerun disconnect failed: {exc}')

    def __enter__(self):
        """Return self (use as a context manager that closes on exit)."""
        return self

    def __exit__(self, *exc):
        """Close the recording."""
        self.close()

    # -- internals ----------------------------------------------------------------------------

    def _report(self, message):
        self.error = message
        _LOG.warning('gear_twin.viewer: %s', message)

    def _flush(self):
        if not self.enabled:
            return
        try:
            self.recording.flush(timeout_sec=self.flush_timeout)
        except RuntimeError as exc:
            self._report(f'rerun flush failed: {exc}')

    def _send_blueprint(self):
        if self.enabled:
            self.recording.send_blueprint(
                blueprint(self._basis, series=self.layout == 'twin'),
                make_active=True, make_default=True)

    def _send_properties(self, gearset, basis):
        """Name the recording and store what it was made from (gear set, hashes, versions)."""
        from gear_twin import __version__
        name = getattr(gearset, 'name', None) or 'gear set'
        self.recording.send_recording_name(f'gear_twin {self.layout}: {name}')
        values = {'gear_twin_version': __version__, 'rerun_sdk_version': rr.__version__,
                  'gear_set': name}
        if gearset is not None:
            from gear_twin.params import config_hash
            values['config_hash'] = config_hash(gearset)
        if basis is not None:
            values['basis_fe_hash'] = str(_get(basis, 'config_hash', ''))
        self.recording.send_property('gear_twin', rr.AnyValues(**values))

    def _log_static_styling(self):
        for series in SERIES + BLOCK_SERIES:
            self.recording.log(series.entity, rr.SeriesLines(
                colors=[series.color], names=[series.name], widths=[1.5]), static=True)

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
                labels=[f'{name} base circle', f'{name} tip circle']), static=True)
        t2 = g.t1 + g.line_of_action * g.direction
        a_e = g.contact_point(np.array([0.0, g.path_of_contact]))
        rec.log('world/geometry/line_of_action', rr.LineStrips3D(
            [[g.t1, t2], a_e], colors=[(150, 150, 150), (255, 200, 0)],
            radii=[0.0002, 0.0006], labels=['line of action T1-T2', 'path of contact A-E']),
            static=True)

    def _log_surfaces(self, centres):
        """Log both surfaces (static, relative to their axes) and the axis positions."""
        for name, surface, centre in zip(GEAR_NAMES, self._surfaces, centres):
            self.recording.log(f'world/{name}', rr.Transform3D(translation=centre), static=True)
            if surface.vertices.shape[0]:
                self.recording.log(f'world/{name}/surface', rr.Mesh3D(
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
            entity = f'modes/mode_{i:02d}'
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
        """Queue the block scalars (damage, finite remaining life) at the block's last stamp."""
        for series in BLOCK_SERIES:
            value = getattr(block, series.field, None)
            if value is not None and math.isfinite(float(value)):
                self._queues.setdefault(series.entity, []).append(
                    (ns_end, np.array([float(value)])))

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
        index = self._mesh_times(t)
        if index.size == 0:
            return
        phase = np.mod(np.asarray(phase, dtype=np.float64)[index], 1.0)
        force = np.clip(np.asarray(force, dtype=np.float64)[index], 0.0, None)
        s = (phase[:, None] + np.arange(2.0)[None, :]) * g.base_pitch
        s = np.where(s <= g.path_of_contact * (1.0 + 1e-12), s, np.nan)
        contact = getattr(block, 'contact', None)
        engaged = np.ones(index.size, bool) if contact is None else \
            np.asarray(contact)[index] != 0
        load = force[:, None] * load_share(self._basis, phase, np.isfinite(s[:, 1]))
        load = np.where(np.isfinite(s) & engaged[:, None], load, 0.0)
        stamps = [self._time_column(ns[index])]
        # Turn the meshed FE position (reference teeth touching at reference_s) so that the
        # reference pair touches at s_0 = phase p_b: roll length / base radius, wheel opposite.
        roll = phase * g.base_pitch - self._reference_s
        angles = (roll / g.base_radius[0], -roll / g.base_radius[1])
        self.recording.send_columns('world/pinion', indexes=stamps, columns=rr.Transform3D.columns(
            quaternion=_quaternions_z(angles[0])))
        self.recording.send_columns('world/wheel', indexes=stamps, columns=rr.Transform3D.columns(
            quaternion=_quaternions_z(angles[1])))
        self._log_contact_lines(stamps, s, load)
        if self._surfaces is not None and self._basis is not None:
            s_grid = np.asarray(_get(self._basis, 's_grid'), dtype=np.float64)
            fields = [von_mises_field(surface, s_grid, s, load) for surface in self._surfaces]
            if self._vm_max is None:
                self._vm_max = default_vm_max(self._basis, self._surfaces, g.rated_force)
                self.recording.log('world/von_mises_scale', rr.TextDocument(
                    f'von Mises colour scale (turbo): 0 .. {self._vm_max / 1e6:.1f} MPa'
                    ' (contact spots above it saturate)'), static=True)
            for name, surface, field in zip(GEAR_NAMES, self._surfaces, fields):
                nv = surface.vertices.shape[0]
                if nv == 0 or surface.vm_unit is None:
                    continue
                level = np.clip(field * np.float32(255.0 / self._vm_max), 0.0, 255.0)
                colours = self._lut_packed[np.nan_to_num(level).astype(np.intp)].ravel()
                self.recording.send_columns(
                    f'world/{name}/surface', indexes=stamps,
                    columns=[rr.ComponentColumn(
                        rr.Mesh3D.descriptor_vertex_colors(),
                        rr.components.ColorBatch(pa.array(colours)),
                        offsets=np.arange(0, colours.size + 1, nv, dtype=np.int32))])
        self.mesh_updates += index.size

    def _log_contact_lines(self, stamps, s, load):
        """Send the contact lines (one strip across the face width per loaded pair)."""
        g = self._geometry
        z = 0.5 * min(g.face_width)
        on = np.isfinite(s) & (load > 0.0)                   # (K, 2), row-major = strip order
        points = g.contact_point(s[on])                      # (M, 3)
        strips = np.stack([points - [0.0, 0.0, z], points + [0.0, 0.0, z]], axis=1)
        pair = np.broadcast_to(np.arange(2), on.shape)[on]
        labels = [f'pair {j}: {f:.0f} N' for j, f in zip(pair, load[on])]
        m = len(labels)
        self.recording.send_columns(
            'world/contact_lines', indexes=stamps,
            columns=rr.LineStrips3D.columns(
                strips=list(strips), labels=labels,
                colors=np.full(m, 0xFF00FFFF, dtype=np.uint32),
                radii=np.full(m, 0.0008, np.float32)).partition(on.sum(axis=1)))
