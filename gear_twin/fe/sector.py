"""
Periodic one-tooth sector meshes of a gear, and the full ring rebuilt from copies of the sector.

``mesh_gear_sector(gearset, which, preset, order)`` meshes one tooth of one gear (the reference
tooth 0 of ``gear_twin.fe.mesh``, in the same pair placement: pinion about the origin, wheel about
(a, 0)) with the blank under it, between the two radial planes through the middles of the
neighbouring tooth spaces, at tooth-frame angles -pi/z (the *left* face) and +pi/z (the *right*
face). The right face is meshed as the image of the left face under the rotation by
alpha = 2 pi / z about the gear axis (``gmsh.model.mesh.setPeriodic``), so that the nodes pair
exactly: ``SectorMesh.left[i]`` rotated by alpha is ``SectorMesh.right[i]`` (checked to 1e-9 of
the tip radius after meshing, including the mid-edge nodes of 10-node tetrahedra).

Element sizes are those of the preset's *teeth in mesh* (``MeshSize.fine`` at the fillets,
flanks and root, ``tooth`` at the outline, ``body`` at the bore), so the sector tooth is meshed
as finely as the reference tooth of the full-pair mesh; a ring of z copies has every tooth at
that size.

The sector is a ``GearMesh`` with the node sets of one gear of the pair mesh that live on the
reference tooth (``g_bore``, ``g_tooth000_drive`` / ``_coast``, ``g_tooth000_fillet_drive`` /
``_coast``, ``g_drive``, ``g_coast``, ``g_fillets``, ``g_tip``, ``g_root``, ``g_contact{i:03d}``
with their consistent line-load weights), ``contact_point`` / ``contact_normal`` (2, S, 3) with
the other gear's row zero, and ``body`` all equal to the gear index; ``surface_faces`` excludes
the two cut faces (they are inside the ring).

``ring_mesh(sector)`` rotates the sector z times and merges the shared face nodes: the full-ring
mesh with exactly the sector's discretisation on every tooth (the reference the cyclic solution
is tested against, and the full-ring path for a gear meshed this way). ``pair_ring_mesh`` joins
the two rings into one pair ``GearMesh`` that ``precompute.build_basis(mesh=...)`` accepts.
"""

from dataclasses import dataclass, replace
import math
import time

from gear_twin.fe import mesh as fm
from gear_twin.model import profile as prof
import numpy as np
from scipy.spatial import cKDTree

PAIR_TOLERANCE = 1e-9   # node pairing of the periodic faces, fraction of the tip radius


@dataclass(frozen=True)
class SectorMesh:
    """One periodic tooth sector of one gear (see the module docstring)."""

    mesh: fm.GearMesh            # the sector as a one-gear GearMesh
    gear: str                    # 'pinion' or 'wheel'
    gear_index: int              # 0 pinion, 1 wheel
    teeth: int                   # z: sectors in the ring
    centre: tuple                # (x, y) of the gear axis (m)
    tooth_angle: float           # centre-line angle of the sector tooth (rad)
    left: np.ndarray             # (f,) node indices on the left face (angle -pi/z)
    right: np.ndarray            # (f,) partner nodes on the right face: rotation of left by 2pi/z

    @property
    def angle(self):
        """Sector angle alpha = 2 pi / z (rad)."""
        return 2.0 * math.pi / self.teeth


