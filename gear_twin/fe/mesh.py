"""
Tetrahedral meshes of the gear pair (and of simple validation solids) with gmsh.

``mesh_gear_pair(gearset, preset, order)`` returns a ``GearMesh``, the one interface the FE
assembly, solve and export code consume. gmsh is imported inside the functions only, so the rest
of gear_twin runs without it.

Geometry and placement
    Each gear is the rack-generated outline of ``gear_twin.model.profile`` (exact involute flanks,
    trochoidal root fillets, tip and root circles) with its bore, extruded along z over z in [-b/2,
    b/2] (mid-plane z = 0) and meshed as a true 3D solid. When ``gear.web`` is set the blank is a
    rim + web + hub (``blank_regions``): the web recesses between web.hub_radius and web.rim_radius
    (the web of thickness t at z = web.offset) and the hub (bore..hub_radius) of width
    web.hub_width recessed or standing proud of the faces, cut and fused by OCC into one volume (a
    conformal mesh). The pinion centre is at the origin, the wheel centre at (a, 0, 0) with a the
    working centre distance. Pinion tooth k is centred at angle 2 pi k / z1; wheel tooth k at angle
    pi - pi / z2 + 2 pi k / z2 about the wheel centre, so that pinion tooth 0 sits centred on the
    line of centres inside a wheel space (zero backlash at the working centre distance; a larger
    given centre distance splits the backlash equally on both flanks). The pinion drives
    counter-clockwise (+z), the wheel turns clockwise; the line of action runs from T1 = r_b1 (cos
    a_w, -sin a_w) towards T2 = (a, 0) + r_b2 (-cos a_w, sin a_w), the path of contact from A (s =
    0, wheel tip) to E (s = g_alpha, pinion tip), as in ``gear_twin.model.geometry``. Drive flanks
    are the counter-clockwise (+psi) flank of every tooth of both gears. Pinion tooth 0 and wheel
    tooth 0 are the *reference teeth*: their drive flanks touch each other in this position at
    ``metadata['reference_contact_s']``.

Arrays of ``GearMesh``
    ``nodes`` (n, 3) float64 m; ``elements`` (e, 4) or (e, 10) int64 0-based node indices in
    gmsh order: corners 0-3 (positive volume, (x1-x0) x (x2-x0) . (x3-x0) > 0) then, for
    10-node tetrahedra, the mid-edge nodes of edges 0-1, 1-2, 2-0, 0-3, 2-3, 1-3 (checked against
    ``gmsh.model.mesh.getElementProperties(11)`` of gmsh 4.15). VTK_QUADRATIC_TETRA, Abaqus /
    CalculiX C3D10 and NASTRAN CTETRA order the last two the other way (1-3, 2-3):
    ``gear_twin.fe.export.TET10_TO_ABAQUS`` converts. ``order`` 1 or 2; ``body`` (e,)
    int8, 0 pinion, 1 wheel; ``surface_triangles`` (t, 3) corner nodes of the outer surface and
    ``surface_faces`` (t, 3 or 6) all nodes of those faces (mid-edge nodes 0-1, 1-2, 2-0),
    outward-oriented; ``surface_body`` (t,) int8.

Element validity
    Every profile curve gets at least ``MIN_DIVISIONS`` element edges. gmsh puts the mid-edge
    nodes of 10-node tetrahedra on the curved geometry; where a coarse element spans a strongly
    curved fillet this can invert it, so in elements whose det J drops below 1 % of the
    straight value anywhere (``min_jacobian_ratio``) the mid-edge nodes are pulled towards the
    straight edges until valid (``metadata['straightened_elements']`` counts them; a local
    chord-for-arc approximation of the geometry).

Presets (sizes in modules, ``PRESETS``)
    ``coarse`` for tests (seconds); ``medium``; ``paper``, about the paper's model size with
    4-node tetrahedra. Sizes: ``tooth`` at the outline, ``body`` at the bore (linear in radius
    in between), ``fine`` at the fillets, root and flanks of the teeth in mesh
    (``metadata['teeth_in_mesh']``: teeth whose drive flank is within 0.6 base pitch of the
    path of contact, plus tooth 0).

Node sets (``node_sets[name]``: sorted unique int64 node indices; g = ``pinion`` or ``wheel``)
    ``g_bore``: all nodes on the bore (the boundary condition of the paper);
    ``g_tooth{k:03d}_drive`` / ``_coast``: the involute flank (form circle to tip circle) of
    tooth k; ``g_tooth{k:03d}_fillet_drive`` / ``_fillet_coast``: the trochoidal root fillet on
    that side of tooth k (root circle to form circle); unions ``g_drive``, ``g_coast``,
    ``g_fillets``, ``g_tip``, ``g_root``; ``g_contact{i:03d}``: the contact line at position
    ``s_grid[i]`` of the path of contact on the drive flank of the reference tooth.

Contact lines
    For a spur gear the line of contact at position s is the straight line parallel to z, across
    the whole face width, on the drive flank at the contact radius r_g(s)
    (``PairGeometry.contact_radius_pinion`` / ``_wheel``). It is mapped to the mesh as the
    consistent nodal load of a uniform line load of 1 N in total along that line:
    ``node_weights['g_contact{i:03d}']`` (same length as the node set, sums to 1) are the
    integrals over z of the flank-face shape functions (linear or quadratic) along the line,
    evaluated in the (u, z) parameter plane of the flank, u = R^2 - r_b^2 (the squared roll
    length, proportional to the arc length along the involute). Multiply by the force
    magnitude and a direction to get nodal forces. ``contact_point`` (2, S, 3) holds the
    points of the lines at z = 0 and ``contact_normal`` (2, S, 3) the outward unit normals of
    the reference drive flank there (the normal force on gear g's tooth is -F * normal).
    In the meshed position these are loads on the reference tooth: the tooth is not rotated to
    the position s (cyclic approximation); ``metadata['tooth_contact_s']`` gives, per gear and
    tooth, where each drive flank actually crosses the line of action in the meshed position.
"""

from dataclasses import dataclass, field
import math
import time

from gear_twin.model import profile as prof
from gear_twin.model.geometry import pair_geometry
import numpy as np

GEARS = ('pinion', 'wheel')
MIN_DIVISIONS = {'fillet': 3, 'flank': 3, 'tip': 2}   # element edges per profile curve, at least


@dataclass(frozen=True)
class MeshSize:
    """Element sizes of a preset, as multiples of the module (-)."""

    tooth: float         # at the tooth outline, in the teeth and rim
    body: float          # at the bore, far from the teeth
    fine: float          # at root fillets and drive/coast flanks of the teeth in mesh
    n_fillet: int = 10   # profile samples per fillet (spline through them)
    n_flank: int = 14    # profile samples per involute flank

    def __post_init__(self):
        for name in ('tooth', 'body', 'fine'):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.01 <= v <= 50.0):
                raise ValueError(f'MeshSize.{name} = {v!r}: allowed range [0.01, 50] modules')
        if self.fine > self.tooth:
            raise ValueError(f'MeshSize.fine = {self.fine!r}: must be <= tooth = {self.tooth!r}')


