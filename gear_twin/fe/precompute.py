"""
``gear_twin_precompute``: build the FE modal basis of a gear set and store it as one ``.npz``.

Mesh (gmsh) -> assemble K, M (tet4/tet10) -> fix the bores -> factorise K once -> shift-invert
eigen solve -> static unit loads on both reference teeth (same factorisation) -> mesh stiffness,
root and surface stresses -> basis file. The file is keyed by ``basis.fe_hash``: if --out exists
with the same hash, nothing is recomputed.

Example::

    gear_twin_precompute --config config/paper_gearset.yaml --out paper_basis.npz
"""

import json
import math
import platform
import sys
import time

from gear_twin.fe import assembly, eigen, static
from gear_twin.fe.basis import fe_hash, FORMAT_VERSION, ModalBasis
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.params import config_hash
import numpy as np

PAPER_HZ = (1631.48, 1650.80, 1755.15, 1849.75)
_SOLUTION = {'cyclic': 'cyclic', 'full': 'full_ring'}
STAGES = ('mesh', 'assemble', 'factorise', 'eigen solve', 'static loads', 'stresses', 'save')


def _versions():
    """Software versions that produced a basis (JSON-able)."""
    import scipy
    out = {'python': platform.python_version(), 'numpy': np.__version__,
           'scipy': scipy.__version__, 'platform': platform.platform()}
    for mod in ('gmsh', 'pypardiso', 'gear_twin'):
        try:
            out[mod] = __import__(mod).__version__
        except (ImportError, AttributeError):
            out[mod] = None
    return out


def _mode_gear(mesh, shapes, m, free):
    """Body (0/1) holding most of each mode's kinetic energy (N,) int8; shapes on free dofs."""
    node_body = np.zeros(mesh.n_nodes, dtype=np.int8)
    node_body[mesh.elements[mesh.body == 1].ravel()] = 1
    dof_body = np.repeat(node_body, 3)[free]
    energy = shapes * (m @ shapes)
    wheel = energy[dof_body == 1].sum(axis=0)
    return (wheel > 0.5 * energy.sum(axis=0)).astype(np.int8)


class _Progress:
    """A tqdm bar over the precompute stages (silent when quiet)."""

    def __init__(self, quiet):
        self.bar = None
        if not quiet:
            from tqdm import tqdm
            self.bar = tqdm(total=len(STAGES), unit='stage', file=sys.stderr,
                            bar_format='{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}]')
        self.times = {}
        self._stage = None
        self._t = None

    def start(self, stage):
        """Close the running stage and open the next one."""
        now = time.perf_counter()
        if self._stage is not None:
            self.times[self._stage] = round(now - self._t, 3)
            if self.bar:
                self.bar.update(1)
        self._stage, self._t = stage, now
        if self.bar and stage:
            self.bar.set_description(stage)

    def close(self):
        """Finish the last stage."""
        self.start(None)
        if self.bar:
            self.bar.close()


