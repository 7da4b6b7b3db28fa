"""
Benchmark: one full-ring static solve per gear, the alternative route to the cyclic statics (#18).

Issue #18 asks whether the sector route (the static unit loads on the reference tooth as a sum
over all harmonics, one complex factorisation of the sector each: what bench/modal.py times) is
faster than a full-ring static solve. This bench times the full-ring route on the cheapest ring
there is: the sector meshed with the paper preset's tooth size on its tooth (``--fine`` modules
at the reference tooth, default the tooth size, so no tooth is finer than in the rest of the
ring), rebuilt into the full ring (``sector.ring_mesh``), assembled, bores fixed, one real
PARDISO factorisation and the 21 unit loads of the reference tooth solved. A ring that is fine
at the reference tooth only costs more.

Last line: ``ring_static: gear=<g> dofs=<n> threads=<t> assemble_s=<a> factor_s=<f>
solve_s=<s>`` (process wall seconds of each stage; state the load beside them).
"""

import argparse
import time

from gear_twin.fe import assembly, eigen, static
from gear_twin.fe import mesh as fm
from gear_twin.fe.sector import mesh_gear_sector, ring_mesh
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import config_path


def main(argv=None):
    """Time one gear's full-ring static solve; print the stages and the last line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--config', default=str(config_path('paper_gearset.yaml')))
    ap.add_argument('--gear', default='pinion', choices=fm.GEARS)
    ap.add_argument('--fine', type=float, default=None,
                    help='element size at the reference tooth (modules); default the paper'
                         ' preset tooth size (the cheapest ring)')
    ap.add_argument('--threads', type=int, default=1, help='MKL threads (default 1)')
    args = ap.parse_args(argv)
    gearset = load_gearset(args.config)
    paper = fm.PRESETS['paper']
    sizes = fm.MeshSize(tooth=paper.tooth, body=paper.body,
                        fine=paper.tooth if args.fine is None else args.fine)
    mat = assembly.Elasticity.from_material(gearset.material)
    if not eigen.pardiso_available():
        raise SystemExit('ring_static: MKL PARDISO not available (pip install pypardiso)')
    sec = mesh_gear_sector(gearset, args.gear, sizes=sizes, order=2)
    t0 = time.perf_counter()
    ring, _ = ring_mesh(sec)
    k = assembly.stiffness_matrix(ring.nodes, ring.elements, mat)
    free = assembly.free_dofs(ring.n_nodes, ring.node_sets[f'{args.gear}_bore'])
    kf = assembly.reduce_matrix(k, free)
    f = static.unit_load_vectors(ring)[:, fm.GEARS.index(args.gear), :][free]
    t1 = time.perf_counter()
    with eigen.mkl_threads(args.threads):
        fac = eigen.factorise(kf)
        t2 = time.perf_counter()
        u = fac.solve(f)
        t3 = time.perf_counter()
        fac.free()
    print(f'{args.gear} ring of {sec.teeth} sectors of {sec.mesh.n_nodes} nodes (tooth'
          f' {sizes.tooth}, reference tooth {sizes.fine}, body {sizes.body} modules):'
          f' {kf.shape[0]} free dofs, {f.shape[1]} unit loads, max |u| {abs(u).max():.3e} m/N')
    print(f'ring_static: gear={args.gear} dofs={kf.shape[0]} threads={args.threads}'
          f' assemble_s={t1 - t0:.2f} factor_s={t2 - t1:.2f} solve_s={t3 - t2:.2f}')


if __name__ == '__main__':
    main()