PRESETS = {
    'coarse': MeshSize(tooth=2.5, body=6.0, fine=1.6, n_fillet=6, n_flank=8),   # tests
    'medium': MeshSize(tooth=1.3, body=3.5, fine=0.7),
    'paper': MeshSize(tooth=0.85, body=2.2, fine=0.45),   # ~ the paper's 30k nodes (tet4)
}


@dataclass(frozen=True)
class GearMesh:
    """A tetrahedral mesh with named node sets (see the module docstring for conventions)."""

    nodes: np.ndarray                 # (n, 3) float64, m
    elements: np.ndarray              # (e, 4 | 10) int64, gmsh node order
    order: int                        # 1: 4-node, 2: 10-node tetrahedra
    body: np.ndarray                  # (e,) int8, 0 pinion, 1 wheel
    node_sets: dict                   # name -> sorted int64 node indices
    surface_triangles: np.ndarray     # (t, 3) int64 corner nodes of the outer surface
    surface_faces: np.ndarray = None  # (t, 3 | 6) int64 all nodes of the surface faces
    surface_body: np.ndarray = None   # (t,) int8
    node_weights: dict = field(default_factory=dict)   # name -> (len(set),) float64
    s_grid: np.ndarray = None         # (S,) m, contact positions along the path of contact
    contact_point: np.ndarray = None  # (2, S, 3) m
    contact_normal: np.ndarray = None  # (2, S, 3) outward unit normals
    metadata: dict = field(default_factory=dict)   # JSON-able: sizes, counts, timings

    @property
    def n_nodes(self):
        """Return the number of nodes."""
        return int(self.nodes.shape[0])

    @property
    def n_elements(self):
        """Return the number of tetrahedra."""
        return int(self.elements.shape[0])


# ---------------------------------------------------------------------------------------------
# gmsh session helpers

class _Session:
    """A gmsh session that is always finalised (gmsh keeps global state)."""

    def __init__(self, name, threads=2):
        self.name = name
        self.threads = threads

    def __enter__(self):
        import gmsh
        if gmsh.isInitialized():
            gmsh.finalize()
        gmsh.initialize([], readConfigFiles=False, interruptible=False)
        gmsh.option.setNumber('General.Terminal', 0)
        gmsh.option.setNumber('General.Verbosity', 1)
        gmsh.option.setNumber('General.NumThreads', self.threads)
        # curves and surfaces meshed in parallel come out in a run-dependent order: keep those
        # serial so that a mesh is reproducible; high-order and 3D steps may use the threads
        gmsh.option.setNumber('Mesh.MaxNumThreads1D', 1)
        gmsh.option.setNumber('Mesh.MaxNumThreads2D', 1)
        gmsh.model.add(self.name)
        return gmsh

    def __exit__(self, *exc):
        import gmsh
        gmsh.finalize()
        return False


def _set_common_options(gmsh, order, size_max):
    gmsh.option.setNumber('Mesh.MeshSizeExtendFromBoundary', 0)
    gmsh.option.setNumber('Mesh.MeshSizeFromPoints', 0)
    gmsh.option.setNumber('Mesh.MeshSizeFromCurvature', 0)
    gmsh.option.setNumber('Mesh.MeshSizeMax', size_max)
    gmsh.option.setNumber('Mesh.Algorithm', 6)
    gmsh.option.setNumber('Mesh.Algorithm3D', 1)
    gmsh.option.setNumber('Mesh.ElementOrder', 1)
    gmsh.option.setNumber('Mesh.Optimize', 1)
    gmsh.option.setNumber('Mesh.SecondOrderIncomplete', 0)


def _extract(gmsh, order, volume_bodies):
    """
    Pull nodes, tetrahedra and boundary faces out of the current gmsh model.

    volume_bodies maps a volume tag to its body id. Returns (nodes, elements, body,
    surface_faces, surface_body, tag_to_index).
    """
    tags, coords, _ = gmsh.model.mesh.getNodes()
    tags = np.asarray(tags, dtype=np.int64)
    order_idx = np.argsort(tags)
    tags = tags[order_idx]
    nodes = np.asarray(coords, dtype=np.float64).reshape(-1, 3)[order_idx]
    lookup = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    lookup[tags] = np.arange(tags.size)
    etype = 4 if order == 1 else 11
    ftype = 2 if order == 1 else 9
    npe, npf = (4, 3) if order == 1 else (10, 6)
    elems, bodies, faces, fbody = [], [], [], []
    for vol, b in volume_bodies.items():
        _, enodes = gmsh.model.mesh.getElementsByType(etype, vol)
        e = lookup[np.asarray(enodes, dtype=np.int64).reshape(-1, npe)]
        elems.append(e)
        bodies.append(np.full(e.shape[0], b, dtype=np.int8))
        for dim, stag in gmsh.model.getBoundary([(3, vol)], oriented=False):
            _, fnodes = gmsh.model.mesh.getElementsByType(ftype, abs(stag))
            f = lookup[np.asarray(fnodes, dtype=np.int64).reshape(-1, npf)]
            faces.append(f)
            fbody.append(np.full(f.shape[0], b, dtype=np.int8))
    elements = np.concatenate(elems)
    body = np.concatenate(bodies)
    used = np.unique(elements)
    if used.size != nodes.shape[0]:   # drop nodes of no element (none expected)
        remap = np.full(nodes.shape[0], -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        nodes = nodes[used]
        elements = remap[elements]
        faces = [remap[f] for f in faces]
        lookup = np.where(lookup >= 0, remap[np.clip(lookup, 0, None)], -1)
    elements = _orient_positive(nodes, elements)
    n_straightened = 0
    if order == 2:
        nodes, n_straightened = _straighten_invalid(nodes, elements)
    surface_faces = np.concatenate(faces) if faces else np.zeros((0, npf), dtype=np.int64)
    surface_body = np.concatenate(fbody) if fbody else np.zeros(0, dtype=np.int8)
    surface_faces = _orient_faces_outward(nodes, elements, surface_faces)
    return nodes, elements, body, surface_faces, surface_body, lookup, n_straightened


TET10_EDGES = ((0, 1), (1, 2), (2, 0), (0, 3), (2, 3), (1, 3))   # mid-edge nodes 4..9


def tet10_shape_gradients(xi):
    """Gradients (10, 3) of the 10-node shape functions at reference point xi (3,)."""
    lam = np.array([1.0 - xi[0] - xi[1] - xi[2], xi[0], xi[1], xi[2]])
    dlam = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    g = np.zeros((10, 3))
    for i in range(4):
        g[i] = (4.0 * lam[i] - 1.0) * dlam[i]
    for j, (a, b) in enumerate(TET10_EDGES):
        g[4 + j] = 4.0 * (lam[a] * dlam[b] + lam[b] * dlam[a])
    return g


_CHECK_POINTS = np.array(
    [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [.5, 0, 0], [.5, .5, 0], [0, .5, 0],
     [0, 0, .5], [0, .5, .5], [.5, 0, .5], [1 / 3, 1 / 3, 0], [1 / 3, 0, 1 / 3],
     [0, 1 / 3, 1 / 3], [1 / 3, 1 / 3, 1 / 3], [.25, .25, .25]], dtype=float)


def min_jacobian_ratio(nodes, elements):
    """
    Minimum over 15 sample points of det J / (6 V_corner) per 10-node tetrahedron (e,).

    1 for a straight-sided element; <= 0 means the curved element is inverted somewhere.
    """
    x = nodes[elements]
    c = x[:, :4]
    v6 = np.einsum('ij,ij->i', np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), c[:, 3] - c[:, 0])
    out = np.full(elements.shape[0], np.inf)
    for xi in _CHECK_POINTS:
        j = np.einsum('eni,nj->eij', x, tet10_shape_gradients(xi))
        out = np.minimum(out, np.linalg.det(j) / v6)
    return out


