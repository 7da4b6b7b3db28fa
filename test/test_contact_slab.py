"""The contact-refined slab of the CalculiX LTCA check: placement, mesh, wedges, deck, ccx run."""

import math
import shutil
import subprocess

from gear_twin.fe import contact_slab as cs
from gear_twin.model import profile as prof
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.params import Gear, GearSet
from gear_twin.model.tooth_contact import _involute_parameter, line_frame
import numpy as np
import pytest

GS = GearSet(pinion=Gear(teeth=19, module=0.002, face_width=0.002, bore_radius=0.005),
             wheel=Gear(teeth=31, module=0.002, face_width=0.002, bore_radius=0.008))
SIZES = cs.SlabSizes(contact=0.1e-3, contact_radius=0.2e-3, growth=0.5, flank=0.3e-3,
                     tooth=1.5e-3, body=4e-3, n_flank=40)


def _quadratic_areas(nodes, tri):
    """Areas of 6-node triangles (gmsh order) from det J at the 3 edge-midpoint points."""
    x = nodes[tri]
    out = np.zeros(tri.shape[0])
    for a, b in ((0.5, 0.0), (0.5, 0.5), (0.0, 0.5)):
        lam = (1.0 - a - b, a, b)
        # gradients of N_i with respect to (a, b)
        dn = np.array([[1 - 4 * lam[0], 4 * lam[1] - 1, 0, 4 * (lam[0] - lam[1]), 4 * lam[2],
                        -4 * lam[2]],
                       [1 - 4 * lam[0], 0, 4 * lam[2] - 1, -4 * lam[1], 4 * lam[1],
                        4 * (lam[0] - lam[2])]])
        j = np.einsum('kn,enc->ekc', dn, x)
        out += (j[:, 0, 0] * j[:, 1, 1] - j[:, 0, 1] * j[:, 1, 0]) / 6.0
    return out


@pytest.fixture(scope='module')
def slab():
    geom = pair_geometry(GS)
    return cs.slab_mesh(GS, 0.4 * geom.base_pitch, SIZES, geom), geom


def test_sizes_are_validated():
    with pytest.raises(ValueError, match='SlabSizes.contact'):
        cs.SlabSizes(contact=0.0)
    with pytest.raises(ValueError, match='contact <= flank'):
        cs.SlabSizes(contact=1e-3, flank=0.5e-3)
    with pytest.raises(ValueError, match='slab_mesh: s ='):
        cs.slab_mesh(GS, 1.0, SIZES)
    with pytest.raises(ValueError, match='interference'):
        cs.slab_mesh(GS, 1e-3, SIZES, interference=-1e-7)


def test_placement_is_conjugate(slab):
    # the contact point at s lies on the involute of both flanks of pair (0, 0): the involute
    # parameter (constant along an involute) of the point equals that of the rotated flanks
    sl, geom = slab
    f = line_frame(geom)
    pb = geom.base_pitch
    assert [round(p[2] / pb - 0.4, 9) for p in sl.pairs] == [-1.0, 0.0, 1.0]
    q = cs.contact_point(geom, 0.4 * pb)
    for name, bid, centre, tangent, rb, sig in (
            ('pinion', 0, np.zeros(2), f.t1, geom.pinion.base_radius, f.sigma1),
            ('wheel', 1, f.o2, f.t2, geom.wheel.base_radius, f.sigma2)):
        gear = getattr(GS, name)
        flank = prof.involute_flank(gear, np.linspace(geom.pinion.base_radius * 0 + getattr(
            geom, name).base_radius * 1.001, getattr(geom, name).tip_radius, 9))
        ang = cs.tooth_angles(GS)[name][0] + sl.angles[bid]
        pts = centre + cs._rot(flank, ang, np.zeros(2))
        w_flank = _involute_parameter(pts, centre, tangent, rb, sig)
        w_point = _involute_parameter(q[None], centre, tangent, rb, sig)
        assert np.ptp(w_flank) < 1e-12
        assert abs(w_flank[0] - w_point[0]) < 1e-12


def test_mesh_flanks_on_the_involute_and_area(slab):
    sl, geom = slab
    assert cs.flank_deviation(sl, GS, geom) < 1e-9          # spline through 40 exact points
    # face area of each gear (curved 6-node triangles, det J integrated exactly by the
    # 3-point rule) = shoelace area of its outline (dense exact profile) - the bore circle
    area = _quadratic_areas(sl.nodes, sl.triangles)
    assert np.all(area > 0.0)
    for bid, name in enumerate(('pinion', 'wheel')):
        gear = getattr(GS, name)
        tp = prof.tooth_profile(gear, n_fillet=400, n_flank=400)
        one = np.concatenate([tp.mirrored(tp.fillet), tp.mirrored(tp.flank)[1:],
                              tp.flank[::-1], tp.fillet[::-1][1:]])
        pts = np.concatenate([cs._rot(one, 2 * math.pi * k / gear.teeth, np.zeros(2))
                              for k in range(gear.teeth)])
        shoelace = 0.5 * abs(np.sum(pts[:, 0] * np.roll(pts[:, 1], -1)
                                    - np.roll(pts[:, 0], -1) * pts[:, 1]))
        # + the circular segments between the tip and root arcs and their chords
        tip_a = 2.0 * math.atan2(tp.flank[-1, 1], tp.flank[-1, 0])
        root_a = 2.0 * math.pi / gear.teeth - 2.0 * math.atan2(tp.fillet[0, 1], tp.fillet[0, 0])
        seg = sum(0.5 * r ** 2 * (a - math.sin(a)) for r, a in ((tp.tip_radius, tip_a),
                                                                (tp.root_radius, root_a)))
        exact = shoelace + gear.teeth * seg - math.pi * gear.bore_radius ** 2
        # coarse teeth: fillets are splines through 8 points, the bore a few quadratic edges
        assert abs(area[sl.body == bid].sum() / exact - 1.0) < 2e-4


