"""
A contact-refined slab of the gear pair for a CalculiX loaded-contact check of the LTCA.

The loaded tooth contact of gear_twin (``gear_twin.model.tooth_contact``) takes each tooth's
compliance from FE unit loads and the flank contact from a closed form (Weber's load-dependent
flattening of both teeth to their centre lines, ``tooth_contact.LineContact``). An independent
check is a static FE run where the teeth really touch: the flanks meet along a line, the Hertzian
contact band is ~0.2 mm wide at the rated load, and a penalty contact resolves that only with
elements much smaller than the band on both flanks. A 3D mesh of the 20 mm wide gears with such
elements is out of reach on a small machine, so the check uses a *slab*: the same gear pair with a
thin face width t (free faces, the same 3D elasticity problem as gear_twin's own FE basis of that
slab), meshed in the transverse plane with gmsh and extruded into one layer of 15-node wedges
(CalculiX C3D15).

``slab_mesh(gearset, s, sizes)`` meshes the pair in the position where the drive flanks of
pinion tooth 0 and wheel tooth 0 touch at s along the line of action (exact involute
conjugate placement; the other pairs follow from the tooth spacing) with

- element size ``sizes.contact`` within ``sizes.contact_radius`` of every contact point of a
  pair on the path (both flanks), growing linearly with the distance at ``sizes.growth``;
- ``sizes.flank`` on the drive flanks of the teeth that can touch, ``sizes.tooth`` at the
  other tooth outlines, ``sizes.body`` at the bores (linear in radius in between).

The flanks are splines through ``sizes.n_flank`` exact involute points (fe.profile): the
mesh nodes lie on the involute to ~1e-10 m. The profile has no modification: the check compares
unmodified flanks (gear_twin's LTCA of the same slab with tip/root relief 0).

``extrude(slab, thickness)`` gives the wedge mesh (CalculiX node order), ``write_deck`` the
CalculiX input (*CONTACT PAIR surface to surface, frictionless, linear pressure-overclosure;
wheel bore fixed, the pinion bore a rigid body turned by the torque on its rotation node) and
``read_results`` the pinion rotation and the normal force of every pair from the .dat file.

All SI (m, N, rad). No ROS imports; gmsh is imported inside the functions.
"""

from dataclasses import dataclass
import math
from pathlib import Path

from gear_twin.fe.mesh import _Session, _tooth_contact_s, tooth_angles
from gear_twin.model import profile as prof
from gear_twin.model.geometry import pair_geometry
import numpy as np

#: C3D15 lateral faces (CalculiX face number) of the wedge built on triangle edge (a, b).
EDGE_FACE = {(0, 1): 3, (1, 2): 4, (2, 0): 5}


@dataclass(frozen=True)
class SlabSizes:
    """Element sizes (m) of the contact-refined slab mesh."""

    contact: float = 0.04e-3         # at the contact points of the pairs on the path
    contact_radius: float = 0.25e-3  # radius of the zone of constant contact size
    growth: float = 0.5              # size increase per unit distance beyond that zone (-)
    flank: float = 0.3e-3            # on the drive flanks of the teeth that can touch
    tooth: float = 2.5e-3            # at the tooth outlines and in the rims
    body: float = 8.0e-3             # at the bores
    n_flank: int = 60                # involute points per candidate flank (spline)

    def __post_init__(self):
        for name in ('contact', 'contact_radius', 'flank', 'tooth', 'body'):
            v = getattr(self, name)
            if not (math.isfinite(v) and 1e-6 <= v <= 0.05):
                raise ValueError(f'SlabSizes.{name} = {v!r} m: allowed [1e-6, 0.05] m')
        if not (self.contact <= self.flank <= self.tooth <= self.body):
            raise ValueError(f'SlabSizes: need contact <= flank <= tooth <= body, got '
                             f'{self.contact!r}, {self.flank!r}, {self.tooth!r}, {self.body!r}')
        if not (0.05 <= self.growth <= 2.0):
            raise ValueError(f'SlabSizes.growth = {self.growth!r}: allowed [0.05, 2]')
        if not (8 <= self.n_flank <= 400):
            raise ValueError(f'SlabSizes.n_flank = {self.n_flank!r}: allowed [8, 400]')

    def refined(self, factor):
        """Return these sizes with contact, flank and contact zone divided by factor."""
        return SlabSizes(contact=self.contact / factor, contact_radius=self.contact_radius,
                         growth=self.growth, flank=self.flank / factor, tooth=self.tooth,
                         body=self.body, n_flank=self.n_flank)