def _straighten_invalid(nodes, elements, threshold=0.01, max_iter=12):
    """
    Pull the mid-edge nodes of badly curved 10-node tetrahedra towards their straight edges.

    gmsh places boundary mid-edge nodes on the curved geometry; where a coarse element spans a
    strongly curved fillet this inverts it. For elements with a det J ratio below threshold
    anywhere, the mid-edge nodes move half-way to the edge midpoints, repeatedly, and onto them
    in the last pass: a local chord-for-arc approximation of the geometry that keeps as much
    curvature as the element tolerates. Returns the new nodes and the number of elements
    changed.
    """
    nodes = nodes.copy()
    fixed = np.zeros(elements.shape[0], dtype=bool)
    for it in range(max_iter):
        bad = min_jacobian_ratio(nodes, elements) < threshold
        if not np.any(bad):
            break
        fixed |= bad
        e = elements[bad]
        frac = 1.0 if it == max_iter - 1 else 0.5
        for j, (a, b) in enumerate(TET10_EDGES):
            mid = 0.5 * (nodes[e[:, a]] + nodes[e[:, b]])
            nodes[e[:, 4 + j]] += frac * (mid - nodes[e[:, 4 + j]])
    return nodes, int(fixed.sum())


def _orient_positive(nodes, elements):
    """Swap corners 1 and 2 (and the matching mid-edge nodes) of negative-volume tetrahedra."""
    x = nodes[elements[:, :4]]
    vol = np.einsum('ij,ij->i', np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), x[:, 3] - x[:, 0])
    neg = vol < 0.0
    if np.any(neg):
        e = elements.copy()
        if elements.shape[1] == 4:
            perm = [0, 2, 1, 3]
        else:   # swap 1<->2: edges 0-1<->0-2(=2-0), 1-2 stays, 0-3, 2-3<->1-3
            perm = [0, 2, 1, 3, 6, 5, 4, 7, 9, 8]
        e[neg] = elements[neg][:, perm]
        elements = e
    return elements


def _orient_faces_outward(nodes, elements, faces):
    """Orient boundary faces so that their corner normal points out of the solid."""
    if faces.shape[0] == 0:
        return faces
    # Outward test: the face normal points away from the centroid of the owning tetrahedron.
    key_e = np.sort(np.concatenate([elements[:, [0, 1, 2]], elements[:, [0, 1, 3]],
                                    elements[:, [0, 2, 3]], elements[:, [1, 2, 3]]]), axis=1)
    opp = np.concatenate([elements[:, 3], elements[:, 2], elements[:, 1], elements[:, 0]])
    key_f = np.sort(faces[:, :3], axis=1)
    n = int(nodes.shape[0])
    code_e = (key_e[:, 0] * n + key_e[:, 1]) * n + key_e[:, 2]
    code_f = (key_f[:, 0] * n + key_f[:, 1]) * n + key_f[:, 2]
    srt = np.argsort(code_e)
    pos = np.searchsorted(code_e[srt], code_f)
    pos = np.clip(pos, 0, code_e.size - 1)
    found = code_e[srt][pos] == code_f
    if not np.all(found):
        raise RuntimeError('mesh: a boundary face matches no tetrahedron face')
    far = nodes[opp[srt][pos]]
    x = nodes[faces[:, :3]]
    nrm = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    flip = np.einsum('ij,ij->i', nrm, x[:, 0] - far) < 0.0
    out = faces.copy()
    if np.any(flip):
        perm = [0, 2, 1] if faces.shape[1] == 3 else [0, 2, 1, 5, 4, 3]
        out[flip] = faces[flip][:, perm]
    return out


def _surface_nodes(gmsh, lookup, surfaces):
    """Sorted unique node indices on the given surface tags (with their boundaries)."""
    parts = []
    for s in surfaces:
        t, _, _ = gmsh.model.mesh.getNodes(2, s, includeBoundary=True)
        parts.append(lookup[np.asarray(t, dtype=np.int64)])
    if not parts:
        return np.zeros(0, dtype=np.int64)
    idx = np.unique(np.concatenate(parts))
    return idx[idx >= 0]


# ---------------------------------------------------------------------------------------------
# Gear geometry in gmsh

def _rot(points, angle, centre):
    c, s = math.cos(angle), math.sin(angle)
    p = np.asarray(points, dtype=float)
    return np.stack([centre[0] + c * p[..., 0] - s * p[..., 1],
                     centre[1] + s * p[..., 0] + c * p[..., 1]], axis=-1)


def _centroid(points):
    """Centroid (2,) of a polyline, weighted by segment length (the curve's centre of mass)."""
    p = np.asarray(points, dtype=float)
    seg = np.hypot(*(p[1:] - p[:-1]).T)
    return ((0.5 * (p[1:] + p[:-1])) * seg[:, None]).sum(axis=0) / seg.sum()


def _arc_centroid(radius, a0, a1, angle, centre):
    """Centroid (2,) of the arc of given radius between tooth-frame angles a0 and a1."""
    t = np.linspace(a0, a1, 65)
    return _centroid(_rot(np.stack([radius * np.cos(t), radius * np.sin(t)], axis=-1), angle,
                          centre))