def rotation_z(angle):
    """Return the 3x3 rotation by angle (rad) about +z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotate_points(points, angle, centre):
    """Rotate points (..., 3) by angle about the axis through centre (x, y) parallel to z."""
    p = np.asarray(points, dtype=float).copy()
    c, s = math.cos(angle), math.sin(angle)
    x, y = p[..., 0] - centre[0], p[..., 1] - centre[1]
    p[..., 0] = centre[0] + c * x - s * y
    p[..., 1] = centre[1] + s * x + c * y
    return p


def _build_sector(gmsh, gear, centre, angle0, size):
    """
    Add the one-tooth sector solid to the OCC model.

    Returns (volume tag, segment table as in mesh._build_gear, tooth profile).
    """
    occ = gmsh.model.occ
    tp = prof.tooth_profile(gear, n_fillet=size.n_fillet, n_flank=size.n_flank)
    z = gear.teeth
    b = gear.face_width
    half = math.pi / z
    root_a = math.atan2(tp.fillet[0, 1], tp.fillet[0, 0])
    tip_a = math.atan2(tp.flank[-1, 1], tp.flank[-1, 0])
    if not root_a < half * (1.0 - 1e-6):
        raise ValueError(f'sector of the {gear.teeth}-tooth gear: the root fillets meet at the'
                         ' middle of the space (no root arc to cut the sector at)')
    c_tag = occ.addPoint(centre[0], centre[1], -0.5 * b)

    def pts(arr):
        return [occ.addPoint(float(x), float(y), -0.5 * b) for x, y in arr]

    def polar(r, a):
        return _rot2(np.array([[r * math.cos(a), r * math.sin(a)]]), angle0, centre)

    coast_fil = fm.rotate_2d(tp.mirrored(tp.fillet), angle0, centre)
    coast_flk = fm.rotate_2d(tp.mirrored(tp.flank), angle0, centre)
    drive_flk = fm.rotate_2d(tp.flank[::-1], angle0, centre)
    drive_fil = fm.rotate_2d(tp.fillet[::-1], angle0, centre)
    p_bl, = pts(polar(gear.bore_radius, -half))
    p_rl, = pts(polar(tp.root_radius, -half))
    p_cf = pts(coast_fil)
    p_ck = pts(coast_flk[1:])
    p_dk = pts(drive_flk)
    p_df = pts(drive_fil[1:])
    p_rr, = pts(polar(tp.root_radius, half))
    p_br, = pts(polar(gear.bore_radius, half))
    curves, table = [], []
    curves.append(occ.addLine(p_bl, p_rl))
    table.append(('cut', 0, 'left', None))
    curves.append(occ.addCircleArc(p_rl, c_tag, p_cf[0]))
    table.append(('root', 0, 'space',
                  fm.arc_centroid(tp.root_radius, -half, -root_a, angle0, centre)))
    curves.append(occ.addSpline(p_cf))
    table.append(('fillet', 0, 'coast', fm.polyline_centroid(coast_fil)))
    curves.append(occ.addSpline([p_cf[-1]] + p_ck))
    table.append(('flank', 0, 'coast', fm.polyline_centroid(coast_flk)))
    curves.append(occ.addCircleArc(p_ck[-1], c_tag, p_dk[0]))
    table.append(('tip', 0, 'tip',
                  fm.arc_centroid(tp.tip_radius, -tip_a, tip_a, angle0, centre)))
    curves.append(occ.addSpline(p_dk))
    table.append(('flank', 0, 'drive', fm.polyline_centroid(drive_flk)))
    curves.append(occ.addSpline([p_dk[-1]] + p_df))
    table.append(('fillet', 0, 'drive', fm.polyline_centroid(drive_fil)))
    curves.append(occ.addCircleArc(p_df[-1], c_tag, p_rr))
    table.append(('root', 0, 'space',
                  fm.arc_centroid(tp.root_radius, root_a, half, angle0, centre)))
    curves.append(occ.addLine(p_rr, p_br))
    table.append(('cut', 0, 'right', None))
    curves.append(occ.addCircleArc(p_br, c_tag, p_bl))
    table.append(('bore', 0, 'bore', None))
    loop = occ.addCurveLoop(curves)
    surf = occ.addPlaneSurface([loop])
    out = occ.extrude([(2, surf)], 0.0, 0.0, b)
    vol = [t for d, t in out if d == 3][0]
    if gear.web is not None and (gear.web.offset != 0.0 or gear.hub_width != b):
        raise ValueError(f'sector of the {gear.teeth}-tooth gear: a web offset or a hub width'
                         ' other than the face width is meshed by fe.mesh only (full ring)')
    if gear.web is not None and gear.web.thickness < b:
        w = gear.web
        depth = 0.5 * (b - w.thickness)
        tools = []
        for z0 in (-0.5 * b, 0.5 * b - depth):
            c_out = occ.addCylinder(centre[0], centre[1], z0, 0.0, 0.0, depth, w.rim_radius)
            c_in = occ.addCylinder(centre[0], centre[1], z0, 0.0, 0.0, depth, w.hub_radius)
            ring, _ = occ.cut([(3, c_out)], [(3, c_in)])
            tools.extend(ring)
        res, _ = occ.cut([(3, vol)], tools)
        vol = [t for d, t in res if d == 3][0]
    return vol, [t for t in table if t[3] is not None], tp


def _find_bore(gmsh, classes, centre, bore_radius):
    """Move the bore arc surface of a sector from classes['other'] to classes['bore']."""
    for s in list(classes.get('other', [])):
        lo, hi = gmsh.model.getParametrizationBounds(2, s)
        uv = np.array([[lo[0] + f * (hi[0] - lo[0]), lo[1] + g * (hi[1] - lo[1])]
                       for f in (0.1, 0.5, 0.9) for g in (0.1, 0.5, 0.9)])
        xyz = np.asarray(gmsh.model.getValue(2, s, uv.ravel().tolist())).reshape(-1, 3)
        r = np.hypot(xyz[:, 0] - centre[0], xyz[:, 1] - centre[1])
        if np.all(np.abs(r - bore_radius) < 1e-6 * bore_radius):
            classes['other'].remove(s)
            classes.setdefault('bore', []).append(s)


def _rot2(points, angle, centre):
    return fm.rotate_2d(points, angle, centre)


def _cut_faces(gmsh, vol, centre, angle0, half, r_ref):
    """Surface tags of the left (-half) and right (+half) radial cut planes of the sector."""
    out = {'left': [], 'right': []}
    for side, a in (('left', -half), ('right', half)):
        nrm = np.array([-math.sin(angle0 + a), math.cos(angle0 + a)])
        for _, s in gmsh.model.getBoundary([(3, vol)], oriented=False):
            s = abs(s)
            cm = np.array(gmsh.model.occ.getCenterOfMass(2, s))[:2] - np.asarray(centre)
            # a planar face through the axis at angle a: centre of mass on that half-plane and
            # the surface normal along the plane's normal
            if abs(cm @ nrm) > 1e-6 * r_ref:
                continue
            if cm @ np.array([math.cos(angle0 + a), math.sin(angle0 + a)]) <= 0.0:
                continue
            nz = np.array(gmsh.model.getNormal(s, [0.5, 0.5]))
            if abs(abs(nz[:2] @ nrm) - 1.0) > 1e-6:
                continue
            out[side].append(s)
    return out['left'], out['right']


def mesh_gear_sector(gearset, which, preset='coarse', order=2, s_grid=None, n_contact=21,
                     sizes=None, threads=2):
    """
    Mesh the reference-tooth sector of one gear ('pinion' or 'wheel'); return a SectorMesh.

    preset / sizes, order, s_grid, n_contact and threads as for mesh.mesh_gear_pair (the same
    contact positions on the same reference tooth in the same placement).
    """
    if which not in fm.GEARS:
        raise ValueError(f'which = {which!r}: allowed {", ".join(fm.GEARS)}')
    sizes, geom, s_grid = fm.mesh_arguments(gearset, order, preset, sizes, s_grid, n_contact)
    t_start = time.perf_counter()
    bid = fm.GEARS.index(which)
    gear = gearset.pinion if bid == 0 else gearset.wheel
    gg = geom.pinion if bid == 0 else geom.wheel
    a = geom.centre_distance
    centre = (0.0, 0.0) if bid == 0 else (a, 0.0)
    angle0 = 0.0 if bid == 0 else math.pi - math.pi / gear.teeth
    z = gear.teeth
    half = math.pi / z
    m = gear.module
    with fm.Session(f'{which}_sector', threads) as gmsh:
        vol, table, tp = _build_sector(gmsh, gear, centre, angle0, sizes)
        gmsh.model.occ.synchronize()
        classes = fm.classify_surfaces(gmsh, vol, gear, centre, table, tp)
        _find_bore(gmsh, classes, centre, gear.bore_radius)
        left_s, right_s = _cut_faces(gmsh, vol, centre, angle0, half, tp.tip_radius)
        if len(left_s) != len(right_s) or not left_s:
            raise RuntimeError(f'sector of the {which}: {len(left_s)} left and {len(right_s)}'
                               ' right cut faces found (need matching, non-empty lists)')
        # match the right faces to the left faces by their rotated centres of mass
        cl = np.array([rotate_points(np.array(gmsh.model.occ.getCenterOfMass(2, s)),
                                     2.0 * half, centre) for s in left_s])
        cr = np.array([gmsh.model.occ.getCenterOfMass(2, s) for s in right_s])
        match = [int(np.argmin(np.linalg.norm(cr - p, axis=1))) for p in cl]
        right_s = [right_s[j] for j in match]
        # affine map master (left) -> slave (right): rotation by alpha about the gear axis
        rz = rotation_z(2.0 * half)
        tvec = np.array(centre + (0.0,)) - rz @ np.array(centre + (0.0,))
        affine = np.eye(4)
        affine[:3, :3] = rz
        affine[:3, 3] = tvec
        gmsh.model.mesh.setPeriodic(2, right_s, left_s, affine.ravel().tolist())
        fm.min_divisions(gmsh, classes, tp, {0: sizes.fine * m}, gear.face_width)
        fm.generate(gmsh, fm.gear_size_fields(gmsh, vol, gear, centre, gg.root_radius, classes,
                                              sizes, {0}), order, sizes.body * m)
        t_mesh = time.perf_counter() - t_start
        nodes, elements, body, sfaces, sbody, lookup, n_straight = fm.extract(
            gmsh, order, {vol: bid})
        left_nodes = fm.surface_nodes(gmsh, lookup, left_s)
        right_nodes = fm.surface_nodes(gmsh, lookup, right_s)
        cut_faces = []
        ftype = 2 if order == 1 else 9
        npf = 3 if order == 1 else 6
        for s in left_s + right_s:
            f = lookup[np.asarray(gmsh.model.mesh.getElementsByType(ftype, s)[1],
                                  dtype=np.int64).reshape(-1, npf)]
            cut_faces.append(np.sort(f[:, :3], axis=1))
        node_sets = {f'{which}_bore': fm.surface_nodes(gmsh, lookup, classes.get('bore', []))}
        unions = {'drive': [], 'coast': [], 'fillets': [], 'tip': [], 'root': []}
        ref_faces = None
        for key, surfs in classes.items():
            if not isinstance(key, tuple):
                continue
            kind, k, side = key
            if kind == 'flank':
                unions[side].extend(surfs)
                node_sets[f'{which}_tooth{k:03d}_{side}'] = \
                    fm.surface_nodes(gmsh, lookup, surfs)
                if side == 'drive':
                    ref_faces = np.concatenate([
                        lookup[np.asarray(gmsh.model.mesh.getElementsByType(ftype, s)[1],
                                          dtype=np.int64).reshape(-1, npf)] for s in surfs])
            elif kind == 'fillet':
                unions['fillets'].extend(surfs)
                node_sets[f'{which}_tooth{k:03d}_fillet_{side}'] = fm.surface_nodes(
                    gmsh, lookup, surfs)
            else:
                unions[kind].extend(surfs)
        for u, surfs in unions.items():
            node_sets[f'{which}_{u}'] = fm.surface_nodes(gmsh, lookup, surfs)
        gmsh_version = gmsh.__version__
    if ref_faces is None or node_sets[f'{which}_bore'].size == 0:
        raise RuntimeError(f'sector of the {which}: drive flank or bore not found')
    left, right = _pair_faces(nodes, left_nodes, right_nodes, 2.0 * half, centre,
                              tp.tip_radius, which)
    # exact periodicity to round-off: the right face is the rotated left face
    nodes = nodes.copy()
    image = rotate_points(nodes[left], 2.0 * half, centre)
    mismatch = float(np.max(np.linalg.norm(nodes[right] - image, axis=1)))
    nodes[right] = image
    # outer surface without the two cut faces (they are inside the ring)
    cut = np.concatenate(cut_faces)
    keep = _rows_not_in(np.sort(sfaces[:, :3], axis=1), cut, nodes.shape[0])
    sfaces, sbody = sfaces[keep], sbody[keep]
    s_count = s_grid.size
    cpoint = np.zeros((2, s_count, 3))
    cnormal = np.zeros((2, s_count, 3))
    radius = (geom.contact_radius_pinion(s_grid) if bid == 0
              else geom.contact_radius_wheel(s_grid))
    radius = np.clip(radius, tp.form_radius, gg.tip_radius)
    cpoint[bid, :, :2] = fm.rotate_2d(prof.involute_flank(gear, radius), angle0, centre)
    cnormal[bid, :, :2] = fm.rotate_2d(prof.flank_normal(gear, radius), angle0, (0.0, 0.0))
    roll = np.sqrt(np.clip(radius ** 2 - gg.base_radius ** 2, 0.0, None))
    lo = math.sqrt(max(tp.form_radius ** 2 - gg.base_radius ** 2, 0.0))
    hi = math.sqrt(gg.tip_radius ** 2 - gg.base_radius ** 2)
    roll = np.clip(roll, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    node_weights = {}
    for i in range(s_count):
        idx, w = fm.contact_weights(nodes, ref_faces, gear, roll[i], gg.base_radius, centre)
        node_sets[f'{which}_contact{i:03d}'] = idx
        node_weights[f'{which}_contact{i:03d}'] = w
    tooth_s = fm.tooth_contact_positions(gearset, geom)
    counts = {'nodes': int(nodes.shape[0]), 'elements': int(elements.shape[0]),
              f'elements_{which}': int(elements.shape[0]),
              'surface_triangles': int(sfaces.shape[0]), 'face_nodes': int(left.size)}
    meta = {
        'kind': 'gear_sector', 'preset': preset if sizes is fm.PRESETS.get(preset) else 'custom',
        'order': order, 'gears': [which], 'module': m, 'teeth': z,
        'size_tooth': sizes.tooth * m, 'size_body': sizes.body * m, 'size_fine': sizes.fine * m,
        'counts': counts, 'mesh_seconds': round(t_mesh, 3), 'straightened_elements': n_straight,
        'total_seconds': round(time.perf_counter() - t_start, 3), 'gmsh': gmsh_version,
        'centre_distance': a, 'reference_tooth': [0, 0],
        'reference_contact_s': float(tooth_s[which][0]),
        'sector_angle': 2.0 * half, 'periodic_mismatch': mismatch, 'centre': list(centre),
        'tooth_angle': angle0,
        'form_radius': {which: tp.form_radius},
    }
    gm = fm.GearMesh(nodes=nodes, elements=elements, order=order, body=body,
                     node_sets=node_sets, surface_triangles=sfaces[:, :3].copy(),
                     surface_faces=sfaces, surface_body=sbody, node_weights=node_weights,
                     s_grid=s_grid, contact_point=cpoint, contact_normal=cnormal, metadata=meta)
    return SectorMesh(mesh=gm, gear=which, gear_index=bid, teeth=z, centre=centre,
                      tooth_angle=angle0, left=left, right=right)


def _rows_not_in(rows, table, n):
    """Mask of sorted index triples in rows that do not occur in table."""
    code = lambda t: (t[:, 0] * n + t[:, 1]) * n + t[:, 2]   # noqa: E731
    return ~np.isin(code(rows), code(table))


def _pair_faces(nodes, left_nodes, right_nodes, angle, centre, r_ref, which):
    """Pair the right-face nodes with the rotated left-face nodes; raise if they do not match."""
    if left_nodes.size != right_nodes.size:
        raise RuntimeError(f'sector of the {which}: {left_nodes.size} nodes on the left cut face,'
                           f' {right_nodes.size} on the right one: the periodic mesh does not'
                           ' match')
    rot = rotate_points(nodes[left_nodes], angle, centre)
    dist, j = cKDTree(nodes[right_nodes]).query(rot)
    if dist.max() > PAIR_TOLERANCE * r_ref or np.unique(j).size != j.size:
        raise RuntimeError(f'sector of the {which}: cut-face nodes do not pair (worst distance'
                           f' {dist.max():.3g} m, allowed {PAIR_TOLERANCE * r_ref:.3g} m)')
    return left_nodes.astype(np.int64), right_nodes[j].astype(np.int64)


# ---------------------------------------------------------------------------------------------
# The full ring from copies of the sector

@dataclass(frozen=True)
class RingMap:
    """Where each ring node comes from: sector copy j and sector node p."""

    sector: np.ndarray      # (n_ring,) int64 copy index j (rotation j alpha)
    node: np.ndarray        # (n_ring,) int64 sector node index p
    index: np.ndarray       # (z, n_sector) ring node of sector node p in copy j


def ring_mesh(sector):
    """
    Rebuild the full ring from z rotated copies of the sector; return (GearMesh, RingMap).

    Copy j is the sector rotated by j alpha; its left-face nodes are the right-face nodes of copy
    j - 1. Node sets of the reference tooth (copy 0) keep their names and indices; ``g_bore`` and
    the unions cover the whole ring.
    """
    sm = sector.mesh
    z, n_s = sector.teeth, sm.n_nodes
    alpha = sector.angle
    is_left = np.zeros(n_s, dtype=bool)
    is_left[sector.left] = True
    partner = np.full(n_s, -1, dtype=np.int64)   # left node p of copy j = right node of j - 1
    partner[sector.left] = sector.right
    own = np.nonzero(~is_left)[0]                # nodes each copy adds
    n_own = own.size
    index = np.zeros((z, n_s), dtype=np.int64)
    for j in range(z):
        index[j, own] = j * n_own + np.arange(n_own)
    for j in range(z):
        index[j, sector.left] = index[(j - 1) % z, partner[sector.left]]
    nodes = np.concatenate([rotate_points(sm.nodes[own], j * alpha, sector.centre)
                            for j in range(z)])
    elements = np.concatenate([index[j][sm.elements] for j in range(z)])
    faces = np.concatenate([index[j][sm.surface_faces] for j in range(z)])
    body = np.full(elements.shape[0], sector.gear_index, dtype=np.int8)
    sets = {}
    for name, idx in sm.node_sets.items():
        if name.endswith(('_bore', '_drive', '_coast', '_fillets', '_tip', '_root')) and \
                'tooth' not in name:
            sets[name] = np.unique(np.concatenate([index[j][idx] for j in range(z)]))
        else:
            sets[name] = index[0][idx]
    weights = {name: w.copy() for name, w in sm.node_weights.items()}
    sec = np.zeros(nodes.shape[0], dtype=np.int64)
    loc = np.zeros(nodes.shape[0], dtype=np.int64)
    for j in range(z):
        sec[index[j, own]] = j
        loc[index[j, own]] = own
    meta = dict(sm.metadata, kind='gear_ring',
                counts=dict(sm.metadata['counts'], nodes=int(nodes.shape[0]),
                            elements=int(elements.shape[0]),
                            surface_triangles=int(faces.shape[0])))
    ring = replace(sm, nodes=nodes, elements=elements, body=body, node_sets=sets,
                   surface_triangles=faces[:, :3].copy(), surface_faces=faces,
                   surface_body=np.full(faces.shape[0], sector.gear_index, dtype=np.int8),
                   node_weights=weights, metadata=meta)
    return ring, RingMap(sector=sec, node=loc, index=index)


def pair_ring_mesh(rings):
    """
    Join the full rings of both gears (a dict gear name -> ring GearMesh) into one pair GearMesh.

    Node indices of the wheel are offset by the pinion's node count; contact points and normals
    are taken from each gear's own row. Returns (GearMesh, offsets dict).
    """
    names = [g for g in fm.GEARS if g in rings]
    off, total = {}, 0
    for g in names:
        off[g] = total
        total += rings[g].n_nodes
    nodes = np.concatenate([rings[g].nodes for g in names])
    elements = np.concatenate([rings[g].elements + off[g] for g in names])
    body = np.concatenate([rings[g].body for g in names])
    faces = np.concatenate([rings[g].surface_faces + off[g] for g in names])
    sbody = np.concatenate([rings[g].surface_body for g in names])
    sets, weights = {}, {}
    cpoint = np.zeros_like(rings[names[0]].contact_point)
    cnormal = np.zeros_like(cpoint)
    for g in names:
        bid = fm.GEARS.index(g)
        for k, v in rings[g].node_sets.items():
            sets[k] = v + off[g]
        weights.update(rings[g].node_weights)
        cpoint[bid] = rings[g].contact_point[bid]
        cnormal[bid] = rings[g].contact_normal[bid]
    first = rings[names[0]]
    meta = dict(first.metadata, kind='gear_pair_rings', gears=names,
                counts={'nodes': int(nodes.shape[0]), 'elements': int(elements.shape[0]),
                        'elements_pinion': int(np.sum(body == 0)),
                        'elements_wheel': int(np.sum(body == 1)),
                        'surface_triangles': int(faces.shape[0])})
    mesh = fm.GearMesh(nodes=nodes, elements=elements, order=first.order, body=body,
                       node_sets=sets, surface_triangles=faces[:, :3].copy(),
                       surface_faces=faces, surface_body=sbody, node_weights=weights,
                       s_grid=first.s_grid, contact_point=cpoint, contact_normal=cnormal,
                       metadata=meta)
    return mesh, off