@dataclass(frozen=True)
class SlabMesh:
    """
    The transverse (2D) mesh of the pair at one position.

    ``nodes`` (n, 2) m; ``triangles`` (e, 6) 0-based, gmsh order (corners counter-clockwise,
    then mid-edge nodes 0-1, 1-2, 2-0); ``body`` (e,) 0 pinion, 1 wheel; ``flank_edges``
    {(gear, tooth): (k, 2) int (triangle, local edge 0..2)} of the candidate drive flanks;
    ``bore`` {gear: node indices}; ``pairs`` list of (pinion tooth, wheel tooth, s) for the
    pairs whose flanks can touch (s along the line of action from A); ``angles`` (pinion,
    wheel) rotation of tooth 0 from the meshed placement of fe.mesh (rad).
    """

    nodes: np.ndarray
    triangles: np.ndarray
    body: np.ndarray
    flank_edges: dict
    bore: dict
    pairs: list
    angles: tuple
    s: float
    interference: float = 0.0


def placement(gearset, s, geom=None):
    """
    Rotations (pinion, wheel) in rad of tooth 0 that put the reference pair at s.

    Relative to fe.mesh's meshed placement (pinion tooth 0 on the line of centres): the pinion
    turns by d1 = ds / r_b1, the wheel by -ds / r_b2, ds = s - s_ref, which keeps every pair
    conjugate (exact involutes: the drive flanks of each pair stay on the line of action).
    """
    geom = pair_geometry(gearset) if geom is None else geom
    ang = tooth_angles(gearset)
    s_ref = float(_tooth_contact_s(geom, 0, ang['pinion'][:1], gearset.pinion.teeth,
                                   geom.pinion.pitch_thickness, geom.pinion.pitch_radius,
                                   geom.pinion.base_radius, gearset.pinion.pressure_angle)[0])
    ds = s - s_ref
    return ds / geom.pinion.base_radius, -ds / geom.wheel.base_radius


def tooth_positions(gearset, angles, geom=None):
    """Positions s (m) of every tooth's drive flank on the line of action after rotation."""
    geom = pair_geometry(gearset) if geom is None else geom
    ang = tooth_angles(gearset)
    out = {}
    for bid, name, rot in ((0, 'pinion', angles[0]), (1, 'wheel', angles[1])):
        gear, gg = getattr(gearset, name), getattr(geom, name)
        out[name] = _tooth_contact_s(geom, bid, ang[name] + rot, gear.teeth, gg.pitch_thickness,
                                     gg.pitch_radius, gg.base_radius, gear.pressure_angle)
    return out


def candidate_pairs(gearset, angles, geom=None, margin=0.6):
    """
    Pairs (pinion tooth, wheel tooth, s) whose drive flanks face each other near the path.

    A pair is a pinion and a wheel tooth at the same s (to 1e-9 m) with s within margin base
    pitches of the path of contact [0, g_alpha].
    """
    geom = pair_geometry(gearset) if geom is None else geom
    pos = tooth_positions(gearset, angles, geom)
    pb, ga = geom.base_pitch, geom.path_of_contact
    out = []
    for p, sp in enumerate(pos['pinion']):
        if not (-margin * pb < sp < ga + margin * pb):
            continue
        w = int(np.argmin(np.abs(pos['wheel'] - sp)))
        if abs(pos['wheel'][w] - sp) < 1e-9:
            out.append((p, w, float(sp)))
    return sorted(out, key=lambda t: t[2])