def _build_gear(gmsh, gear, centre, angle0, size):
    """
    Add one gear solid to the OCC model; return (volume tag, segment table).

    The segment table lists, per outline curve, (kind, tooth, side, centroid (2,)) with kind in
    fillet, flank, tip, root, so that the lateral surfaces can be named after meshing geometry
    operations that renumber entities.
    """
    occ = gmsh.model.occ
    tp = prof.tooth_profile(gear, n_fillet=size.n_fillet, n_flank=size.n_flank)
    z = gear.teeth
    b = gear.face_width
    pitch = 2.0 * math.pi / z
    c_tag = occ.addPoint(centre[0], centre[1], -0.5 * b)
    curves, table = [], []
    first_root_point = None
    prev_root_end = None   # point tag where the previous tooth's drive fillet ends (root)
    root_a = math.atan2(tp.fillet[0, 1], tp.fillet[0, 0])   # root end of the drive fillet
    tip_a = math.atan2(tp.flank[-1, 1], tp.flank[-1, 0])

    def pts(arr):
        return [occ.addPoint(float(x), float(y), -0.5 * b) for x, y in arr]

    for k in range(z):
        ang = angle0 + k * pitch
        coast_fil = _rot(tp.mirrored(tp.fillet), ang, centre)
        coast_flk = _rot(tp.mirrored(tp.flank), ang, centre)
        drive_flk = _rot(tp.flank[::-1], ang, centre)
        drive_fil = _rot(tp.fillet[::-1], ang, centre)
        p_cf = pts(coast_fil)
        p_ck = pts(coast_flk[1:])
        p_dk = pts(drive_flk)
        p_df = pts(drive_fil[1:])
        if prev_root_end is not None:
            curves.append(occ.addCircleArc(prev_root_end, c_tag, p_cf[0]))
            table.append(('root', k, 'space', _arc_centroid(tp.root_radius, root_a - pitch,
                                                            -root_a, ang, centre)))
        else:
            first_root_point = p_cf[0]
        curves.append(occ.addSpline(p_cf))
        table.append(('fillet', k, 'coast', _centroid(coast_fil)))
        curves.append(occ.addSpline([p_cf[-1]] + p_ck))
        table.append(('flank', k, 'coast', _centroid(coast_flk)))
        curves.append(occ.addCircleArc(p_ck[-1], c_tag, p_dk[0]))
        table.append(('tip', k, 'tip', _arc_centroid(tp.tip_radius, -tip_a, tip_a, ang, centre)))
        curves.append(occ.addSpline(p_dk))
        table.append(('flank', k, 'drive', _centroid(drive_flk)))
        curves.append(occ.addSpline([p_dk[-1]] + p_df))
        table.append(('fillet', k, 'drive', _centroid(drive_fil)))
        prev_root_end = p_df[-1]
    curves.append(occ.addCircleArc(prev_root_end, c_tag, first_root_point))
    table.append(('root', 0, 'space', _arc_centroid(tp.root_radius, root_a - pitch, -root_a,
                                                    angle0, centre)))
    outer = occ.addCurveLoop(curves)
    bore = occ.addCurveLoop([occ.addCircle(centre[0], centre[1], -0.5 * b, gear.bore_radius)])
    surf = occ.addPlaneSurface([outer, bore])
    out = occ.extrude([(2, surf)], 0.0, 0.0, b)
    vol = [t for d, t in out if d == 3][0]
    vol = blank_solid(gmsh, vol, gear, centre)
    return vol, table, tp


def _ring(occ, centre, r_in, r_out, z0, z1):
    """Add the annular solid r_in <= r <= r_out, z0 <= z <= z1 about centre; return its dimtags."""
    c_out = occ.addCylinder(centre[0], centre[1], z0, 0.0, 0.0, z1 - z0, r_out)
    c_in = occ.addCylinder(centre[0], centre[1], z0, 0.0, 0.0, z1 - z0, r_in)
    ring, _ = occ.cut([(3, c_out)], [(3, c_in)])
    return ring


def blank_regions(gear):
    """
    Return the rim + web + hub blank as rings to cut from / add to the full-width gear (m).

    Returns (cut, add): lists of (r_in, r_out, z0, z1) with z about the gear's mid-plane. cut:
    the web recesses on both faces (hub_radius..rim_radius, depths b/2 - (offset + t/2) and
    (offset - t/2) + b/2) and, for a hub narrower than b, the hub recesses (bore..hub_radius);
    add: the hub standing proud of both faces when it is wider than b. Empty for a solid blank.
    """
    if gear.web is None:
        return [], []
    w, b = gear.web, gear.face_width
    tol = 1e-9 * b
    cut, add = [], []
    top, bottom = w.offset + 0.5 * w.thickness, w.offset - 0.5 * w.thickness
    if 0.5 * b - top > tol:
        cut.append((w.hub_radius, w.rim_radius, top, 0.5 * b))
    if bottom + 0.5 * b > tol:
        cut.append((w.hub_radius, w.rim_radius, -0.5 * b, bottom))
    hw = gear.hub_width
    if b - hw > tol:
        cut.append((gear.bore_radius, w.hub_radius, 0.5 * hw, 0.5 * b))
        cut.append((gear.bore_radius, w.hub_radius, -0.5 * b, -0.5 * hw))
    elif hw - b > tol:
        add.append((gear.bore_radius, w.hub_radius, 0.5 * b, 0.5 * hw))
        add.append((gear.bore_radius, w.hub_radius, -0.5 * hw, -0.5 * b))
    return cut, add


def blank_solid(gmsh, vol, gear, centre):
    """
    Turn the full-width gear volume vol into its rim + web + hub blank (``blank_regions``).

    OCC boolean cut of the recesses and fuse of a proud hub: one volume, so the tetrahedral
    mesh is conformal across rim, web and hub. Returns the new volume tag.
    """
    cut, add = blank_regions(gear)
    occ = gmsh.model.occ
    if cut:
        tools = [t for r in cut for t in _ring(occ, centre, *r)]
        res, _ = occ.cut([(3, vol)], tools)
        vol = [t for d, t in res if d == 3][0]
    if add:
        tools = [t for r in add for t in _ring(occ, centre, *r)]
        res, _ = occ.fuse([(3, vol)], tools)
        vols = [t for d, t in res if d == 3]
        if len(vols) != 1:
            raise RuntimeError(f'mesh: fusing the hub of the {gear.teeth}-tooth gear gave'
                               f' {len(vols)} volumes, expected 1')
        vol = vols[0]
    return vol


