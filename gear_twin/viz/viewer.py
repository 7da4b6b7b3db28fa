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
#: Mesh-phase bins of the colour-peak search over an update interval (see _candidates).
PEAK_PHASE_BINS = 32
#: Stamps beyond this (ns, ~1973) are taken as ROS wall-clock/epoch time when time_kind='auto'.
EPOCH_THRESHOLD_NS = 100_000_000 * 1_000_000_000

_LOG = logging.getLogger(__name__)


RPM = 30.0 / math.pi      # rad/s -> rpm


@dataclass(frozen=True)
class Series:
    """
    One scalar time series: block attribute, entity path, legend name, colour (RGB).

    The recording holds display values in the engineering unit named in `name` (kN, MPa, um,
    rpm): value = scale x (SI value), or log10 of that when log10 is set (non-positive values
    are not logged). The ROS topics and bags stay SI; only the recording is scaled.
    """

    field: str
    entity: str
    name: str
    color: tuple
    scale: float = 1.0
    log10: bool = False

    def display(self, si):
        """Return the display values (float64 array) of SI values."""
        value = np.asarray(si, dtype=np.float64) * self.scale
        if self.log10:
            with np.errstate(divide='ignore', invalid='ignore'):
                value = np.log10(value)
        return value

    def si(self, display):
        """Return the SI values of display values (the inverse of display)."""
        value = np.asarray(display, dtype=np.float64)
        return (10.0 ** value if self.log10 else value) / self.scale


SERIES = (
    Series('torque', 'series/input/torque', 'input torque T1 (N m)', (31, 119, 180)),
    Series('speed', 'series/input/speed', 'pinion speed n1 (rpm)', (44, 160, 44), RPM),
    Series('mesh_frequency', 'series/mesh/frequency', 'mesh frequency f_z (Hz)',
           (148, 103, 189)),
    Series('force_dynamic', 'series/force/dynamic', 'dynamic F_d (kN)', (214, 39, 40), 1e-3),
    Series('force_static', 'series/force/static', 'static F_s (kN)', (60, 60, 60), 1e-3),
    Series('dynamic_factor', 'series/dynamic_factor', 'K = F_d / F_s (-)', (255, 127, 14)),
    Series('deflection', 'series/mesh/deflection', 'mesh deflection x (µm)', (23, 190, 207),
           1e6),
    Series('contact', 'series/mesh/contact', 'contact (1, 0 open, -1)',
           (127, 127, 127)),
    Series('root_stress_pinion', 'series/stress/root_pinion', 'root pinion (MPa)',
           (31, 119, 180), 1e-6),
    Series('root_stress_wheel', 'series/stress/root_wheel', 'root wheel (MPa)',
           (44, 160, 44), 1e-6),
    Series('contact_stress', 'series/stress/contact', 'contact (MPa)', (214, 39, 40), 1e-6),
)
BLOCK_SERIES = (
    Series('damage_pinion', 'series/damage/pinion', 'log10 damage pinion (-)',
           (31, 119, 180), log10=True),
    Series('damage_wheel', 'series/damage/wheel', 'log10 damage wheel (-)', (44, 160, 44),
           log10=True),
    Series('life_remaining_pinion', 'series/life/pinion', 'log10 life pinion (h)',
           (31, 119, 180), 1.0 / 3600.0, log10=True),
    Series('life_remaining_wheel', 'series/life/wheel', 'log10 life wheel (h)',
           (44, 160, 44), 1.0 / 3600.0, log10=True),
)
SERIES_BY_ENTITY = {series.entity: series for series in SERIES + BLOCK_SERIES}
GEAR_NAMES = ('pinion', 'wheel')
_BLOCK_ENTITIES = frozenset(series.entity for series in BLOCK_SERIES)


@dataclass(frozen=True)
class PlotView:
    """
    A time-series view: title (with the unit), origin entity, legend entries and corner.

    legend = 0: no legend (one series, named by the title); n > 0: a legend of n entries in
    `corner`, over head room of LEGEND_HEADROOM x n of the data span above the data.
    """

    name: str
    origin: str
    legend: int = 0
    corner: str = 'LeftTop'