def contact_point(geom, s):
    """Point (2,) on the line of action at s (pinion centre at the origin, fe.mesh frame)."""
    aw = geom.working_pressure_angle
    t1 = geom.pinion.base_radius * np.array([math.cos(aw), -math.sin(aw)])
    t2 = (np.array([geom.centre_distance, 0.0])
          + geom.wheel.base_radius * np.array([-math.cos(aw), math.sin(aw)]))
    u = (t2 - t1) / np.linalg.norm(t2 - t1)
    return t1 + (geom.approach_start + s) * u


def _num(v):
    """Format a real for a gmsh MathEval expression: fixed point, in parentheses."""
    return f'({float(v):.15f})'


def _rot(points, angle, centre):
    c, s = math.cos(angle), math.sin(angle)
    p = np.asarray(points, dtype=float) - centre
    return np.stack([centre[0] + c * p[:, 0] - s * p[:, 1],
                     centre[1] + s * p[:, 0] + c * p[:, 1]], axis=-1)


def _gear_surface(gmsh, gear, centre, angle0, refined_teeth, sizes):
    """Add one gear's transverse face; return (surface, {tooth: drive flank curve}, bore)."""
    occ = gmsh.model.occ
    coarse = prof.tooth_profile(gear, n_fillet=8, n_flank=10)
    fine = prof.tooth_profile(gear, n_fillet=8, n_flank=sizes.n_flank)
    z = gear.teeth
    pitch = 2.0 * math.pi / z
    c_tag = occ.addPoint(centre[0], centre[1], 0.0)
    curves, drive = [], {}
    first, prev = None, None

    def pts(arr):
        return [occ.addPoint(float(x), float(y), 0.0) for x, y in arr]

    for k in range(z):
        tp = fine if k in refined_teeth else coarse
        ang = angle0 + k * pitch
        p_cf = pts(_rot(tp.mirrored(tp.fillet), ang, centre))
        p_ck = pts(_rot(tp.mirrored(tp.flank), ang, centre)[1:])
        p_dk = pts(_rot(tp.flank[::-1], ang, centre))
        p_df = pts(_rot(tp.fillet[::-1], ang, centre)[1:])
        if prev is not None:
            curves.append(occ.addCircleArc(prev, c_tag, p_cf[0]))
        else:
            first = p_cf[0]
        curves.append(occ.addSpline(p_cf))
        curves.append(occ.addSpline([p_cf[-1]] + p_ck))
        curves.append(occ.addCircleArc(p_ck[-1], c_tag, p_dk[0]))
        curves.append(occ.addSpline(p_dk))
        drive[k] = curves[-1]
        curves.append(occ.addSpline([p_dk[-1]] + p_df))
        prev = p_df[-1]
    curves.append(occ.addCircleArc(prev, c_tag, first))
    outer = occ.addCurveLoop(curves)
    bore = occ.addCircle(centre[0], centre[1], 0.0, gear.bore_radius)
    surf = occ.addPlaneSurface([outer, occ.addCurveLoop([bore])])
    return surf, drive, bore