def _classify_surfaces(gmsh, vol, gear, centre, table, tp):
    """Name the boundary surfaces of a gear volume by their geometry."""
    occ = gmsh.model.occ
    b = gear.face_width
    names = {}
    cent = np.array([t[3] for t in table])
    tol = 0.05 * gear.module
    for _, s in gmsh.model.getBoundary([(3, vol)], oriented=False):
        s = abs(s)
        x0, y0, z0, x1, y1, z1 = gmsh.model.getBoundingBox(2, s)
        if z1 - z0 < 0.01 * b:
            names.setdefault('faces', []).append(s)
            continue
        half = 0.5 * max(x1 - x0, y1 - y0)
        cm = np.array(occ.getCenterOfMass(2, s))
        if math.hypot(cm[0] - centre[0], cm[1] - centre[1]) < 1e-3 * gear.module:
            # a full cylinder about the gear axis: the bore, or a hub/rim cylinder of the web
            key = 'bore' if abs(half - gear.bore_radius) < 1e-3 * gear.module else 'web'
            names.setdefault(key, []).append(s)
            continue
        d = np.hypot(cent[:, 0] - cm[0], cent[:, 1] - cm[1])
        i = int(np.argmin(d))
        if d[i] > tol:
            names.setdefault('other', []).append(s)
            continue
        kind, k, side, _ = table[i]
        names.setdefault((kind, k, side), []).append(s)
    return names


def _min_divisions(gmsh, classes, tp, h, b):
    """
    Give every profile curve (fillet, flank, tip) at least MIN_DIVISIONS[kind] element edges.

    Curved second-order edges spanning a whole fillet would make invalid (negative Jacobian)
    tetrahedra, so coarse sizes are overridden there by a transfinite (uniform) division.
    """
    seg_len = {'fillet': float(np.sum(np.hypot(*np.diff(tp.fillet, axis=0).T))),
               'flank': float(np.sum(np.hypot(*np.diff(tp.flank, axis=0).T)))}
    seg_len['tip'] = 2.0 * tp.tip_radius * math.atan2(tp.flank[-1, 1], tp.flank[-1, 0])
    done = set()
    for key, surfs in classes.items():
        if not isinstance(key, tuple) or key[0] not in MIN_DIVISIONS:
            continue
        kind, k = key[0], key[1]
        n = max(MIN_DIVISIONS[kind], int(math.ceil(seg_len[kind] / h[k])))
        for _, c in gmsh.model.getBoundary([(2, s) for s in surfs], combined=False,
                                           oriented=False):
            c = abs(c)
            if c in done:
                continue
            z0, z1 = gmsh.model.getBoundingBox(1, c)[2::3]
            if z1 - z0 < 0.01 * b:
                gmsh.model.mesh.setTransfiniteCurve(c, n + 1)
                done.add(c)


def _radial_size_field(gmsh, volume, centre, r_in, r_out, size_out, size_in):
    """
    Add a size field on one volume growing linearly from size_out at r >= r_out to size_in at r_in.

    Returns the field tag (a Restrict field, so it acts only inside the volume).
    """
    k = (size_in - size_out) / max(r_out - r_in, 1e-12)
    f = gmsh.model.mesh.field.add('MathEval')
    gmsh.model.mesh.field.setString(
        f, 'F', f'max({size_out!r}, {size_in!r} - {k!r} * (sqrt((x - {centre[0]!r})^2'
        f' + (y - {centre[1]!r})^2) - {r_in!r}))')
    fr = gmsh.model.mesh.field.add('Restrict')
    gmsh.model.mesh.field.setNumber(fr, 'InField', f)
    gmsh.model.mesh.field.setNumbers(fr, 'VolumesList', [volume])
    gmsh.model.mesh.field.setNumber(fr, 'IncludeBoundary', 1)
    return fr


def gear_size_fields(gmsh, volume, gear, centre, root_radius, classes, sizes, teeth):
    """
    Add the element-size fields of one gear volume (one set-up for the pair and sector meshes).

    ``sizes.tooth`` modules at the outline growing linearly to ``sizes.body`` at the bore (a
    Restrict field on the volume, from 1.5 m below the root circle), and ``sizes.fine`` within
    0.3 m of the fillet, flank and root surfaces of the given teeth (classes as
    _classify_surfaces names them; teeth: tooth numbers, e.g. those in mesh), growing to the
    tooth size at 2 m. Returns the field tags, to be combined by ``generate``.
    """
    m = gear.module
    fields = [_radial_size_field(gmsh, volume, centre, gear.bore_radius, root_radius - 1.5 * m,
                                 sizes.tooth * m, sizes.body * m)]
    fine = [s for key, v in classes.items() if isinstance(key, tuple)
            and key[0] in ('fillet', 'flank', 'root') and key[1] in teeth for s in v]
    if fine and sizes.fine < sizes.tooth:
        field = gmsh.model.mesh.field
        ff = field.add('Distance')
        field.setNumbers(ff, 'SurfacesList', fine)
        field.setNumber(ff, 'Sampling', 20)
        ftf = field.add('Threshold')
        field.setNumber(ftf, 'InField', ff)
        field.setNumber(ftf, 'SizeMin', sizes.fine * m)
        field.setNumber(ftf, 'SizeMax', sizes.tooth * m)
        field.setNumber(ftf, 'DistMin', 0.3 * m)
        field.setNumber(ftf, 'DistMax', 2.0 * m)
        field.setNumber(ftf, 'StopAtDistMax', 1)
        fields.append(ftf)
    return fields


def generate(gmsh, fields, order, size_max):
    """Mesh the model in 3D with the minimum of the size fields as background, then set order."""
    fmin = gmsh.model.mesh.field.add('Min')
    gmsh.model.mesh.field.setNumbers(fmin, 'FieldsList', list(fields))
    gmsh.model.mesh.field.setAsBackgroundMesh(fmin)
    _set_common_options(gmsh, order, size_max)
    gmsh.model.mesh.generate(3)
    if order == 2:
        gmsh.model.mesh.setOrder(2)


def _tooth_contact_s(geom, gear_idx, angles, z, pitch_thickness, pitch_radius, base_radius,
                     alpha):
    """Position s on the line of action where each tooth's drive flank crosses it (m)."""
    from gear_twin.model.geometry import involute
    psi_b = pitch_thickness / (2.0 * pitch_radius) + float(involute(alpha))
    aw = geom.working_pressure_angle
    if gear_idx == 0:
        ang = np.angle(np.exp(1j * (angles + psi_b + aw)))
        return base_radius * ang - geom.approach_start
    ang = np.angle(np.exp(1j * (angles + psi_b - math.pi + aw)))
    return geom.line_of_action - geom.approach_start - base_radius * ang