#: The twin layout's plots, top to bottom (a tuple: one row; rows of several share a line).
PLOTS = (
    (PlotView('Mesh force (kN)', 'series/force', 2),),
    (PlotView('Dynamic factor K (-)', 'series/dynamic_factor'),),
    (PlotView('Stress (MPa)', 'series/stress', 3),),
    (PlotView('Torque (N m)', 'series/input/torque'),
     PlotView('Speed (rpm)', 'series/input/speed'),
     PlotView('Mesh freq. (Hz)', 'series/mesh/frequency')),
    (PlotView('Deflection (µm)', 'series/mesh/deflection'),
     PlotView('Contact (1, 0 open, -1)', 'series/mesh/contact')),
    (PlotView('log10 damage (-)', 'series/damage', 2),       # rises: legend top left
     PlotView('log10 life (h)', 'series/life', 2, 'RightTop')),   # falls: top right
)
#: Head room above the data per legend entry (fraction of the data span): the legend sits there.
LEGEND_HEADROOM = 0.35


def compact_rrd(path, timeout=600.0):
    """
    Rewrite an .rrd file with `rerun rrd optimize` (chunks compacted); return None or the reason.

    The optimized copy replaces the file only when the tool succeeded; otherwise the file is
    left as it was and the reason (exit code and the tool's last line) is returned.
    """
    import os
    import subprocess
    import sys
    path = Path(path)
    tmp = path.with_name(path.name + '.optimize.rrd')
    cmd = [sys.executable, '-m', 'rerun_cli', 'rrd', 'optimize', str(path), '-o', str(tmp)]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired) as exc:
        tmp.unlink(missing_ok=True)
        return f'rerun rrd optimize {path}: {exc}; the recording is left uncompacted'
    if done.returncode != 0 or not tmp.is_file() or tmp.stat().st_size == 0:
        tmp.unlink(missing_ok=True)
        last = (done.stderr.strip().splitlines() or ['no output'])[-1]
        return (f'rerun rrd optimize {path} failed (exit {done.returncode}: {last}); the'
                ' recording is left uncompacted')
    os.replace(tmp, path)
    return None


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
    from gear_twin.model.geometry import involute, pair_geometry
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


def mode_entity(basis, i):
    """Return the entity path of mode i: number, frequency and gear, readable in the tree."""
    freq = float(np.asarray(_get(basis, 'frequencies'))[i])
    gear = _get(basis, 'mode_gear')
    name = f'_{GEAR_NAMES[int(gear[i])]}' if gear is not None else ''
    return f'modes/mode_{i + 1:02d}_{freq:.0f}Hz{name}'


def mode_entities(basis, max_modes=None):
    """Return the entity paths of the basis's modes (all, or the first max_modes)."""
    if basis is None or _get(basis, 'frequencies') is None:
        return []
    n = len(np.asarray(_get(basis, 'frequencies')))
    return [mode_entity(basis, i) for i in range(n if max_modes is None else min(n, max_modes))]


def data_range(low, high, headroom=0.0):
    """
    Return a y-range (lo, hi) that contains [low, high] with 5 % margins and head room on top.

    A flat series (low == high) gets +-5 % of its value (or +-1 when it is 0).
    """
    low, high = float(low), float(high)
    span = high - low
    if not span > 0.0:
        span = 0.1 * abs(high) if high != 0.0 else 2.0
        low, high = low - 0.5 * span, high + 0.5 * span
    return (low - 0.05 * span, high + (0.05 + headroom) * span)


def _time_series_view(view, ranges):
    """Return the TimeSeriesView of a PlotView; y-range from ranges {origin: (lo, hi)}."""
    kw = {}
    if view.origin in ranges:
        kw['axis_y'] = rrb.ScalarAxis(range=ranges[view.origin], zoom_lock=False)
    legend = (rrb.PlotLegend(corner=getattr(rrb.Corner2D, view.corner), visible=True)
              if view.legend else rrb.PlotLegend(visible=False))   # one series: the title
    return rrb.TimeSeriesView(origin=view.origin, name=view.name, plot_legend=legend, **kw)


