"""
The modal basis of a gear set from cyclic-symmetry FE: one tooth sector per gear.

``build_cyclic_basis`` gives the same ``ModalBasis`` (same file format, same ``fe_hash``) as the
full-ring ``precompute.build_basis``, with ``mesh_stats['solution'] = 'cyclic'`` (the full-ring
path writes ``'full_ring'``) and, per mode, ``mesh_stats['nodal_diameter']`` and
``mesh_stats['wave']`` ('single' for k = 0 and k = z/2, 'cos' / 'sin' for the two standing
waves of a degenerate pair). Per gear (``gear_twin.fe.sector``, ``gear_twin.fe.cyclic``): mesh
the periodic sector, assemble it, solve every harmonic k = 0 .. floor(z/2) (modes and the static
unit loads on the reference tooth from one factorisation each), keep the lowest N modes of the
pair, and expand:

- participation, root stress per modal coordinate, compliance, cross compliance (the tooth
  behind lies in the neighbouring ring copy: the sum over harmonics gives it) and the root
  stress per unit load on the reference tooth (ring copy 0);
- the surface of the full ring (``surface_vertices`` ...), the surface mode shapes and the von
  Mises field per unit load on it, expanded from the sector (the volume mode shapes are not
  stored; ``cyclic.expand_mode`` gives them on demand).

The mesh differs from the full-pair mesh of ``mesh.mesh_gear_pair`` in one way: every tooth has
the element size of the teeth in mesh (the sector tooth is the reference tooth).
"""

import json
import time

from gear_twin.fe import assembly, cyclic, eigen, static
from gear_twin.fe.basis import fe_hash, FORMAT_VERSION, ModalBasis
from gear_twin.fe.sector import mesh_gear_sector, ring_mesh
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.params import config_hash
import numpy as np

GEARS = ('pinion', 'wheel')
SOLVE_ORDER = ('wheel', 'pinion')


def cyclic_blank_problem(gearset):
    """
    Return why a gear of gearset is not one tooth sector repeated z times, or None if both are.

    Every blank the meshes build today is (plain, or an axisymmetric web recess on both faces);
    an axially offset web or a hub wider or narrower than the face width is meshed by the full
    ring only (the sector's web cut is symmetric). The precompute then falls back to the full
    ring.
    """
    for name in GEARS:
        web = getattr(gearset, name).web
        if web is None:
            continue
        if getattr(web, 'offset', 0.0) != 0.0:
            return f'{name}.web.offset = {web.offset} m (the sector mesh needs a centred web)'
        hub = getattr(web, 'hub_width', None)
        if hub is not None and abs(hub - getattr(gearset, name).face_width) > 1e-12:
            return f'{name}.web.hub_width = {hub} m (the sector mesh needs the face width)'
    return None