def _contact_weights(nodes, faces, gear, roll_c, rb, centre):
    """
    Consistent nodal weights of a unit line load along the flank line of roll length roll_c.

    faces (t, 3 | 6) are the flank faces. Works in the (u, z) parameter plane of the flank with
    u = R^2 - r_b^2 = roll length^2, proportional to the arc length along the involute (so the
    mid-edge nodes of curved faces sit at the mean u of their edge).
    """
    x = nodes[faces[:, :3]]
    rho = (x[..., 0] - centre[0]) ** 2 + (x[..., 1] - centre[1]) ** 2 - rb ** 2
    roll_c = roll_c ** 2
    zc = x[..., 2]
    b = gear.face_width
    w = {}
    g_pts = np.array([-math.sqrt(3.0 / 5.0), 0.0, math.sqrt(3.0 / 5.0)])
    g_wts = np.array([5.0, 8.0, 5.0]) / 9.0
    for f in range(faces.shape[0]):
        r = rho[f] - roll_c
        if r.min() > 0.0 or r.max() < 0.0:
            continue
        # intersection points of rho = roll_c with the triangle edges, barycentric
        hits = []
        for i, j in ((0, 1), (1, 2), (2, 0)):
            if (r[i] <= 0.0 <= r[j]) or (r[j] <= 0.0 <= r[i]):
                if r[i] == r[j]:
                    continue
                t = r[i] / (r[i] - r[j])
                lam = np.zeros(3)
                lam[i], lam[j] = 1.0 - t, t
                hits.append(lam)
        if len(hits) < 2:
            continue
        l0, l1 = hits[0], hits[-1]
        for lam in hits[1:]:
            if np.abs(lam - l0).max() > np.abs(l1 - l0).max():
                l1 = lam
        z0 = l0 @ zc[f]
        z1 = l1 @ zc[f]
        length = abs(z1 - z0)
        if length <= 0.0:
            continue
        for gp, gw in zip(g_pts, g_wts):
            lam = 0.5 * (1.0 - gp) * l0 + 0.5 * (1.0 + gp) * l1
            if faces.shape[1] == 3:
                n_val = lam
            else:
                n_val = np.concatenate([lam * (2.0 * lam - 1.0),
                                        4.0 * np.array([lam[0] * lam[1], lam[1] * lam[2],
                                                        lam[2] * lam[0]])])
            for a, node in enumerate(faces[f]):
                w[int(node)] = w.get(int(node), 0.0) + gw * 0.5 * length * n_val[a] / b
    if not w:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    keys = np.array(sorted(w), dtype=np.int64)
    vals = np.array([w[k] for k in keys])
    keep = np.abs(vals) > 1e-14
    return keys[keep], vals[keep]


def tooth_angles(gearset):
    """
    Centre-line angles (rad) of every tooth of both gears in the meshed placement.

    Returns {'pinion': (z1,), 'wheel': (z2,)}; pinion angles about the origin, wheel angles
    about the wheel centre (a, 0): 2 pi k / z1 and pi - pi / z2 + 2 pi k / z2.
    """
    z1, z2 = gearset.pinion.teeth, gearset.wheel.teeth
    return {'pinion': 2.0 * math.pi * np.arange(z1) / z1,
            'wheel': math.pi - math.pi / z2 + 2.0 * math.pi * np.arange(z2) / z2}


def tooth_contact_positions(gearset, geom=None):
    """
    Position s (m) where each tooth's drive flank crosses the line of action, as meshed.

    Returns {'pinion': (z1,), 'wheel': (z2,)}; teeth with 0 <= s <= g_alpha are in contact
    (zero backlash at the working centre distance of the profile shifts).
    """
    geom = pair_geometry(gearset) if geom is None else geom
    ang = tooth_angles(gearset)
    out = {}
    for bid, name, gear, gg in ((0, 'pinion', gearset.pinion, geom.pinion),
                                (1, 'wheel', gearset.wheel, geom.wheel)):
        out[name] = _tooth_contact_s(geom, bid, ang[name], gear.teeth, gg.pitch_thickness,
                                     gg.pitch_radius, gg.base_radius, gear.pressure_angle)
    return out


#: Corners of a bore circle that a re-mesh resolves when a coarse preset could not keep the
#: bore's mid-edge nodes on the cylinder (too few elements round a small bore).
BORE_SEGMENTS = 24


def mesh_arguments(gearset, order, preset, sizes, s_grid, n_contact):
    """
    Check the arguments every gear mesher takes; return (sizes, pair geometry, s_grid).

    order 1 or 2; sizes, or else the preset's (PRESETS); s_grid the contact positions along the
    path (m, in [0, g_alpha]), or else n_contact of them evenly spaced.
    """
    if order not in (1, 2):
        raise ValueError(f'order = {order!r}: allowed 1 (4-node) or 2 (10-node tetrahedra)')
    if sizes is None:
        if preset not in PRESETS:
            raise ValueError(f'preset = {preset!r}: allowed {", ".join(PRESETS)}')
        sizes = PRESETS[preset]
    geom = pair_geometry(gearset)
    if s_grid is None:
        s_grid = np.linspace(0.0, geom.path_of_contact, int(n_contact))
    s_grid = np.asarray(s_grid, dtype=float)
    if s_grid.ndim != 1 or np.any(s_grid < -1e-12) or \
            np.any(s_grid > geom.path_of_contact * (1 + 1e-12)):
        raise ValueError(f's_grid: must be a 1D array in [0, g_alpha = {geom.path_of_contact:g}]'
                         ' m')
    return sizes, geom, s_grid