def gears_view_name(vm_max=None, mesh_hz=None):
    """Return the 3D view's title: what the colours are and their scale."""
    what = 'peak von Mises'
    if mesh_hz:
        what += f' per {1e3 / mesh_hz:.0f} ms'
    if vm_max:
        what += f' 0–{vm_max / 1e6:.0f} MPa'
    return f'Gears: {what}'


MODES_VIEW = 'Mode shapes (pick one in the blueprint tree)'
MODE_COLOURS = 'colour |u| / max |u|: blue 0 → red 1'


def blueprint(basis=None, series=True, ranges=None, vm_max=None, mesh_hz=None):
    """
    Return the layout: time series on the left; gears, colour scale, modes, warnings right.

    ranges: {plot origin: (lo, hi)} y-ranges (display units) of the plots; vm_max (Pa) and
    mesh_hz name the colour scale in the 3D view's title. One mode view: every mode is an
    entity under `modes`, the first visible, the others switched on in the blueprint tree.
    series=False gives the layout of a basis-only recording (modes first, playing over
    `mode_phase`).
    """
    ranges = ranges or {}
    modes = mode_entities(basis)
    mode_view = None
    if modes:
        hidden = {}
        for entity in modes[1:]:
            hidden[entity] = rrb.EntityBehavior(visible=False)
            hidden[f'{entity}/label'] = rrb.EntityBehavior(visible=False)
        mode_view = rrb.Spatial3DView(origin='modes', name=f'{MODES_VIEW}; {MODE_COLOURS}',
                                      contents=['+ modes/**', '- modes/table'],
                                      overrides=hidden)
    table = rrb.TextDocumentView(origin='modes/table', name='Mode table')
    if not series:
        tabs = [v for v in (mode_view,) if v is not None]
        tabs.append(rrb.Spatial3DView(origin='world', name='Gear surfaces'))
        return rrb.Blueprint(
            rrb.Horizontal(rrb.Tabs(*tabs, name='Modal basis'), table, column_shares=[3, 1]),
            rrb.TimePanel(timeline=MODE_TIMELINE, play_state='playing', loop_mode='all'),
            collapse_panels=False)
    rows = []
    for row in PLOTS:
        views = [_time_series_view(v, ranges) for v in row]
        rows.append(views[0] if len(views) == 1 else rrb.Horizontal(*views))
    left = rrb.Vertical(*rows, name='Time series')
    gears = rrb.Horizontal(
        rrb.Spatial3DView(origin='world', name=gears_view_name(vm_max, mesh_hz)),
        rrb.Spatial2DView(origin='legend/von_mises', name='MPa'),
        column_shares=[4, 1])
    right = [gears]
    if mode_view is not None:
        right.append(rrb.Tabs(mode_view, table, name='Modes'))
    right.append(rrb.TextLogView(origin='warnings', name='Warnings', columns=rrb.TextLogColumns(
        timeline_columns=[rrb.encodings.TimelineColumn(TIMELINE)],
        text_log_columns=[rrb.encodings.TextLogColumn('EntityPath', visible=False),
                          rrb.encodings.TextLogColumn('LogLevel'),
                          rrb.encodings.TextLogColumn('Body')])))
    right = rrb.Vertical(*right, row_shares=[4, 3, 2] if len(right) == 3 else [3, 1])
    # The selection panel starts collapsed (room for the views), the blueprint tree stays: it
    # is the mode picker.
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[1, 1]),
                         rrb.TimePanel(timeline=TIMELINE, state='collapsed'),
                         rrb.SelectionPanel(state='collapsed'), collapse_panels=False)


def colour_bar(lut, top, ticks=5, width=24):
    """
    Return the colour scale as an image (256, width, 3) (top row = top) and its tick labels.

    Ticks: positions (ticks, 2) in image pixels right of the bar (rerun centres a label on its
    point) and labels in MPa of top (Pa).
    """
    image = np.repeat(lut[::-1, None, :3], width, axis=1)
    value = np.linspace(0.0, top, ticks)
    rows = 255.0 * (1.0 - value / top)
    positions = np.stack([np.full(ticks, width + 36.0), rows], axis=1)
    labels = [f'{v / 1e6:.0f} MPa' for v in value]
    return image, positions, labels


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
        _LOG.warning('gear_twin.viz.viewer: %s', message)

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