def _mesh_gear(gearset, geom, name, angle, pairs, sizes, threads):
    """
    Mesh one gear's face in its own frame (centre at the origin, tooth 0 on +x).

    Returns (nodes in the pair frame, triangles, {tooth: edges}, bore nodes).

    gmsh meshes the gear at the origin (an outline far from the origin made its 2D mesher
    stall) and the nodes are then turned by the tooth-0 angle and moved to the gear centre.
    """
    bid = 0 if name == 'pinion' else 1
    gear, gg = getattr(gearset, name), getattr(geom, name)
    centre = np.zeros(2) if bid == 0 else np.array([geom.centre_distance, 0.0])
    teeth = sorted({p[bid] for p in pairs})
    c, s_ = math.cos(angle), math.sin(angle)
    with _Session(f'contact_slab_{name}', threads) as gmsh:
        surf, drive, bore = _gear_surface(gmsh, gear, np.zeros(2), 0.0, set(teeth), sizes)
        gmsh.model.occ.synchronize()
        fld = gmsh.model.mesh.field
        dist = fld.add('Distance')
        fld.setNumbers(dist, 'CurvesList', [drive[k] for k in teeth])
        fld.setNumber(dist, 'Sampling', 400)
        thr = fld.add('Threshold')
        fld.setNumber(thr, 'InField', dist)
        fld.setNumber(thr, 'SizeMin', sizes.flank)
        fld.setNumber(thr, 'SizeMax', sizes.body)
        fld.setNumber(thr, 'DistMin', 2.0 * sizes.flank)
        fld.setNumber(thr, 'DistMax', 2.0 * sizes.flank + (sizes.body - sizes.flank)
                      / sizes.growth)
        fields = [thr]
        for _, _, sp in pairs:
            if -1e-9 <= sp <= geom.path_of_contact + 1e-9:
                d = contact_point(geom, sp) - centre
                x, y = c * d[0] + s_ * d[1], -s_ * d[0] + c * d[1]     # gear frame
                f = fld.add('MathEval')
                fld.setString(f, 'F', f'{_num(sizes.contact)} + {_num(sizes.growth)} * max(0, '
                              f'sqrt((x - {_num(x)})^2 + (y - {_num(y)})^2) - '
                              f'{_num(sizes.contact_radius)})')
                fields.append(f)
        r_in, r_out = gear.bore_radius, gg.root_radius - 1.5 * gear.module
        k = (sizes.body - sizes.tooth) / max(r_out - r_in, 1e-12)
        f = fld.add('MathEval')
        fld.setString(f, 'F', f'max({_num(sizes.tooth)}, {_num(sizes.body)} - {_num(k)} * '
                      f'(sqrt(x^2 + y^2) - {_num(r_in)}))')
        fields.append(f)
        fmin = fld.add('Min')
        fld.setNumbers(fmin, 'FieldsList', fields)
        fld.setAsBackgroundMesh(fmin)
        for key, val in (('MeshSizeExtendFromBoundary', 0), ('MeshSizeFromPoints', 0),
                         ('MeshSizeFromCurvature', 0), ('MeshSizeMax', sizes.body),
                         ('Algorithm', 5), ('ElementOrder', 2), ('SecondOrderLinear', 0),
                         ('Optimize', 0)):
            gmsh.option.setNumber(f'Mesh.{key}', val)
        gmsh.model.mesh.generate(2)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        tags = np.asarray(tags, dtype=np.int64)
        lookup = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
        lookup[tags] = np.arange(tags.size)
        local = np.asarray(coords, dtype=float).reshape(-1, 3)[:, :2]
        _, en = gmsh.model.mesh.getElementsByType(9, surf)
        tri = lookup[np.asarray(en, dtype=np.int64).reshape(-1, 6)]
        x = local[tri[:, :3]]
        d1, d2 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]
        neg = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0] < 0.0
        tri[neg] = tri[neg][:, [0, 2, 1, 5, 4, 3]]
        edge_of = {}
        for e, (i, j, kk) in enumerate(tri[:, :3].tolist()):
            for le, (u, v) in enumerate(((i, j), (j, kk), (kk, i))):
                edge_of[(min(u, v), max(u, v))] = (e, le)
        flank = {}
        for tooth in teeth:
            _, en = gmsh.model.mesh.getElementsByType(8, drive[tooth])
            seg = lookup[np.asarray(en, dtype=np.int64).reshape(-1, 3)[:, :2]]
            flank[tooth] = np.array([edge_of[(min(u, v), max(u, v))] for u, v in seg.tolist()],
                                    dtype=np.int64)
        t, _, _ = gmsh.model.mesh.getNodes(1, bore, includeBoundary=True)
        bore_nodes = np.unique(lookup[np.asarray(t, dtype=np.int64)])
    nodes = centre + np.stack([c * local[:, 0] - s_ * local[:, 1],
                               s_ * local[:, 0] + c * local[:, 1]], axis=-1)
    return nodes, tri, flank, bore_nodes