def mesh_gear_pair(gearset, preset='coarse', order=2, s_grid=None, n_contact=21,
                   sizes=None, gears=GEARS, threads=2, bore_sizes=None):
    """
    Mesh both gears of gearset in mesh (or only those named in gears); return a GearMesh.

    preset: 'coarse' (tests, seconds), 'medium', 'paper' (the paper's scale with order=1:
    about 30 000 nodes / 160 000 4-node tetrahedra for the pair), or pass sizes=MeshSize(...).
    order: 2 for 10-node (default), 1 for 4-node tetrahedra. s_grid: contact positions (m)
    along the path of contact for the contact node sets (default: n_contact points over
    [0, g_alpha]). threads: gmsh threads for the 3D and high-order steps (curves and surfaces
    are meshed serially, so that the mesh is the same run to run).

    Every node of a ``<gear>_bore`` set lies on the bore cylinder (the 10-node elements' mid-edge
    nodes too), and the set is every node on it. Where the preset's elements are too large for
    a small bore (a curved element would be inverted, so its mid-edge nodes would be pulled
    off the cylinder onto chords), that gear is meshed again with the element size at the bore
    limited to 2 pi r_bore / BORE_SEGMENTS (halved again if needed; ``bore_sizes``: {gear: m},
    also to force it). ``metadata['bore_size']`` records it.
    """
    gears = tuple(gears)
    sizes, geom, s_grid = mesh_arguments(gearset, order, preset, sizes, s_grid, n_contact)
    if not gears or any(g not in GEARS for g in gears):
        raise ValueError(f'gears = {gears!r}: allowed a subset of {GEARS}')
    t_start = time.perf_counter()
    a = geom.centre_distance
    placement = {'pinion': (gearset.pinion, (0.0, 0.0), 0.0, geom.pinion, 0),
                 'wheel': (gearset.wheel, (a, 0.0), math.pi - math.pi / gearset.wheel.teeth,
                           geom.wheel, 1)}
    m = gearset.pinion.module
    with _Session('gear_pair', threads) as gmsh:
        occ = gmsh.model.occ
        built = {}
        for name in gears:
            gear, centre, ang0, gg, bid = placement[name]
            vol, table, tp = _build_gear(gmsh, gear, centre, ang0, sizes)
            built[name] = (vol, table, tp)
        occ.synchronize()
        classes = {}
        for name in gears:
            gear, centre, ang0, gg, bid = placement[name]
            vol, table, tp = built[name]
            classes[name] = _classify_surfaces(gmsh, vol, gear, centre, table, tp)
        # Size field: tooth size near the outline, body size at the bore, fine size at the
        # fillets and flanks of the teeth in mesh.
        fields_min = []
        tooth_s = tooth_contact_positions(gearset, geom)
        for name in gears:
            gear, centre, ang0, gg, bid = placement[name]
            s_k = tooth_s[name]
            pb = geom.base_pitch
            in_mesh = set(np.nonzero((s_k > -0.6 * pb)
                                     & (s_k < geom.path_of_contact + 0.6 * pb))[0].tolist())
            in_mesh.add(0)
            cl = classes[name]
            fields_min.extend(gear_size_fields(gmsh, built[name][0], gear, centre,
                                               gg.root_radius, cl, sizes, in_mesh))
            bore_h = (bore_sizes or {}).get(name)
            if bore_h is not None and cl.get('bore') and bore_h < sizes.body * m:
                bf = gmsh.model.mesh.field.add('Distance')
                gmsh.model.mesh.field.setNumbers(bf, 'SurfacesList', cl['bore'])
                gmsh.model.mesh.field.setNumber(bf, 'Sampling', 40)
                btf = gmsh.model.mesh.field.add('Threshold')
                gmsh.model.mesh.field.setNumber(btf, 'InField', bf)
                gmsh.model.mesh.field.setNumber(btf, 'SizeMin', bore_h)
                gmsh.model.mesh.field.setNumber(btf, 'SizeMax', sizes.body * m)
                gmsh.model.mesh.field.setNumber(btf, 'DistMin', 0.5 * bore_h)
                gmsh.model.mesh.field.setNumber(btf, 'DistMax', 0.5 * bore_h + gear.bore_radius)
                fields_min.append(btf)
            built[name] = built[name] + (sorted(in_mesh),)
        for name in gears:
            gear, centre, ang0, gg, bid = placement[name]
            h = {k: (sizes.fine if k in built[name][3] else sizes.tooth) * m
                 for k in range(gear.teeth)}
            _min_divisions(gmsh, classes[name], built[name][2], h, gear.face_width)
        generate(gmsh, fields_min, order, sizes.body * m)
        t_mesh = time.perf_counter() - t_start
        vb = {built[name][0]: placement[name][4] for name in gears}
        nodes, elements, body, sfaces, sbody, lookup, n_straight = _extract(gmsh, order, vb)
        node_sets = {}
        face_sets = {}
        for name in gears:
            cl = classes[name]
            node_sets[f'{name}_bore'] = _surface_nodes(gmsh, lookup, cl.get('bore', []))
            unions = {'drive': [], 'coast': [], 'fillets': [], 'tip': [], 'root': []}
            for key, surfs in cl.items():
                if not isinstance(key, tuple):
                    continue
                kind, k, side, = key
                if kind == 'flank':
                    label = f'{name}_tooth{k:03d}_{side}'
                    unions[side].extend(surfs)
                elif kind == 'fillet':
                    label = f'{name}_tooth{k:03d}_fillet_{side}'
                    unions['fillets'].extend(surfs)
                else:
                    unions[kind].extend(surfs)
                    continue
                node_sets[label] = _surface_nodes(gmsh, lookup, surfs)
                if kind == 'flank' and k == 0 and side == 'drive':
                    face_sets[name] = surfs
            for u, surfs in unions.items():
                node_sets[f'{name}_{u}'] = _surface_nodes(gmsh, lookup, surfs)
        ref_faces = {}
        ftype = 2 if order == 1 else 9
        npf = 3 if order == 1 else 6
        for name, surfs in face_sets.items():
            fl = [lookup[np.asarray(gmsh.model.mesh.getElementsByType(ftype, s)[1],
                                    dtype=np.int64).reshape(-1, npf)] for s in surfs]
            ref_faces[name] = np.concatenate(fl)
        gmsh_version = gmsh.__version__
    off = {}
    for name in gears:
        gear = placement[name][0]
        idx = node_sets[f'{name}_bore']
        c = placement[name][1]
        r = np.hypot(nodes[idx, 0] - c[0], nodes[idx, 1] - c[1])
        if idx.size and np.max(np.abs(r - gear.bore_radius)) > 1e-9 * gear.bore_radius:
            now = (bore_sizes or {}).get(name)
            off[name] = (2.0 * math.pi * gear.bore_radius / BORE_SEGMENTS if now is None
                         else 0.5 * now)
    if off:
        tries = dict(bore_sizes or {})
        if any(h < 0.05 * gearset.pinion.module for h in off.values()):
            raise RuntimeError(f'mesh_gear_pair: the bore of {", ".join(off)} keeps nodes off '
                               'the cylinder even with a fine bore mesh (the elements there '
                               'stay inverted): use a finer preset')
        tries.update(off)
        return mesh_gear_pair(gearset, preset=preset, order=order, s_grid=s_grid,
                              n_contact=n_contact, sizes=sizes, gears=gears, threads=threads,
                              bore_sizes=tries)
    node_weights = {}
    S = s_grid.size
    cpoint = np.zeros((2, S, 3))
    cnormal = np.zeros((2, S, 3))
    for name in gears:
        gear, centre, ang0, gg, bid = placement[name]
        radius = (geom.contact_radius_pinion(s_grid) if bid == 0
                  else geom.contact_radius_wheel(s_grid))
        radius = np.clip(radius, built[name][2].form_radius, gg.tip_radius)
        p2 = _rot(prof.involute_flank(gear, radius), ang0, centre)
        n2 = _rot(prof.flank_normal(gear, radius), ang0, (0.0, 0.0))
        cpoint[bid, :, :2] = p2
        cnormal[bid, :, :2] = n2
        roll = np.sqrt(np.clip(radius ** 2 - gg.base_radius ** 2, 0.0, None))
        lo = math.sqrt(max(built[name][2].form_radius ** 2 - gg.base_radius ** 2, 0.0))
        hi = math.sqrt(gg.tip_radius ** 2 - gg.base_radius ** 2)
        span = hi - lo
        roll = np.clip(roll, lo + 1e-9 * span, hi - 1e-9 * span)
        for i in range(S):
            idx, w = _contact_weights(nodes, ref_faces[name], gear, roll[i], gg.base_radius,
                                      centre)
            key = f'{name}_contact{i:03d}'
            node_sets[key] = idx
            node_weights[key] = w
    counts = {'nodes': int(nodes.shape[0]), 'elements': int(elements.shape[0]),
              'elements_pinion': int(np.sum(body == 0)), 'elements_wheel': int(np.sum(body == 1)),
              'surface_triangles': int(sfaces.shape[0])}
    meta = {
        'kind': 'gear_pair', 'preset': preset if sizes is PRESETS.get(preset) else 'custom',
        'order': order, 'gears': list(gears), 'module': m,
        'size_tooth': sizes.tooth * m, 'size_body': sizes.body * m, 'size_fine': sizes.fine * m,
        'counts': counts, 'mesh_seconds': round(t_mesh, 3),
        'straightened_elements': n_straight,
        'bore_size': {n: (bore_sizes or {}).get(n) for n in gears},
        'total_seconds': round(time.perf_counter() - t_start, 3), 'gmsh': gmsh_version,
        'centre_distance': a, 'reference_tooth': [0, 0],
        'reference_contact_s': float(tooth_s[gears[0]][0]),
        'teeth_in_mesh': {n: built[n][3] for n in gears},
        'tooth_contact_s': {n: tooth_s[n].tolist() for n in gears},
        'form_radius': {n: built[n][2].form_radius for n in gears},
    }
    return GearMesh(nodes=nodes, elements=elements, order=order, body=body, node_sets=node_sets,
                    surface_triangles=sfaces[:, :3].copy(), surface_faces=sfaces,
                    surface_body=sbody, node_weights=node_weights, s_grid=s_grid,
                    contact_point=cpoint, contact_normal=cnormal, metadata=meta)