def test_extruded_wedges(slab):
    sl, _ = slab
    t = 2e-3
    w = cs.extrude(sl, t)
    x = w.nodes[w.elements]
    # corners 0-2 at z = -t/2, 3-5 at +t/2 above them, mid-thickness nodes 12-14 between
    np.testing.assert_allclose(x[:, :3, 2], -t / 2)
    np.testing.assert_allclose(x[:, 3:6, 2], t / 2)
    np.testing.assert_allclose(x[:, 12:15, :2], x[:, :3, :2])
    # mid-edge nodes: at the chord midpoint on straight (interior) edges, on the curve (within
    # the sagitta of a coarse edge) on the boundary
    off = np.hypot(*(x[:, 6:9, :2] - 0.5 * (x[:, [0, 1, 2], :2] + x[:, [1, 2, 0], :2])).T)
    assert np.mean(off < 1e-12) > 0.9 and off.max() < 0.5e-3
    n = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    assert np.all(np.einsum('ij,ij->i', n, x[:, 3] - x[:, 0]) > 0.0)   # det J > 0
    a = pair_geometry(GS).centre_distance
    for g, centre in (('pinion', np.zeros(2)), ('wheel', np.array([a, 0.0]))):
        r = np.hypot(*(w.nodes[w.bore[g], :2] - centre).T)
        np.testing.assert_allclose(r, getattr(GS, g).bore_radius, rtol=1e-9)
        assert w.bore[g].size == 3 * sl.bore[g].size - sl.bore[g].size // 2
    with pytest.raises(ValueError, match='thickness'):
        cs.extrude(sl, 0.0)


def test_contact_patch_and_results_reader(slab, tmp_path):
    sl, geom = slab
    p, w, sp = sl.pairs[1]
    full = sl.flank_edges[('pinion', p)]
    patch = cs.contact_patch(sl, GS, 'pinion', p, sp, 0.5e-3, geom)
    assert 0 < patch.shape[0] < full.shape[0]
    mid = sl.nodes[sl.triangles[patch[:, 0], 3 + patch[:, 1]]]
    assert np.hypot(*(mid - cs.contact_point(geom, sp)).T).max() <= 0.5e-3
    dat = tmp_path / 'x.dat'
    dat.write_text('\n displacements (vx,vy,vz) for set ROTN and time  0.1000000E+01\n\n'
                   '       9  0.000000E+00  0.000000E+00  1.5E-04\n\n'
                   ' statistics for slave set S_P000, master set S_W000 and time 1.0\n\n'
                   '   total surface force (fx,fy,fz) and moment about the origin (mx,my,mz)\n\n'
                   '   -3.0E+01 -4.0E+01  0.0 0.0 0.0 -1.0\n')
    theta, f = cs.read_results(dat, [('S_P000', 'S_W000')])
    assert theta == 1.5e-4 and f.tolist() == [[-30.0, -40.0]]
    with pytest.raises(RuntimeError, match='S_P001'):
        cs.read_results(dat, [('S_P001', 'S_W030')])


@pytest.mark.skipif(shutil.which('ccx') is None, reason='CalculiX (ccx) not installed')
def test_ccx_contact_equilibrium(tmp_path):
    # a coarse slab solved by CalculiX: the pair forces carry the torque (moment about the
    # pinion centre) and act along the line of action; the pinion turns forward
    geom = pair_geometry(GS)
    sizes = cs.SlabSizes(contact=0.25e-3, contact_radius=0.25e-3, growth=1.0, flank=0.5e-3,
                         tooth=3e-3, body=6e-3, n_flank=20)
    sl = cs.slab_mesh(GS, 0.4 * geom.base_pitch, sizes, geom, interference=0.2e-6)
    # the interference turns the pinion on by 0.2 um / r_b1 from the touching position
    ang = cs.placement(GS, 0.4 * geom.base_pitch, geom)
    assert abs((sl.angles[0] - ang[0]) * geom.pinion.base_radius - 0.2e-6) < 1e-15
    t = 2e-3
    w = cs.extrude(sl, t)
    torque = 5.0
    on_path = [i for i, q in enumerate(sl.pairs) if 0.0 <= q[2] <= geom.path_of_contact]
    names = cs.write_deck(sl, w, GS, torque, tmp_path / 'c.inp',
                          10.0 * GS.material.youngs_modulus / sizes.contact, patch=0.8e-3,
                          pairs=on_path)
    res = subprocess.run([shutil.which('ccx'), '-i', 'c'], cwd=tmp_path, capture_output=True,
                         text=True, timeout=600, env={'OMP_NUM_THREADS': '1', 'PATH': '/usr/bin'})
    assert res.returncode == 0 and '*ERROR' not in res.stdout, res.stdout[-2000:]
    theta, fxy = cs.read_results(tmp_path / 'c.dat', names)
    assert theta > 0.0
    u = line_frame(geom).u
    fn = -fxy @ u                                 # force on the pinion: against T1 -> T2
    np.testing.assert_allclose(np.hypot(fxy[:, 0], fxy[:, 1]), np.abs(fn), rtol=1e-6)
    np.testing.assert_allclose(fn.sum(), torque / geom.pinion.base_radius, rtol=2e-3)