def build_basis(gearset, preset='medium', order=2, n_modes=None, solver='pardiso', n_contact=21,
                quiet=True, config_path='<yaml>', keep_mesh=False, method='arpack', mesh=None):
    """
    Run the whole FE precompute; return (ModalBasis, report dict[, mesh]).

    The report holds timings per stage, mesh counts, eq. 12 residuals and the dof count.
    method: eigen solver, 'arpack' (scipy eigsh) or 'block' (block Lanczos), see fe.eigen.
    mesh: a ready pair GearMesh to solve instead of meshing (e.g. ``fe.sector.pair_ring_mesh``,
    the full ring with the cyclic model's discretisation). This is the full-ring path
    (``mesh_stats['solution'] = 'full_ring'``); ``cyclic_precompute.build_cyclic_basis`` is the
    cyclic one.
    """
    from gear_twin.fe.mesh import mesh_gear_pair

    n_modes = int(gearset.model.n_modes if n_modes is None else n_modes)
    if n_modes < 1:
        raise ValueError(f'n_modes = {n_modes}: must be >= 1')
    t_all = time.perf_counter()
    prog = _Progress(quiet)
    geom = pair_geometry(gearset)
    try:
        prog.start('mesh')
        if mesh is None:
            mesh = mesh_gear_pair(gearset, preset=preset, order=order, n_contact=n_contact)
        prog.start('assemble')
        mat = assembly.Elasticity.from_material(gearset.material)
        k_full = assembly.stiffness_matrix(mesh.nodes, mesh.elements, mat)
        m_full = assembly.mass_matrix(mesh.nodes, mesh.elements, mat)
        fixed = np.union1d(mesh.node_sets['pinion_bore'], mesh.node_sets['wheel_bore'])
        free = assembly.free_dofs(mesh.n_nodes, fixed)
        k = assembly.reduce_matrix(k_full, free)
        m = assembly.reduce_matrix(m_full, free)
        total_mass = float(m_full.sum() / 3.0)
        vols = assembly.element_volumes(mesh.nodes, mesh.elements)
        body_volume = [float(np.sum(vols[mesh.body == g])) for g in (0, 1)]
        del k_full, m_full                       # peak memory: the factorisation comes next
        prog.start('factorise')
        fac = eigen.factorise(k, solver, positive_definite=True)
        prog.start('eigen solve')
        res = eigen.modes(k, m, n_modes, solver=solver, shift=0.0, factor=fac, method=method)
        prog.start('static loads')
        shapes = np.zeros((3 * mesh.n_nodes, n_modes))
        shapes[free] = res.shapes
        tri = mesh.surface_triangles
        verts, tri_local = np.unique(tri, return_inverse=True)
        node_body = np.zeros(mesh.n_nodes, dtype=np.int8)
        node_body[mesh.elements[mesh.body == 1].ravel()] = 1
        unit = static.unit_load_analysis(mesh, gearset, geom, mat, fac.solve, free, verts)
        fac.free()
        prog.start('stresses')
        f_unit = static.unit_load_vectors(mesh)                        # (3n, 2, S)
        participation = np.einsum('dn,dgs->nsg', shapes, f_unit)
        curve, contact_load = static.rated_mesh_stiffness_curve(
            gearset, geom, unit.s_grid, unit.compliance, unit.cross)
        root_modes = static.modal_root_stress(mesh, mat, shapes, unit.root_node,
                                              unit.root_direction)
        surf_shapes = shapes.reshape(mesh.n_nodes, 3, n_modes)[verts].transpose(2, 0, 1)
        prog.start('save')
        stats = {
            'solution': 'full_ring', 'preset': preset, 'order': int(order),
            'config': str(config_path),
            'nodes': mesh.n_nodes, 'elements': mesh.n_elements,
            'elements_pinion': int(np.sum(mesh.body == 0)),
            'elements_wheel': int(np.sum(mesh.body == 1)),
            'dofs': int(3 * mesh.n_nodes), 'free_dofs': int(free.size),
            'fixed_nodes': int(fixed.size), 'surface_vertices': int(verts.size),
            'surface_triangles': int(tri.shape[0]), 'n_modes': n_modes,
            'n_contact': int(mesh.s_grid.size), 'solver': res.solver, 'eigen_method': method,
            'residual_mass': res.residual_mass, 'residual_stiffness': res.residual_stiffness,
            'residual_equation': res.residual_equation, 'mesh_stiffness_load': contact_load,
            'mesh_stiffness_mean': curve.mean, 'volume': float(np.sum(vols)),
            'mass': total_mass, 'volume_pinion': body_volume[0], 'volume_wheel': body_volume[1],
            'mass_pinion': gearset.material.density * body_volume[0],
            'mass_wheel': gearset.material.density * body_volume[1],
            'density': gearset.material.density, 'mesh_metadata': mesh.metadata,
        }
        basis = ModalBasis(
            frequencies=res.frequencies_hz, modal_damping=np.full(
                n_modes, gearset.damping.modal_damping_ratio),
            mode_gear=_mode_gear(mesh, res.shapes, m, free), s_grid=unit.s_grid,
            participation=participation, compliance=unit.compliance,
            cross_compliance=np.nan_to_num(unit.cross, nan=0.0),
            phase_grid=curve.phase, mesh_stiffness=curve.stiffness, load_share=curve.load_share,
            root_stress_unit=unit.root_stress_unit, root_point=unit.root_point,
            root_direction=unit.root_direction, root_stress_modes=root_modes,
            surface_vertices=mesh.nodes[verts], surface_triangles=tri_local.reshape(-1, 3)
            .astype(np.int32), surface_vertex_gear=node_body[verts],
            surface_mode_shapes=surf_shapes.astype(np.float32),
            surface_vm_unit=unit.surface_vm_unit, format_version=FORMAT_VERSION,
            config_hash=fe_hash(gearset, preset, order, n_modes, mesh.s_grid.size),
            gearset_hash=config_hash(gearset), software=json.dumps(_versions()),
            design_load=contact_load,
            mesh_stats='')
    finally:
        prog.close()
    stats['seconds'] = dict(prog.times, total=round(time.perf_counter() - t_all, 3))
    basis = _with_stats(basis, stats)
    report = dict(stats, seconds_factorise=res.seconds_factorise,
                  seconds_eigsh=res.seconds_solve)
    if keep_mesh:
        return basis, report, mesh
    return basis, report


