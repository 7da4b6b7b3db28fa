"""
Gear surfaces of the rerun scene: meshes, colours, the von Mises field and the load share.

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
import math

import numpy as np
import pyarrow as pa
import rerun as rr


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