def slab_mesh(gearset, s, sizes=SlabSizes(), geom=None, threads=1, interference=0.0):
    """
    Mesh the pair's transverse face at the position where pair (0, 0) touches at s (m).

    interference (m, >= 0): the pinion is turned on by interference / r_b1 beyond the touching
    position, so that the flanks of every pair on the path overlap by that much along the line
    of action (CalculiX's contact search then finds the pairs in its first iteration; a
    displacement-free first iteration with no contact element would otherwise "converge" with
    the pinion spun round). The LSTE of a solve is then r_b1 (rotation) + interference.
    Returns a SlabMesh (second-order triangles). Raises ValueError when s is not within half a
    base pitch of the path of contact.
    """
    geom = pair_geometry(gearset) if geom is None else geom
    pb, ga = geom.base_pitch, geom.path_of_contact
    if not (-0.5 * pb <= s <= ga + 0.5 * pb):
        raise ValueError(f'slab_mesh: s = {s!r} m: allowed [{-0.5 * pb:.6g}, '
                         f'{ga + 0.5 * pb:.6g}] m (the path of contact +- half a base pitch)')
    if not (math.isfinite(interference) and 0.0 <= interference <= 1e-5):
        raise ValueError(f'slab_mesh: interference = {interference!r} m: allowed [0, 1e-5] m')
    angles = placement(gearset, s, geom)
    pairs = candidate_pairs(gearset, angles, geom)
    angles = (angles[0] + interference / geom.pinion.base_radius, angles[1])
    ang0 = tooth_angles(gearset)
    parts, offset = [], 0
    flank_edges, bore = {}, {}
    for bid, name in enumerate(('pinion', 'wheel')):
        nodes, tri, flank, bnodes = _mesh_gear(gearset, geom, name,
                                               float(ang0[name][0]) + angles[bid], pairs,
                                               sizes, threads)
        n_tri = sum(p[1].shape[0] for p in parts)
        for tooth, edges in flank.items():
            flank_edges[(name, tooth)] = edges + np.array([n_tri, 0])
        bore[name] = bnodes + offset
        parts.append((nodes, tri + offset))
        offset += nodes.shape[0]
    tri = np.concatenate([p[1] for p in parts])
    body = np.concatenate([np.full(p[1].shape[0], b, dtype=np.int8)
                           for b, p in enumerate(parts)])
    return SlabMesh(nodes=np.concatenate([p[0] for p in parts]), triangles=tri, body=body,
                    flank_edges=flank_edges, bore=bore, pairs=pairs, angles=angles, s=float(s),
                    interference=float(interference))


def flank_deviation(slab, gearset, geom=None):
    """
    Largest distance (m) of the candidate flank nodes from the exact involute of their tooth.

    Measured as the spread of the involute parameter w = r_b (polar angle) -+ (inv. roll) along
    each flank (w is constant on an involute): the nodes of a perfect flank give 0.
    """
    from gear_twin.model.tooth_contact import _involute_parameter, line_frame
    geom = pair_geometry(gearset) if geom is None else geom
    f = line_frame(geom)
    worst = 0.0
    for (name, tooth), edges in slab.flank_edges.items():
        loc = np.array([[0, 1, 3], [1, 2, 4], [2, 0, 5]])
        idx = np.unique(slab.triangles[edges[:, 0][:, None], loc[edges[:, 1]]])
        p = slab.nodes[idx]
        if name == 'pinion':
            w = _involute_parameter(p, np.zeros(2), f.t1, geom.pinion.base_radius, f.sigma1)
        else:
            w = _involute_parameter(p, f.o2, f.t2, geom.wheel.base_radius, f.sigma2)
        w = w[np.isfinite(w)]
        worst = max(worst, float(np.ptp(w)))
    return worst


@dataclass(frozen=True)
class WedgeMesh:
    """One layer of 15-node wedges (CalculiX C3D15 order, 0-based) of a SlabMesh."""

    nodes: np.ndarray       # (n, 3) m
    elements: np.ndarray    # (e, 15)
    bore: dict              # gear -> node indices (all three layers)


