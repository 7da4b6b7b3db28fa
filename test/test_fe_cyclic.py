"""
Cyclic-symmetry FE (one tooth sector per gear) against the full ring of the same discretisation.

A small 18/23 gear set on the coarse preset. The full-ring reference is the same sector mesh
rotated z times (``sector.ring_mesh``), solved by the full-ring path (``build_basis(mesh=...)``:
assembly of the whole ring, one factorisation, shift-invert eigen solve, ring static solves), so
both sides have exactly the same finite-element model and must agree to solver round-off. The
issue's tolerances: frequencies 0.01 %, MAC 0.999, participation and stresses 0.01 %.
"""

import json
import os

from gear_twin.cli.precompute import main
from gear_twin.fe import assembly, cyclic
from gear_twin.fe import basis as gb
from gear_twin.fe.cyclic_precompute import build_cyclic_basis
from gear_twin.fe.precompute import build_basis
from gear_twin.fe.sector import pair_ring_mesh, rotate_points
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import config_path
import numpy as np
import pytest
from scipy.spatial import cKDTree

CONFIG = config_path('paper_gearset.yaml')
N_MODES = 8
TOL = 1e-4          # 0.01 %


def _small_yaml(tmp_path):
    text = CONFIG.read_text() if hasattr(CONFIG, 'read_text') else open(CONFIG).read()
    text = text.replace('teeth: 38', 'teeth: 18').replace('teeth: 65', 'teeth: 23')
    path = tmp_path / 'small_gearset.yaml'
    path.write_text(text)
    return path