def build_cyclic_basis(gearset, preset='medium', order=2, n_modes=None, solver='auto',
                       n_contact=21, config_path='<yaml>', method='arpack', keep=False,
                       threads='auto'):
    """
    Cyclic-symmetry FE precompute of both gears; return (ModalBasis, report[, parts]).

    solver: 'auto' or 'pardiso' (MKL PARDISO, complex Hermitian), 'scipy' (SuperLU, the
    fallback without MKL). threads: MKL threads of the harmonics' factorisations and solves,
    'auto' (eigen.idle_threads: 2 on an idle 2-core machine, 1 when the other core is busy) or
    an integer >= 1; the results are the same to round-off. keep=True also returns {gear:
    (SectorMesh, GearCyclicResult, ring GearMesh, RingMap)} for expansion (mode-shape views,
    tests).
    """
    from gear_twin.fe.precompute import _versions

    n_modes = int(gearset.model.n_modes if n_modes is None else n_modes)
    if n_modes < 1:
        raise ValueError(f'n_modes = {n_modes}: must be >= 1')
    threads = eigen.resolve_threads(threads)
    t_all = time.perf_counter()
    geom = pair_geometry(gearset)
    mat = assembly.Elasticity.from_material(gearset.material)
    times = {}
    parts = {}
    threshold = np.inf
    # the wheel first (the larger gear: the lower modes), so its n-th lowest cuts the pinion's
    # harmonics sooner than the other way round (exact: a pinion mode above the wheel's n-th
    # cannot be among the pair's n lowest)
    for name in SOLVE_ORDER:
        g = GEARS.index(name)
        t0 = time.perf_counter()
        sec = mesh_gear_sector(gearset, name, preset=preset, order=order, n_contact=n_contact)
        t1 = time.perf_counter()
        f = static.unit_load_vectors(sec.mesh)[:, g, :]
        res = cyclic.solve_gear_cyclic(sec, mat, n_modes, unit_loads=f, solver=solver,
                                       method=method, threshold=threshold, threads=threads)
        t2 = time.perf_counter()
        parts[name] = [sec, res, f]
        times[f'{name}_mesh'] = round(t1 - t0, 3)
        times[f'{name}_solve'] = round(t2 - t1, 3)
        times[f'{name}_stages'] = res.seconds
        if res.modes.omega2.size >= n_modes:
            threshold = min(threshold, float(res.modes.omega2[n_modes - 1]))
    # the lowest n_modes of the pair
    rows = [(float(w2), g, i) for g, name in enumerate(GEARS)
            for i, w2 in enumerate(parts[name][1].modes.omega2)]
    rows.sort()
    rows = rows[:n_modes]
    if len(rows) < n_modes:
        raise RuntimeError(f'cyclic solve: {len(rows)} modes found, {n_modes} wanted')
    t3 = time.perf_counter()
    s_count = parts['pinion'][0].mesh.s_grid.size
    participation = np.zeros((n_modes, s_count, 2))
    root_modes = np.zeros((n_modes, 2))
    compliance = np.zeros((s_count, 2))
    cross = np.zeros((s_count, 2))
    root_unit = np.zeros((s_count, 2))
    root_point = np.zeros((2, 3))
    root_dir = np.zeros((2, 3))
    units = {}
    for g, name in enumerate(GEARS):
        sec, res, f = parts[name]
        u = cyclic.sector_unit_analysis(res, gearset, geom, mat)
        units[name] = u
        compliance[:, g], cross[:, g] = u['compliance'], u['cross']
        root_unit[:, g] = u['root_stress_unit']
        root_point[g], root_dir[g] = u['root_point'], u['root_direction']
    freq = np.zeros(n_modes)
    gear_of = np.zeros(n_modes, dtype=np.int8)
    nd = []
    wave = []
    for i, (w2, g, j) in enumerate(rows):
        name = GEARS[g]
        sec, res, f = parts[name]
        shape0 = res.modes.sector_shapes[j].real                  # ring copy 0 = sector frame
        participation[i, :, g] = shape0 @ f
        sig = assembly.nodal_stress(sec.mesh.nodes, sec.mesh.elements, mat, shape0,
                                    [units[name]['root_node']])[0]
        root_modes[i, g] = static._project(sig, root_dir[g])
        freq[i] = res.modes.frequencies_hz[j]
        gear_of[i] = g
        nd.append(int(res.modes.nodal_diameter[j]))
        wave.append(cyclic.WAVES[int(res.modes.wave[j])])
    # surface of the full rings
    verts_xyz, tri_all, vgear, shapes_all, vm_all = [], [], [], [], []
    offset = 0
    for g, name in enumerate(GEARS):
        sec, res, f = parts[name]
        ring, rmap = ring_mesh(sec)
        parts[name].extend([ring, rmap])
        verts, shapes, vm = cyclic.ring_surface_fields(res, ring, rmap, mat)
        local = np.searchsorted(verts, ring.surface_triangles)
        verts_xyz.append(ring.nodes[verts])
        tri_all.append(local + offset)
        vgear.append(np.full(verts.size, g, dtype=np.int8))
        sh = np.zeros((n_modes, verts.size, 3))
        for i, (_, gg, j) in enumerate(rows):
            if gg == g:
                sh[i] = shapes[j]
        shapes_all.append(sh)
        vmg = np.zeros((s_count, 2, verts.size))
        vmg[:, g, :] = vm
        vm_all.append(vmg)
        offset += verts.size
    t4 = time.perf_counter()
    curve, contact_load = static.rated_mesh_stiffness_curve(
        gearset, geom, parts['pinion'][0].mesh.s_grid, compliance, cross)
    sectors = {}
    ring_nodes = ring_elements = 0
    mass = volume = 0.0
    per_gear = {'density': gearset.material.density}
    for g, name in enumerate(GEARS):
        sec, res, f, ring, rmap = parts[name]
        z = sec.teeth
        vol = float(np.sum(assembly.element_volumes(sec.mesh.nodes, sec.mesh.elements)))
        sectors[name] = {
            'teeth': z, 'nodes': sec.mesh.n_nodes, 'elements': sec.mesh.n_elements,
            'face_nodes': int(sec.left.size), 'independent_dofs': res.operators.n_independent,
            'largest_system': res.factor_dofs, 'harmonics': z // 2 + 1,
            'skipped_eigen_harmonics': list(res.skipped_harmonics), 'solver': res.solver,
            'residual_mass': res.residual_mass, 'residual_stiffness': res.residual_stiffness,
            'residual_equation': res.residual_equation,
            'ring_nodes': ring.n_nodes, 'ring_elements': ring.n_elements,
            'mesh_metadata': sec.mesh.metadata}
        ring_nodes += ring.n_nodes
        ring_elements += ring.n_elements
        mass += z * res.operators.mass
        volume += z * vol
        per_gear[f'mass_{name}'] = gearset.material.density * (z * vol)
        per_gear[f'volume_{name}'] = z * vol
    verts_xyz = np.concatenate(verts_xyz)
    times['post'] = round(t4 - t3, 3)
    stats = {
        'solution': 'cyclic', 'preset': preset, 'order': int(order), 'config': str(config_path),
        'nodes': ring_nodes, 'elements': ring_elements,
        'elements_pinion': sectors['pinion']['ring_elements'],
        'elements_wheel': sectors['wheel']['ring_elements'],
        'dofs': 3 * ring_nodes, 'surface_vertices': int(verts_xyz.shape[0]),
        'surface_triangles': int(sum(t.shape[0] for t in tri_all)), 'n_modes': n_modes,
        'n_contact': int(s_count), 'solver': sectors['pinion']['solver'], 'threads': threads,
        'eigen_method': method,
        'residual_mass': max(sectors[n]['residual_mass'] for n in GEARS),
        'residual_stiffness': max(sectors[n]['residual_stiffness'] for n in GEARS),
        'residual_equation': max(sectors[n]['residual_equation'] for n in GEARS),
        'mesh_stiffness_load': contact_load,
        'mesh_stiffness_mean': curve.mean, 'volume': volume,
        'mass': mass, **per_gear, 'nodal_diameter': nd, 'wave': wave, 'sectors': sectors,
        # what the viewer reads (placement of the pair, reference contact), as the full path
        'mesh_metadata': dict(parts['pinion'][0].mesh.metadata, kind='gear_sectors',
                              gears=list(GEARS), form_radius={
                                  n: parts[n][0].mesh.metadata['form_radius'][n]
                                  for n in GEARS}),
    }
    stats['seconds'] = dict(times, total=round(time.perf_counter() - t_all, 3))
    basis = ModalBasis(
        frequencies=freq, modal_damping=np.full(n_modes, gearset.damping.modal_damping_ratio),
        mode_gear=gear_of, s_grid=parts['pinion'][0].mesh.s_grid.copy(),
        participation=participation, compliance=compliance,
        cross_compliance=np.nan_to_num(cross, nan=0.0), phase_grid=curve.phase,
        mesh_stiffness=curve.stiffness, load_share=curve.load_share,
        root_stress_unit=root_unit, root_point=root_point, root_direction=root_dir,
        root_stress_modes=root_modes, surface_vertices=verts_xyz,
        surface_triangles=np.concatenate(tri_all).astype(np.int32),
        surface_vertex_gear=np.concatenate(vgear),
        surface_mode_shapes=np.concatenate(shapes_all, axis=1).astype(np.float32),
        surface_vm_unit=np.concatenate(vm_all, axis=2).astype(np.float32),
        format_version=FORMAT_VERSION,
        config_hash=fe_hash(gearset, preset, order, n_modes, s_count),
        gearset_hash=config_hash(gearset), software=json.dumps(_versions()),
        design_load=contact_load,
        mesh_stats=json.dumps(stats, default=float))
    report = dict(stats)
    if keep:
        return basis, report, {n: tuple(parts[n][:2]) + tuple(parts[n][3:]) for n in GEARS}
    return basis, report