def mesh_single_gear(gearset, which, preset='coarse', order=2, **kwargs):
    """Mesh one gear ('pinion' or 'wheel') in its pair placement; see mesh_gear_pair."""
    if which not in GEARS:
        raise ValueError(f'which = {which!r}: allowed {", ".join(GEARS)}')
    return mesh_gear_pair(gearset, preset=preset, order=order, gears=(which,), **kwargs)


# ---------------------------------------------------------------------------------------------
# Validation solids

def _simple_mesh(kind, build, size, order, sets, meta):
    """Mesh one OCC solid made by build(occ), with coordinate-defined node sets."""
    if order not in (1, 2):
        raise ValueError(f'order = {order!r}: allowed 1 or 2')
    if not (math.isfinite(size) and size > 0.0):
        raise ValueError(f'size = {size!r}: must be > 0 (m)')
    t0 = time.perf_counter()
    with _Session(kind) as gmsh:
        vol = build(gmsh.model.occ)
        gmsh.model.occ.synchronize()
        _set_common_options(gmsh, order, size)
        gmsh.option.setNumber('Mesh.MeshSizeMin', 0.5 * size)
        gmsh.model.mesh.generate(3)
        if order == 2:
            gmsh.model.mesh.setOrder(2)
        nodes, elements, body, sfaces, sbody, _, n_straight = _extract(gmsh, order, {vol: 0})
    node_sets = {name: np.nonzero(fn(nodes))[0].astype(np.int64) for name, fn in sets.items()}
    meta = dict(meta, kind=kind, order=order, size=size, straightened_elements=n_straight,
                counts={'nodes': int(nodes.shape[0]), 'elements': int(elements.shape[0])},
                mesh_seconds=round(time.perf_counter() - t0, 3))
    return GearMesh(nodes=nodes, elements=elements, order=order, body=body, node_sets=node_sets,
                    surface_triangles=sfaces[:, :3].copy(), surface_faces=sfaces,
                    surface_body=sbody, metadata=meta)


def mesh_box(lx, ly, lz, size, order=2):
    """
    Mesh the box [0, lx] x [0, ly] x [0, lz] (m), e.g. a cantilever beam along x.

    Node sets: fixed_end (x = 0), free_end (x = lx), all within 1e-9 lx of the plane.
    """
    for n, v in (('lx', lx), ('ly', ly), ('lz', lz)):
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f'mesh_box: {n} = {v!r} must be > 0 (m)')
    tol = 1e-9 * lx

    def build(occ):
        return occ.addBox(0.0, 0.0, 0.0, lx, ly, lz)
    sets = {'fixed_end': lambda x: np.abs(x[:, 0]) <= tol,
            'free_end': lambda x: np.abs(x[:, 0] - lx) <= tol}
    return _simple_mesh('box', build, size, order, sets, {'lx': lx, 'ly': ly, 'lz': lz})


def mesh_annulus(r_in, r_out, thickness, size, order=2):
    """
    Mesh an annular plate r_in <= r <= r_out, 0 <= z <= thickness (m), axis z.

    Node sets: inner_edge (r = r_in), outer_edge (r = r_out), within 1e-7 r_out (the
    surface nodes of the curved faces lie on the cylinders to round-off).
    """
    if not (0.0 < r_in < r_out and thickness > 0.0):
        raise ValueError(f'mesh_annulus: need 0 < r_in ({r_in!r}) < r_out ({r_out!r}) and'
                         f' thickness ({thickness!r}) > 0 (m)')
    tol = 1e-7 * r_out

    def build(occ):
        c1 = occ.addCylinder(0.0, 0.0, 0.0, 0.0, 0.0, thickness, r_out)
        c2 = occ.addCylinder(0.0, 0.0, 0.0, 0.0, 0.0, thickness, r_in)
        res, _ = occ.cut([(3, c1)], [(3, c2)])
        return res[0][1]
    sets = {'inner_edge': lambda x: np.abs(np.hypot(x[:, 0], x[:, 1]) - r_in) <= tol,
            'outer_edge': lambda x: np.abs(np.hypot(x[:, 0], x[:, 1]) - r_out) <= tol}
    return _simple_mesh('annulus', build, size, order, sets,
                        {'r_in': r_in, 'r_out': r_out, 'thickness': thickness})


# ---------------------------------------------------------------------------------------------
# Public names of the gmsh helpers that the periodic sector mesher (gear_twin.fe.sector) shares
# with mesh_gear_pair (kept as aliases of the private names so that this file's body is not
# renamed under parallel edits)

Session = _Session
classify_surfaces = _classify_surfaces
min_divisions = _min_divisions
extract = _extract
surface_nodes = _surface_nodes
contact_weights = _contact_weights
rotate_2d = _rot
polyline_centroid = _centroid
arc_centroid = _arc_centroid