def _with_stats(basis, stats):
    from dataclasses import replace
    return replace(basis, mesh_stats=json.dumps(stats, default=float))


def is_paper_gearset(gearset):
    """Return True for the paper's gear pair: z = 38 / 65, m = 3 mm, 20 deg, no shift."""
    p, w = gearset.pinion, gearset.wheel
    return ((p.teeth, w.teeth) == (38, 65) and math.isclose(p.module, 0.003, rel_tol=1e-9)
            and math.isclose(p.pressure_angle, math.radians(20.0), rel_tol=1e-9)
            and p.profile_shift == 0.0 and w.profile_shift == 0.0)


def mode_table(frequencies, paper=True):
    """
    Return the text table of mode frequencies (Hz); with paper, beside the paper's first four.

    The paper's column belongs to the paper's gear pair only (``is_paper_gearset``).
    """
    if not paper:
        return '\n'.join([' mode   f (Hz)'] + [f'{i + 1:5d} {f:10.2f}'
                                               for i, f in enumerate(frequencies)])
    lines = [' mode   f (Hz)     paper (Hz)   diff (%)   gear']
    for i, f in enumerate(frequencies):
        if i < len(PAPER_HZ):
            p = PAPER_HZ[i]
            lines.append(f'{i + 1:5d} {f:10.2f} {p:12.2f} {100.0 * (f - p) / p:+10.2f}')
        else:
            lines.append(f'{i + 1:5d} {f:10.2f}')
    return '\n'.join(lines)


def _table_with_gear(basis, paper=True):
    rows = mode_table(basis.frequencies, paper).split('\n')
    names = ('pinion', 'wheel')
    out = [rows[0] if paper else rows[0].ljust(44) + ' gear']
    for i, row in enumerate(rows[1:]):
        pad = row.ljust(44)
        out.append(f'{pad} {names[int(basis.mode_gear[i])]}')
    return '\n'.join(out)


def model_summary(stats):
    """Return the 'model: mass ... volume ...' line of a basis's mesh statistics (or '')."""
    if 'mass_pinion' not in stats:
        if 'mass' not in stats:
            return ''
        return (f'model: mass {stats["mass"]:.5g} kg, volume '
                f'{stats.get("volume", float("nan")) * 1e6:.5g} cm^3 (both gears)')
    return (f'model: mass pinion {stats["mass_pinion"]:.5g} kg, wheel '
            f'{stats["mass_wheel"]:.5g} kg (total {stats["mass"]:.5g} kg); volume pinion '
            f'{stats["volume_pinion"] * 1e6:.5g} cm^3, wheel {stats["volume_wheel"] * 1e6:.5g}'
            f' cm^3 (density {stats["density"]:g} kg/m^3)')


def export_model(mesh, material, directory, n_modes, stem='gear_pair'):
    """
    Write mesh as CalculiX/Abaqus .inp (*FREQUENCY), NASTRAN .bdf (SOL 103) and gmsh .msh.

    Bores fixed as in the basis. Returns the three paths.
    """
    from pathlib import Path

    from gear_twin.fe import export
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    return (export.write_inp(mesh, d / f'{stem}.inp', material, n_modes=n_modes),
            export.write_nastran(mesh, d / f'{stem}.bdf', material, n_modes=n_modes),
            export.write_msh(mesh, d / f'{stem}.msh'))
