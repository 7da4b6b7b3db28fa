"""gmsh meshes of the gear pair and of the validation solids against exact geometry."""

import json
import math

from gear_twin.fe.mesh import (GearMesh, mesh_annulus, mesh_box, mesh_gear_pair,
                               mesh_single_gear, MeshSize, min_jacobian_ratio, TET10_EDGES,
                               tooth_angles, tooth_contact_positions)
from gear_twin.model import profile as prof
from gear_twin.model.geometry import involute, pair_geometry
from gear_twin.model.params import Gear, GearSet, load_gearset, Web
from gear_twin.model.resources import default_gearset_path
import numpy as np
import pytest

# 5-point tetrahedron rule, exact for cubics (the det J of a 10-node tetrahedron is cubic)
_Q5 = (np.array([[0.25, 0.25, 0.25], [1 / 6, 1 / 6, 1 / 6], [0.5, 1 / 6, 1 / 6],
                 [1 / 6, 0.5, 1 / 6], [1 / 6, 1 / 6, 0.5]]),
       np.array([-4 / 5, 9 / 20, 9 / 20, 9 / 20, 9 / 20]) / 6.0)


def _grad10(xi):
    lam = np.array([1.0 - xi.sum(), *xi])
    dl = np.array([[-1.0, -1.0, -1.0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    g = [(4 * lam[i] - 1) * dl[i] for i in range(4)]
    g += [4 * (lam[a] * dl[b] + lam[b] * dl[a]) for a, b in TET10_EDGES]
    return np.array(g)


def _volumes(mesh):
    x = mesh.nodes[mesh.elements]
    if mesh.order == 1:
        return np.einsum('ij,ij->i', np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]),
                         x[:, 3] - x[:, 0]) / 6.0
    vol = np.zeros(mesh.n_elements)
    for xi, w in zip(*_Q5):
        vol += w * np.linalg.det(np.einsum('eni,nj->eij', x, _grad10(xi)))
    return vol


def _outline_area(gear, n=400):
    """Area inside the exact tooth outline (dense polygon of the profile, shoelace)."""
    tp = prof.tooth_profile(gear, n_fillet=n, n_flank=n)
    z = gear.teeth
    pitch = 2.0 * math.pi / z
    a_root = math.atan2(tp.fillet[0, 1], tp.fillet[0, 0])
    a_tip = math.atan2(tp.flank[-1, 1], tp.flank[-1, 0])
    t = np.linspace(-a_tip, a_tip, n)
    tip = np.stack([tp.tip_radius * np.cos(t), tp.tip_radius * np.sin(t)], axis=-1)
    t = np.linspace(a_root, pitch - a_root, n)
    root = np.stack([tp.root_radius * np.cos(t), tp.root_radius * np.sin(t)], axis=-1)
    one = np.concatenate([tp.mirrored(tp.fillet), tp.mirrored(tp.flank)[1:], tip[1:],
                          tp.flank[::-1][1:], tp.fillet[::-1][1:], root[1:-1]])
    # one pitch: triangles fanned from the centre
    x, y = one[:, 0], one[:, 1]
    xe, ye = np.append(x, x[0] * math.cos(pitch) - y[0] * math.sin(pitch)), \
        np.append(y, x[0] * math.sin(pitch) + y[0] * math.cos(pitch))
    return z * 0.5 * np.sum(xe[:-1] * ye[1:] - xe[1:] * ye[:-1])


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


@pytest.fixture(scope='module')
def pair10(gearset):
    return mesh_gear_pair(gearset, 'coarse', order=2)


@pytest.fixture(scope='module')
def pinion4(gearset):
    return mesh_single_gear(gearset, 'pinion', order=1, n_contact=7,
                            sizes=MeshSize(tooth=1.5, body=6.0, fine=0.6))


def test_interface(pair10, pinion4):
    for m, npe in ((pair10, 10), (pinion4, 4)):
        assert isinstance(m, GearMesh)
        assert m.nodes.dtype == np.float64 and m.nodes.shape[1] == 3
        assert m.elements.dtype == np.int64 and m.elements.shape[1] == npe
        assert m.order == (2 if npe == 10 else 1)
        assert m.body.dtype == np.int8
        assert set(np.unique(m.body)) == ({0, 1} if npe == 10 else {0})
        assert m.elements.min() == 0 and m.elements.max() == m.n_nodes - 1
        assert m.surface_triangles.shape[1] == 3
        assert np.all(_volumes(m) > 0.0)
        for name, idx in m.node_sets.items():
            assert idx.dtype == np.int64
            assert np.all(np.diff(idx) > 0), name
        assert m.metadata['counts']['nodes'] == m.n_nodes
        assert json.loads(json.dumps(m.metadata)) == m.metadata   # JSON-able for mesh_stats
    # the two bodies share no node
    used = [np.unique(pair10.elements[pair10.body == b]) for b in (0, 1)]
    assert np.intersect1d(*used).size == 0


def test_tet10_node_order_is_gmsh(pair10):
    import gmsh
    gmsh.initialize([], readConfigFiles=False, interruptible=False)
    try:
        ref = np.array(gmsh.model.mesh.getElementProperties(11)[4]).reshape(10, 3)
    finally:
        gmsh.finalize()
    corners = ref[:4]
    for j, (a, b) in enumerate(TET10_EDGES):
        np.testing.assert_allclose(ref[4 + j], 0.5 * (corners[a] + corners[b]), atol=0)
    # mid-edge nodes of the mesh sit near their edges' midpoints (curved boundary: close to)
    x = pair10.nodes[pair10.elements]
    for j, (a, b) in enumerate(TET10_EDGES):
        mid = 0.5 * (x[:, a] + x[:, b])
        length = np.linalg.norm(x[:, a] - x[:, b], axis=1)
        assert np.max(np.linalg.norm(x[:, 4 + j] - mid, axis=1) / length) < 0.3
    assert min_jacobian_ratio(pair10.nodes, pair10.elements).min() > 0.0


def test_volume_is_exact_solid(gearset, pair10):
    vol = _volumes(pair10)
    for b, gear in ((0, gearset.pinion), (1, gearset.wheel)):
        exact = gear.face_width * (_outline_area(gear) - math.pi * gear.bore_radius ** 2)
        assert vol[pair10.body == b].sum() == pytest.approx(exact, rel=2e-3)


def test_placement_and_node_sets(gearset, pair10):
    geom = pair_geometry(gearset)
    m = pair10
    a = geom.centre_distance
    centres = {'pinion': np.zeros(2), 'wheel': np.array([a, 0.0])}
    angle0 = {'pinion': 0.0, 'wheel': math.pi - math.pi / gearset.wheel.teeth}
    for name, gear, gg in (('pinion', gearset.pinion, geom.pinion),
                           ('wheel', gearset.wheel, geom.wheel)):
        c = centres[name]
        r = np.hypot(*(m.nodes[m.node_sets[f'{name}_bore'], :2] - c).T)
        np.testing.assert_allclose(r, gear.bore_radius, rtol=1e-9)
        assert m.node_sets[f'{name}_bore'].size > 10
        body = 0 if name == 'pinion' else 1
        xb = m.nodes[np.unique(m.elements[m.body == body])]
        rb = np.hypot(*(xb[:, :2] - c).T)
        assert rb.max() <= gg.tip_radius * (1 + 1e-9)
        assert rb.min() >= gear.bore_radius * (1 - 1e-9)
        np.testing.assert_allclose(np.abs(xb[:, 2]).max(), 0.5 * gear.face_width, rtol=1e-12)
        teeth = [k for k in range(gear.teeth) if f'{name}_tooth{k:03d}_drive' in m.node_sets]
        assert teeth == list(range(gear.teeth))
        # drive-flank nodes of two teeth lie on the involute of their tooth (spline through
        # 8 exact profile points in the coarse preset: 1e-7 m) and between form and tip circle
        for k in (0, gear.teeth // 3):
            x = m.nodes[m.node_sets[f'{name}_tooth{k:03d}_drive']]
            rr = np.hypot(*(x[:, :2] - c).T)
            ang = np.angle(np.exp(1j * (np.arctan2(x[:, 1] - c[1], x[:, 0] - c[0])
                                        - angle0[name] - 2 * math.pi * k / gear.teeth)))
            ref = gg.pitch_thickness / (2 * gg.pitch_radius) + involute(gear.pressure_angle) \
                - involute(np.arccos(gg.base_radius / rr))
            assert np.max(np.abs(ang - ref) * rr) < 1e-7
            assert rr.min() >= prof.form_radius(gear) * (1 - 1e-9)
            # fillet nodes between the root and the form circle, on the drive side (psi > 0)
            f = m.nodes[m.node_sets[f'{name}_tooth{k:03d}_fillet_drive']]
            rf = np.hypot(*(f[:, :2] - c).T)
            assert rf.min() >= gg.root_radius * (1 - 1e-9)
            assert rf.max() <= prof.form_radius(gear) * (1 + 1e-9)


def _assert_reference_contact(gs, s0):
    geom = pair_geometry(gs)
    assert 0.0 < s0 < geom.path_of_contact
    aw, a = geom.working_pressure_angle, geom.centre_distance
    t1 = geom.pinion.base_radius * np.array([math.cos(aw), -math.sin(aw)])
    on_line = t1 + (geom.approach_start + s0) * np.array([math.sin(aw), math.cos(aw)])
    p1 = prof.involute_flank(gs.pinion, geom.contact_radius_pinion(s0))[0]
    th = tooth_angles(gs)['wheel'][0]
    p2 = prof.involute_flank(gs.wheel, geom.contact_radius_wheel(s0))[0]
    p2 = np.array([a + math.cos(th) * p2[0] - math.sin(th) * p2[1],
                   math.sin(th) * p2[0] + math.cos(th) * p2[1]])
    np.testing.assert_allclose(p1, on_line, atol=1e-12)
    np.testing.assert_allclose(p2, on_line, atol=1e-12)
    # the same tooth pair seen from the wheel; 1 or 2 pairs in contact, one base pitch apart
    s = tooth_contact_positions(gs)
    assert s['wheel'][0] == pytest.approx(s0, abs=1e-12)
    for g in ('pinion', 'wheel'):
        inside = np.sort(s[g][(s[g] >= 0) & (s[g] <= geom.path_of_contact)])
        assert len(inside) in (1, 2)
        if len(inside) == 2:
            assert inside[1] - inside[0] == pytest.approx(geom.base_pitch, rel=1e-9)


def test_reference_teeth_are_in_contact(gearset, pair10):
    """Pinion tooth 0 and wheel tooth 0 drive flanks touch on the line of action."""
    _assert_reference_contact(gearset, pair10.metadata['reference_contact_s'])
    assert pair10.metadata['tooth_contact_s']['pinion'] == \
        tooth_contact_positions(gearset)['pinion'].tolist()
    # shifted pair (x1 + x2 != 0, larger working pressure angle): still zero backlash
    gs = GearSet(pinion=Gear(teeth=21, module=0.002, face_width=0.015, bore_radius=0.008,
                             profile_shift=0.4),
                 wheel=Gear(teeth=45, module=0.002, face_width=0.015, bore_radius=0.012,
                            profile_shift=0.1))
    _assert_reference_contact(gs, float(tooth_contact_positions(gs)['pinion'][0]))


def _check_contact_lines(m, geom, gears, exact):
    for g, name in gears:
        flank = set(m.node_sets[f'{name}_tooth000_drive'].tolist())
        radius = (geom.contact_radius_pinion(m.s_grid) if g == 0
                  else geom.contact_radius_wheel(m.s_grid))
        rb = geom.pinion.base_radius if g == 0 else geom.wheel.base_radius
        centre = np.array([0.0, 0.0]) if g == 0 else np.array([geom.centre_distance, 0.0])
        for i in range(m.s_grid.size):
            key = f'{name}_contact{i:03d}'
            idx, w = m.node_sets[key], m.node_weights[key]
            assert set(idx.tolist()) <= flank
            assert w.sum() == pytest.approx(1.0, abs=1e-12)
            x = m.nodes[idx]
            # the weights reproduce the line exactly in the flank's (roll length, z) plane ...
            roll = np.hypot(*(x[:, :2] - centre).T) ** 2 - rb ** 2   # u = roll length^2
            roll_c = radius[i] ** 2 - rb ** 2
            assert w @ roll == pytest.approx(roll_c, rel=exact)
            assert abs(w @ x[:, 2]) < 1e-9        # centred across the face width
            # ... and in space up to the chordal sag of the flat faces
            xc = w @ x
            assert math.hypot(*(xc[:2] - centre)) == pytest.approx(radius[i], abs=1e-4)
            np.testing.assert_allclose(m.contact_point[g, i, :2], xc[:2], atol=2e-4)
            n = m.contact_normal[g, i]
            assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-12)
            # outward normal of the drive flank: tangent to the base circle
            p = m.contact_point[g, i, :2] - centre
            assert abs(p[0] * n[1] - p[1] * n[0]) == pytest.approx(rb, rel=1e-12)


def test_contact_lines(gearset, pair10, pinion4):
    geom = pair_geometry(gearset)
    assert pinion4.s_grid.shape == (7,)
    np.testing.assert_allclose(pinion4.s_grid[[0, -1]], [0.0, geom.path_of_contact])
    _check_contact_lines(pinion4, geom, [(0, 'pinion')], exact=1e-8)   # linear faces: exact
    _check_contact_lines(pair10, geom, [(0, 'pinion'), (1, 'wheel')], exact=2e-3)


def test_refinement_at_teeth_in_mesh(gearset, pinion4):
    m = pinion4
    tri = m.surface_triangles

    def mean_edge(name):
        member = np.zeros(m.n_nodes, dtype=bool)
        member[m.node_sets[name]] = True
        t = tri[np.all(member[tri], axis=1)]
        x = m.nodes[t]
        return np.mean(np.linalg.norm(x[:, 1] - x[:, 0], axis=1))
    fine = mean_edge('pinion_tooth000_fillet_drive')
    far = mean_edge(f'pinion_tooth{gearset.pinion.teeth // 2:03d}_fillet_drive')
    assert fine < 0.75 * far
    assert mean_edge('pinion_tooth000_drive') < 0.75 * mean_edge('pinion_tooth019_drive')
    assert m.metadata['counts']['elements_wheel'] == 0
    assert m.metadata['teeth_in_mesh']['pinion'] == [0, 1, 37]


def test_web_gear_volume():
    web = Web(hub_radius=0.008, rim_radius=0.013, thickness=0.006)
    pinion = Gear(teeth=19, module=0.002, face_width=0.016, bore_radius=0.005, web=web)
    gs = GearSet(pinion=pinion, wheel=Gear(teeth=31, module=0.002, face_width=0.016,
                                           bore_radius=0.01))
    m = mesh_single_gear(gs, 'pinion', 'coarse', order=2)
    b = pinion.face_width
    exact = b * (_outline_area(pinion) - math.pi * pinion.bore_radius ** 2) \
        - (b - web.thickness) * math.pi * (web.rim_radius ** 2 - web.hub_radius ** 2)
    # coarse mesh of a small gear: fillet elements straightened to stay valid add ~1 % volume
    assert _volumes(m).sum() == pytest.approx(exact, rel=1.5e-2)
    # no element corner inside the recesses, corners on the recess floors
    x = m.nodes[np.unique(m.elements[:, :4])]
    r = np.hypot(x[:, 0], x[:, 1])
    ring = (r > web.hub_radius * (1 + 1e-9)) & (r < web.rim_radius * (1 - 1e-9))
    assert np.abs(x[ring, 2]).max() <= 0.5 * web.thickness * (1 + 1e-12)
    floor = np.abs(np.abs(x[:, 2]) - 0.5 * web.thickness) < 1e-9 * b
    assert floor.sum() > 10
    r_floor = r[floor]
    assert np.all((r_floor >= web.hub_radius * (1 - 1e-9))
                  & (r_floor <= web.rim_radius * (1 + 1e-9)))
    assert m.node_sets['pinion_bore'].size > 10
    assert len([k for k in m.node_sets if k.endswith('_drive') and 'tooth' in k
                and 'fillet' not in k]) == 19
    z = m.nodes[m.node_sets['pinion_bore'], 2]
    np.testing.assert_allclose([z.min(), z.max()], [-0.5 * b, 0.5 * b], atol=1e-12)


def test_box_and_annulus():
    lx, ly, lz = 0.1, 0.01, 0.012
    for order in (1, 2):
        m = mesh_box(lx, ly, lz, 0.004, order=order)
        assert _volumes(m).sum() == pytest.approx(lx * ly * lz, rel=1e-12)
        np.testing.assert_allclose(m.nodes[m.node_sets['fixed_end'], 0], 0.0, atol=1e-15)
        np.testing.assert_allclose(m.nodes[m.node_sets['free_end'], 0], lx, atol=1e-15)
        assert m.node_sets['fixed_end'].size >= 8
    r_in, r_out, t = 0.02, 0.1, 0.005
    m = mesh_annulus(r_in, r_out, t, 0.008, order=2)
    assert _volumes(m).sum() == pytest.approx(math.pi * (r_out ** 2 - r_in ** 2) * t, rel=1e-4)
    r = np.hypot(m.nodes[:, 0], m.nodes[:, 1])
    np.testing.assert_allclose(r[m.node_sets['inner_edge']], r_in, rtol=1e-7)
    np.testing.assert_allclose(r[m.node_sets['outer_edge']], r_out, rtol=1e-7)
    # every node on the inner cylinder is in the set
    assert m.node_sets['inner_edge'].size == np.sum(np.abs(r - r_in) < 1e-6 * r_out)


def test_bad_arguments(gearset):
    with pytest.raises(ValueError, match='preset'):
        mesh_gear_pair(gearset, 'huge')
    with pytest.raises(ValueError, match='order'):
        mesh_gear_pair(gearset, 'coarse', order=3)
    with pytest.raises(ValueError, match='s_grid'):
        mesh_gear_pair(gearset, 'coarse', s_grid=[-1.0])
    with pytest.raises(ValueError, match='which'):
        mesh_single_gear(gearset, 'rack')
    with pytest.raises(ValueError, match='size'):
        mesh_box(0.1, 0.01, 0.01, 0.0)