@pytest.fixture(scope='module')
def solved(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('cyclic')
    cfg = _small_yaml(tmp)
    gearset = load_gearset(cfg)
    cb, crep, parts = build_cyclic_basis(gearset, 'coarse', 2, N_MODES, config_path=str(cfg),
                                         keep=True)
    rings = {name: parts[name][2] for name in parts}
    pair, offsets = pair_ring_mesh(rings)
    fb, frep = build_basis(gearset, 'coarse', 2, N_MODES, mesh=pair, config_path=str(cfg))
    return {'gearset': gearset, 'config': cfg, 'cyclic': cb, 'cyclic_report': crep,
            'parts': parts, 'full': fb, 'full_report': frep, 'tmp': tmp, 'offsets': offsets}


def _groups(freq, rtol=1e-7):
    """Index groups of (numerically) equal frequencies."""
    out, cur = [], [0]
    for i in range(1, len(freq)):
        if abs(freq[i] - freq[cur[0]]) <= rtol * freq[cur[0]]:
            cur.append(i)
        else:
            out.append(cur)
            cur = [i]
    out.append(cur)
    return out


def test_sector_mesh_is_periodic_and_rebuilds_the_ring(solved):
    gearset = solved['gearset']
    geom = pair_geometry(gearset)
    mass = 0.0
    for name, (sec, res, ring, rmap) in solved['parts'].items():
        sm = sec.mesh
        # gmsh's periodic mesh: the right face is the left face rotated by 2 pi / z, node by
        # node, before any snapping (1e-12 of the tip radius: round-off of the mesher)
        assert sec.left.size == sec.right.size > 10
        assert sm.metadata['periodic_mismatch'] < 1e-12 * 0.1
        np.testing.assert_allclose(rotate_points(sm.nodes[sec.left], sec.angle, sec.centre),
                                   sm.nodes[sec.right], atol=1e-15)
        # the ring: z copies, shared face nodes merged (no two nodes at one place), volume z V
        v_s = assembly.element_volumes(sm.nodes, sm.elements).sum()
        v_r = assembly.element_volumes(ring.nodes, ring.elements).sum()
        np.testing.assert_allclose(v_r, sec.teeth * v_s, rtol=1e-12)
        assert ring.n_nodes == sec.teeth * (sm.n_nodes - sec.left.size)
        d, _ = cKDTree(ring.nodes).query(ring.nodes, k=2)
        assert d[:, 1].min() > 1e-6
        # every element face is either shared by two elements or on the outer surface
        e = ring.elements[:, :4]
        faces = np.sort(np.concatenate([e[:, [0, 1, 2]], e[:, [0, 1, 3]], e[:, [0, 2, 3]],
                                        e[:, [1, 2, 3]]]), axis=1)
        _, count = np.unique(faces, axis=0, return_counts=True)
        assert np.sum(count == 1) == ring.surface_triangles.shape[0]
        gg = geom.pinion if name == 'pinion' else geom.wheel
        mass += gg.mass
    np.testing.assert_allclose(solved['cyclic_report']['mass'], mass, rtol=0.01)
    np.testing.assert_allclose(solved['cyclic_report']['mass'], solved['full_report']['mass'],
                               rtol=1e-12)


def test_frequencies_equal_the_full_ring(solved):
    cb, fb = solved['cyclic'], solved['full']
    rel = np.abs(cb.frequencies / fb.frequencies - 1.0)
    assert rel.max() <= TOL * 1e-2, rel          # 1e-6: the same FE model, solver round-off
    np.testing.assert_array_equal(cb.mode_gear, fb.mode_gear)
    assert cb.config_hash == fb.config_hash
    assert cb.stats()['solution'] == 'cyclic' and fb.stats()['solution'] == 'full_ring'
    stats = cb.stats()
    assert len(stats['nodal_diameter']) == N_MODES and len(stats['wave']) == N_MODES
    # degenerate pairs: cos and sin standing waves at one frequency
    for grp in _groups(cb.frequencies):
        waves = sorted(stats['wave'][i] for i in grp)
        if len(grp) == 2:
            assert waves == ['cos', 'sin']
        else:
            assert waves == ['single']


def test_mode_shapes_mac_and_counted_nodal_diameters(solved):
    cb, fb = solved['cyclic'], solved['full']
    np.testing.assert_allclose(cb.surface_vertices, fb.surface_vertices, atol=1e-15)
    a = cb.surface_mode_shapes.reshape(N_MODES, -1).astype(float)
    b = fb.surface_mode_shapes.reshape(N_MODES, -1).astype(float)
    for grp in _groups(fb.frequencies):
        q, _ = np.linalg.qr(b[grp].T)                  # the full ring's (degenerate) subspace
        for i in grp:
            mac = np.sum((q.T @ a[i]) ** 2) / np.sum(a[i] ** 2)
            assert mac >= 0.999, (i, mac)
    # nodal diameters: sign changes around the full ring of the full-ring shapes
    stats = cb.stats()
    parts = solved['parts']
    v_off = 0
    for g, name in enumerate(('pinion', 'wheel')):
        sec, res, ring, rmap = parts[name]
        verts = np.unique(ring.surface_triangles)
        for i in np.nonzero(fb.mode_gear == g)[0]:
            shape = np.zeros((ring.n_nodes, 3))
            shape[verts] = fb.surface_mode_shapes[i, v_off:v_off + verts.size]
            counted = cyclic.counted_nodal_diameter(shape, rmap, sec.teeth)
            assert counted == stats['nodal_diameter'][i], (i, counted)
        v_off += verts.size
    assert set(stats['nodal_diameter']) != {0}       # the labels are not all trivially 0


def test_participation_and_stresses_equal_the_full_ring(solved):
    cb, fb = solved['cyclic'], solved['full']
    # modal quantities are compared through what does not depend on the choice of basis of a
    # degenerate pair: sum_i p_i(s) p_i(s') and sum_i p_i(s) sigma_i
    for grp in _groups(fb.frequencies):
        pc = cb.participation[grp].reshape(len(grp), -1)
        pf = fb.participation[grp].reshape(len(grp), -1)
        scale = np.abs(pf.T @ pf).max()
        np.testing.assert_allclose(pc.T @ pc, pf.T @ pf, atol=TOL * scale)
        sc, sf = cb.root_stress_modes[grp], fb.root_stress_modes[grp]
        scale = np.abs(pf.T @ sf).max()
        np.testing.assert_allclose(pc.T @ sc, pf.T @ sf, atol=TOL * scale)
    for key in ('compliance', 'cross_compliance', 'root_stress_unit', 'mesh_stiffness',
                'load_share', 'root_point', 'root_direction'):
        a, b = getattr(cb, key), getattr(fb, key)
        np.testing.assert_allclose(a, b, atol=TOL * np.abs(b).max(), err_msg=key)
    assert np.all(cb.cross_compliance[cb.s_grid >= pair_geometry(solved['gearset']).base_pitch]
                  > 0.0)
    vm_c, vm_f = cb.surface_vm_unit.astype(float), fb.surface_vm_unit.astype(float)
    np.testing.assert_allclose(vm_c, vm_f, atol=TOL * vm_f.max(), rtol=TOL)


def test_expanded_modes_solve_the_full_ring(solved):
    gearset = solved['gearset']
    mat = assembly.Elasticity.from_material(gearset.material)
    cb = solved['cyclic']
    # the wheel: the gear with kept modes (the 8 lowest of this pair are all the wheel's)
    sec, res, ring, rmap = solved['parts']['wheel']
    assert res.modes.omega2.size > 0
    k = assembly.stiffness_matrix(ring.nodes, ring.elements, mat)
    m = assembly.mass_matrix(ring.nodes, ring.elements, mat)
    free = assembly.free_dofs(ring.n_nodes, ring.node_sets['wheel_bore'])
    verts = np.unique(ring.surface_triangles)
    v0 = int(np.sum(cb.surface_vertex_gear == 0))           # the pinion's vertices come first
    for i in range(res.modes.omega2.size):
        phi = cyclic.expand_mode(res, i, rmap).ravel()
        assert np.all(phi[np.setdiff1d(np.arange(phi.size), free)] == 0.0)
        kp, mp = k @ phi, m @ phi
        np.testing.assert_allclose(phi @ mp, 1.0, rtol=1e-9)           # ring mass-normalised
        w2 = res.modes.omega2[i]
        assert np.linalg.norm((kp - w2 * mp)[free]) <= 1e-6 * np.linalg.norm(kp[free])
        # and the stored surface shapes are this expansion
        j = [n for n in range(cb.n_modes) if cb.mode_gear[n] == 1
             and abs(cb.frequencies[n] - res.modes.frequencies_hz[i]) < 1e-9
             * cb.frequencies[n]]
        if j:
            got = [np.abs(cb.surface_mode_shapes[n, v0:v0 + verts.size]
                          - phi.reshape(-1, 3)[verts]).max() for n in j]
            assert min(got) <= 1e-6 * np.abs(phi).max()


def test_precompute_cli_cyclic_file_and_cache(solved, capsys):
    cb = solved['cyclic']
    path = solved['tmp'] / 'cyclic.npz'
    gb.save_basis(path, cb)
    loaded = gb.load_basis(path, solved['gearset'].with_model(n_modes=N_MODES), preset='coarse',
                           order=2)
    assert loaded.stats()['solution'] == 'cyclic'
    np.testing.assert_array_equal(loaded.frequencies, cb.frequencies)
    args = ['--config', str(solved['config']), '--out', str(path), '--preset', 'coarse',
            '--modes', str(N_MODES), '--quiet']
    assert main(args) == 0
    assert 'up to date' in capsys.readouterr().out
    # a full-ring file of the same hash is up to date too unless --solution asks otherwise
    fpath = solved['tmp'] / 'full.npz'
    gb.save_basis(fpath, solved['full'])
    assert main(args[:3] + [str(fpath)] + args[4:]) == 0
    assert 'up to date' in capsys.readouterr().out


def test_harmonic_pruning_keeps_the_lowest_modes(solved):
    # skipping a harmonic's eigen solve is exact: re-solving every harmonic in full gives the
    # same kept modes
    gearset = solved['gearset']
    mat = assembly.Elasticity.from_material(gearset.material)
    sec, res, ring, rmap = solved['parts']['wheel']
    assert len(res.skipped_harmonics) > 0
    every = cyclic.solve_gear_cyclic(sec, mat, N_MODES, ops=res.operators, prune=False)
    assert every.skipped_harmonics == ()
    n = res.modes.omega2.size
    np.testing.assert_allclose(res.modes.omega2, every.modes.omega2[:n], rtol=1e-9)
    stats = json.loads(solved['cyclic'].mesh_stats)
    assert stats['sectors']['wheel']['harmonics'] == sec.teeth // 2 + 1


def test_calculix_cyclic_symmetry_of_the_same_sector(solved):
    # CalculiX's own cyclic-symmetry modal analysis (*CYCLIC SYMMETRY MODEL, *SELECT CYCLIC
    # SYMMETRY MODES) of the same sector mesh, every nodal diameter 0 .. z/2
    import shutil
    import subprocess
    if shutil.which('ccx') is None:
        pytest.skip('CalculiX (ccx) not installed: apt-get install calculix-ccx')
    gearset = solved['gearset']
    sec, res, ring, rmap = solved['parts']['wheel']      # the gear with kept modes
    n = res.modes.omega2.size
    assert n > 0
    work = solved['tmp'] / 'ccx'
    work.mkdir()
    cyclic.write_ccx_cyclic_inp(sec, work / 'sector.inp', gearset.material,
                                cyclic.ccx_modes_needed(res.modes.nodal_diameter))
    run = subprocess.run(['ccx', '-i', 'sector'], cwd=work, capture_output=True, text=True,
                         env={'OMP_NUM_THREADS': '1', 'PATH': '/usr/bin:/bin'}, timeout=600)
    assert run.returncode == 0, run.stdout[-2000:]
    per_k = cyclic.read_ccx_cyclic_frequencies(work / 'sector.dat')
    assert sorted(per_k) == list(range(sec.teeth // 2 + 1))
    f_ccx, k_ccx = cyclic.ring_frequencies(per_k, sec.teeth, n)
    # 0.01 %: CalculiX's C3D10 matrices differ from gear_twin's at ~1e-5 (as on the full ring)
    np.testing.assert_allclose(res.modes.frequencies_hz, f_ccx, rtol=TOL)
    np.testing.assert_array_equal(res.modes.nodal_diameter, k_ccx)


def test_cyclic_basis_carries_what_the_viewer_reads(solved):
    cb, fb = solved['cyclic'], solved['full']
    mc, mf = cb.stats()['mesh_metadata'], fb.stats()['mesh_metadata']
    for key in ('reference_contact_s', 'centre_distance', 'module'):
        assert mc[key] == pytest.approx(mf[key], rel=1e-12), key
    assert set(mc['form_radius']) == {'pinion', 'wheel'}


def test_skipped_harmonics_have_no_mode_below_the_cut(solved):
    # Sylvester's law of inertia as the independent check of the pruning: the number of
    # negative pivots of the LDL^H factorisation of K_k - cut M_k is the number of eigenvalues
    # of harmonic k below the cut (the highest kept frequency of the gear; for a gear that keeps
    # none, solved after the other one, the pair's highest kept frequency)
    from gear_twin.fe import eigen
    if not eigen.pardiso_available():
        pytest.skip('MKL PARDISO (the indefinite Hermitian factorisation) not available')
    pair_cut = float((2.0 * np.pi * solved['cyclic'].frequencies[-1]) ** 2)
    for name in ('pinion', 'wheel'):
        sec, res, ring, rmap = solved['parts'][name]
        hm = cyclic.HarmonicMatrices(res.operators)
        top = float(res.modes.omega2[-1]) if res.modes.omega2.size else pair_cut
        cut = top * (1.0 + 1e-6)
        for k in res.operators.harmonics():
            shifted = (hm.stiffness(k) - cut * hm.mass(k)).tocsr()
            fac = eigen.factorise(shifted, 'pardiso', positive_definite=False)
            _, negative = fac.inertia()
            fac.free()
            kept = int(np.sum(res.modes.nodal_diameter == k))
            distinct = kept if res.operators.is_real(k) else kept // 2
            # skipped harmonics keep no mode: they must have none below the cut
            assert negative == distinct, (name, k, negative, distinct)
        assert len(res.skipped_harmonics) > 0 or name == 'pinion'


@pytest.fixture(scope='module')
def viewer_set(tmp_path_factory):
    """Solve the viewer tests' 19/33 pair (b = 10 mm), 4-node tetrahedra: cyclic, its rings."""
    tmp = tmp_path_factory.mktemp('cyclic_viewer_set')
    text = CONFIG.read_text()
    for old, new in (('  teeth: 38', '  teeth: 19'), ('  teeth: 65', '  teeth: 33'),
                     ('face_width: 0.020 ', 'face_width: 0.010 ')):
        assert old in text, old
        text = text.replace(old, new)
    cfg = tmp / 'gearset.yaml'
    cfg.write_text(text)
    gearset = load_gearset(cfg)
    cb, _, parts = build_cyclic_basis(gearset, 'coarse', 1, 4, keep=True)
    pair, _ = pair_ring_mesh({name: parts[name][2] for name in parts})
    fb, _ = build_basis(gearset, 'coarse', 1, 4, mesh=pair, quiet=True)
    return cb, fb


def test_stress_unit_fields_of_both_gears_equal_the_full_ring_node_for_node(viewer_set):
    # the case where the wheel's hottest vertex of the cyclic basis lies on the coast fillet
    # (test_viewer): the full ring of the same sectors has the same field at every surface
    # vertex of both gears and every contact position, so the expansion (angles, tooth index,
    # rotation sense of the wheel, shared cut-face vertices) is not the cause
    cb, fb = viewer_set
    np.testing.assert_array_equal(cb.surface_vertex_gear, fb.surface_vertex_gear)
    np.testing.assert_allclose(cb.surface_vertices, fb.surface_vertices, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(cb.surface_triangles, fb.surface_triangles)
    for g in (0, 1):
        own = cb.surface_vertex_gear == g
        vc = cb.surface_vm_unit[:, g][:, own].astype(float)
        vf = fb.surface_vm_unit[:, g][:, own].astype(float)
        assert vf.max() > 0.0
        np.testing.assert_allclose(vc, vf, rtol=TOL, atol=TOL * vf.max(), err_msg=str(g))
        assert np.all(cb.surface_vm_unit[:, 1 - g][:, own] == 0.0)   # the other gear's load
        np.testing.assert_array_equal(np.argmax(vc, axis=1), np.argmax(vf, axis=1))
    np.testing.assert_allclose(cb.frequencies, fb.frequencies, rtol=TOL)


def test_harmonic_matrices_upper_triangle_in_the_analysed_order(solved):
    # HarmonicMatrices.upper (what the refactorisations of the harmonics read) = scipy's triu
    # of the harmonic's matrix, entry by entry in the same CSR order, and K_k is Hermitian
    import scipy.sparse as sp
    sec, res, ring, rmap = solved['parts']['wheel']
    hm = cyclic.HarmonicMatrices(res.operators)
    for k in (0, 1, sec.teeth // 2):
        a = hm.stiffness(k)
        up = sp.triu(a, format='csr')
        up.sort_indices()
        np.testing.assert_array_equal(hm.upper(a), up.data)
        assert abs(a - a.conj().T).max() <= 1e-12 * abs(a).max()


def test_two_mkl_threads_give_the_same_modes_and_static_loads(solved):
    # threads only changes who does the factorisations: same kept modes, same static
    # harmonics, to round-off (PARDISO's parallel elimination sums in another order)
    from gear_twin.fe import eigen
    if not eigen.pardiso_available():
        pytest.skip('MKL PARDISO not available: threads apply to PARDISO only')
    gearset = solved['gearset']
    mat = assembly.Elasticity.from_material(gearset.material)
    sec, res, ring, rmap = solved['parts']['wheel']
    f = gb_unit_loads(sec)
    one = cyclic.solve_gear_cyclic(sec, mat, N_MODES, unit_loads=f, ops=res.operators,
                                   threads=1)
    two = cyclic.solve_gear_cyclic(sec, mat, N_MODES, unit_loads=f, ops=res.operators,
                                   threads=2)
    assert one.modes.omega2.size == two.modes.omega2.size > 0
    np.testing.assert_allclose(two.modes.omega2, one.modes.omega2, rtol=1e-10)
    scale = np.max(np.abs(one.static_harmonics))
    assert np.max(np.abs(two.static_harmonics - one.static_harmonics)) <= 1e-9 * scale


def gb_unit_loads(sec):
    """Unit-load vectors of the sector's own gear on its reference tooth."""
    from gear_twin.fe import static
    return static.unit_load_vectors(sec.mesh)[:, sec.gear_index, :]


def test_idle_threads_follow_the_load_average():
    from gear_twin.fe import eigen
    # one job of the load may be this process; a core is used when at least half of it is idle
    assert [eigen.idle_threads(load, 2) for load in (0.0, 0.7, 1.5, 1.6, 2.0, 4.0)] == \
        [2, 2, 2, 1, 1, 1]
    assert [eigen.idle_threads(load, 8) for load in (0.0, 3.0, 9.0)] == [8, 6, 1]
    assert eigen.idle_threads(0.0, 1) == 1
    assert 1 <= eigen.idle_threads() <= (os.cpu_count() or 1)
    assert eigen.resolve_threads(3) == 3
    for bad in (0, -1, 1.5, 'two', True):
        with pytest.raises(ValueError, match='threads'):
            eigen.resolve_threads(bad)