def extrude(slab, thickness):
    """
    Extrude a SlabMesh over z in [-t/2, t/2] into one layer of C3D15 wedges.

    Each 2D node gets a bottom and a top node; corner nodes also a mid-thickness node. Wedge
    nodes: 1-3 bottom corners, 4-6 top corners, 7-9 bottom mid-edge (1-2, 2-3, 3-1), 10-12
    top mid-edge, 13-15 mid-thickness (1-4, 2-5, 3-6); triangles counter-clockwise seen from
    +z, so det J > 0.
    """
    if not (math.isfinite(thickness) and thickness > 0.0):
        raise ValueError(f'extrude: thickness = {thickness!r} m: must be > 0')
    n = slab.nodes.shape[0]
    corner = np.unique(slab.triangles[:, :3])
    mid_id = np.full(n, -1, dtype=np.int64)
    mid_id[corner] = 2 * n + np.arange(corner.size)
    h = 0.5 * thickness
    xy = slab.nodes
    nodes = np.concatenate([np.column_stack([xy, np.full(n, -h)]),
                            np.column_stack([xy, np.full(n, h)]),
                            np.column_stack([xy[corner], np.zeros(corner.size)])])
    t = slab.triangles
    elements = np.concatenate([t[:, :3], t[:, :3] + n, t[:, 3:6], t[:, 3:6] + n,
                               mid_id[t[:, :3]]], axis=1)
    bore = {}
    for g, idx in slab.bore.items():
        m = mid_id[idx]
        bore[g] = np.concatenate([idx, idx + n, m[m >= 0]])
    return WedgeMesh(nodes=nodes, elements=elements, bore=bore)


def _real(v):
    r = repr(float(v))
    return r if len(r) <= 20 else f'{v:.13e}'


def contact_patch(slab, gearset, name, tooth, s, half_length, geom=None):
    """
    Return the flank edges (k, 2) of (gear, tooth) near the contact point of the pair at s.

    The edges whose mid-node lies within half_length of the contact point on the line of action
    (the whole flank for a pair off the path, whose contact is at a tip corner).
    """
    geom = pair_geometry(gearset) if geom is None else geom
    edges = slab.flank_edges[(name, tooth)]
    if not (0.0 <= s <= geom.path_of_contact):
        return edges
    mid = slab.nodes[slab.triangles[edges[:, 0], 3 + edges[:, 1]]]
    d = np.hypot(*(mid - contact_point(geom, s)).T)
    return edges[d <= half_length]


def write_deck(slab, wedges, gearset, torque, path, penalty, spring=0.0, patch=None,
               pairs=None):
    """
    Write the CalculiX static contact input of a slab; return the surface names per pair.

    patch: half length (m) of the contact surfaces around each pair's contact point on the
    path (``contact_patch``; None: the whole flanks). pairs: indices into slab.pairs of the
    pairs to put in contact (default all).

    One *CONTACT PAIR per candidate pair (surface to surface, frictionless, linear
    pressure-overclosure of slope ``penalty`` Pa/m): pinion drive flank slave, wheel drive flank
    master. Wheel bore fixed; the pinion bore is a rigid body whose rotation node carries the
    torque (N m, about +z) and a torsional spring ``spring`` (N m / rad; 0: none) that keeps the
    first iteration regular before the flanks close.
    """
    n = wedges.nodes.shape[0]
    ref, rot = n + 1, n + 2
    out = ['*HEADING', 'gear_twin contact slab: static contact of the pair at one position',
           '*NODE, NSET=NALL']
    out += [f'{i + 1}, {_real(x)}, {_real(y)}, {_real(z)}'
            for i, (x, y, z) in enumerate(wedges.nodes.tolist())]
    out += ['*NODE, NSET=REFN', f'{ref}, 0.0, 0.0, 0.0', '*NODE, NSET=ROTN',
            f'{rot}, 0.0, 0.0, 0.0', '*ELEMENT, TYPE=C3D15, ELSET=EALL']
    out += [f'{k + 1}, ' + ', '.join(map(str, e[:10])) + ',\n' + ', '.join(map(str, e[10:]))
            for k, e in enumerate((wedges.elements + 1).tolist())]
    n_el = wedges.elements.shape[0]
    if spring > 0.0:
        out += ['*ELEMENT, TYPE=SPRING1, ELSET=ESPRING', f'{n_el + 1}, {rot}']
    for g in ('pinion', 'wheel'):
        ids = wedges.bore[g] + 1
        out.append(f'*NSET, NSET={g.upper()}_BORE')
        out += [', '.join(map(str, ids[i:i + 16].tolist())) for i in range(0, ids.size, 16)]
    names = []
    chosen = range(len(slab.pairs)) if pairs is None else pairs
    for i in chosen:
        p, w, sp = slab.pairs[i]
        pair = []
        for g, tooth in (('pinion', p), ('wheel', w)):
            name = f'S_{g[0].upper()}{tooth:03d}'
            edges = (slab.flank_edges[(g, tooth)] if patch is None else
                     contact_patch(slab, gearset, g, tooth, sp, patch))
            out.append(f'*SURFACE, NAME={name}, TYPE=ELEMENT')
            out += [f'{e + 1}, S{EDGE_FACE[(le, (le + 1) % 3)]}' for e, le in edges.tolist()]
            pair.append(name)
        names.append(tuple(pair))
    mat = gearset.material
    out += ['*MATERIAL, NAME=STEEL', '*ELASTIC',
            f'{_real(mat.youngs_modulus)}, {_real(mat.poisson_ratio)}',
            '*SOLID SECTION, ELSET=EALL, MATERIAL=STEEL']
    if spring > 0.0:
        out += ['*SPRING, ELSET=ESPRING', '3', _real(spring)]
    out += [f'*RIGID BODY, NSET=PINION_BORE, REF NODE={ref}, ROT NODE={rot}',
            '*SURFACE INTERACTION, NAME=SI', '*SURFACE BEHAVIOR, PRESSURE-OVERCLOSURE=LINEAR',
            f'{_real(penalty)}']
    for slave, master in names:
        out += ['*CONTACT PAIR, INTERACTION=SI, TYPE=SURFACE TO SURFACE', f'{slave}, {master}']
    out += ['*BOUNDARY', 'WHEEL_BORE, 1, 3', f'{ref}, 1, 3', f'{rot}, 1, 2',
            '*STEP, INC=100', '*STATIC', '1.0, 1.0',
            '*CLOAD', f'{rot}, 3, {_real(torque)}',
            '*NODE PRINT, NSET=ROTN', 'U']
    for slave, master in names:
        out += [f'*CONTACT PRINT, SLAVE={slave}, MASTER={master}', 'CF']
    out += ['*END STEP', '']
    Path(path).write_text('\n'.join(out))
    return names


def read_results(dat, names):
    """
    Return (rotation of the pinion's rotation node about z in rad, (P, 2) pair forces in N).

    From the .dat file of a deck of ``write_deck``: ``*NODE PRINT`` of the rotation node and
    one ``*CONTACT PRINT, CF`` block per pair (the total force on the slave flank, x and y).
    Raises RuntimeError naming the file when a block is missing (ccx did not converge).
    """
    text = Path(dat).read_text()
    head = 'displacements (vx,vy,vz) for set ROTN'
    if head not in text:
        raise RuntimeError(f'{dat}: no rotation-node output (did ccx converge? see its .sta)')
    rows = [ln.split() for ln in text.split(head)[-1].splitlines()[1:] if ln.strip()]
    theta = float(rows[0][3])
    forces = np.zeros((len(names), 2))
    for i, (slave, master) in enumerate(names):
        key = f'statistics for slave set {slave}, master set {master}'
        if key not in text:
            raise RuntimeError(f'{dat}: no contact force block for pair {slave}/{master}')
        block = text.split(key)[-1].split('total surface force')[1].splitlines()
        vals = [ln.split() for ln in block[1:] if ln.strip()][0]
        forces[i] = float(vals[0]), float(vals[1])
    return theta, forces
