"""gear_twin_precompute: build (or load from the cache) the modal basis of a gear set."""

import argparse
import json
import sys

from gear_twin.fe import eigen
from gear_twin.fe.basis import BasisError, fe_hash, load_basis, save_basis
from gear_twin.fe.precompute import (_SOLUTION, _table_with_gear, build_basis, export_model,
                                     is_paper_gearset, model_summary)
from gear_twin.model.params import ConfigError, load_gearset


def main(argv=None):
    """Entry point of gear_twin_precompute; returns the process exit code."""
    ap = argparse.ArgumentParser(
        prog='gear_twin_precompute',
        description='Build the FE modal basis (.npz) of a gear set: mesh, assembly, eigen'
                    ' solve, static unit loads, mesh stiffness, stresses.')
    ap.add_argument('--config', required=True, help='gear-set YAML file')
    ap.add_argument('--out', required=True, help='output basis file (.npz)')
    ap.add_argument('--preset', default='medium', choices=('coarse', 'medium', 'paper'),
                    help='mesh preset (default medium)')
    ap.add_argument('--order', type=int, default=2, choices=(1, 2),
                    help='element order: 2 = 10-node (default), 1 = 4-node tetrahedra')
    ap.add_argument('--modes', type=int, default=None,
                    help='number of modes (default model.n_modes of the config)')
    ap.add_argument('--solver', default=None, choices=eigen.SOLVERS,
                    help='sparse factorisation: pardiso (MKL, default; complex Hermitian for'
                         ' the cyclic harmonics) or scipy (SuperLU, the fallback without MKL)')
    ap.add_argument('--solution', default=None, choices=('cyclic', 'full'),
                    help='cyclic (default): one tooth sector per gear and harmonic index;'
                         ' full: the whole rings (the reference, and the fallback, taken'
                         ' automatically, for blanks that are not cyclically symmetric).'
                         ' Without it, a file with the same fe hash is up to date however it'
                         ' was solved')
    ap.add_argument('--threads', default='auto',
                    help='MKL threads of the cyclic harmonics: auto (default: the cores the'
                         ' load average leaves idle, at least 1) or a number >= 1')
    ap.add_argument('--export-dir', default=None,
                    help='also write the FE model as .inp, .bdf and .msh to this directory')
    ap.add_argument('--force', action='store_true', help='recompute even if --out is current')
    ap.add_argument('--quiet', action='store_true', help='no progress bar')
    args = ap.parse_args(argv)
    try:
        gearset = load_gearset(args.config)
    except ConfigError as exc:
        print(f'gear_twin_precompute: {exc}', file=sys.stderr)
        return 2
    n_modes = gearset.model.n_modes if args.modes is None else args.modes
    if n_modes < 1:
        print(f'gear_twin_precompute: --modes {n_modes}: must be >= 1', file=sys.stderr)
        return 2
    try:
        # checked here, resolved ('auto') by build_cyclic_basis when the solve starts
        threads = args.threads if args.threads == 'auto' else eigen.resolve_threads(
            int(args.threads))
    except ValueError:
        print(f'gear_twin_precompute: --threads {args.threads}: allowed auto or an'
              ' integer >= 1 (MKL threads of the cyclic harmonics)', file=sys.stderr)
        return 2
    want = fe_hash(gearset, args.preset, args.order, n_modes)
    from pathlib import Path
    out = Path(args.out)
    if out.exists() and not args.force:
        try:
            old = load_basis(out, config=args.config)
        except BasisError as exc:
            print(f'existing file is not usable, rebuilding ({exc})', file=sys.stderr)
        else:
            old_solution = old.stats().get('solution', 'full_ring')
            if old.config_hash == want and args.solution is not None and \
                    old_solution != _SOLUTION[args.solution]:
                print(f'{out}: solved as {old_solution}, --solution {args.solution} asked:'
                      ' rebuilding', file=sys.stderr)
            elif old.config_hash == want:
                print(f'{out}: up to date (fe hash {want}); nothing to do (--force rebuilds)')
                try:
                    line = model_summary(json.loads(old.mesh_stats or '{}'))
                except ValueError:
                    line = ''
                if line:
                    print(line)
                print(_table_with_gear(old, is_paper_gearset(gearset)))
                if args.export_dir:
                    from gear_twin.fe.mesh import mesh_gear_pair
                    mesh = mesh_gear_pair(gearset, preset=args.preset, order=args.order)
                    paths = export_model(mesh, gearset.material, args.export_dir, n_modes)
                    print('exported: ' + ', '.join(str(p) for p in paths))
                return 0
            print(f'{out}: fe hash {old.config_hash} != {want}, rebuilding', file=sys.stderr)
    mesh = None
    if args.solution is None:
        from gear_twin.fe.cyclic_precompute import cyclic_blank_problem
        why = cyclic_blank_problem(gearset)
        if why is not None:
            print(f'gear_twin_precompute: full-ring solve: {why}', file=sys.stderr)
        args.solution = 'full' if why else 'cyclic'
    try:
        if args.solution == 'cyclic':
            from gear_twin.fe.cyclic_precompute import build_cyclic_basis
            basis, report = build_cyclic_basis(gearset, args.preset, args.order, n_modes,
                                               args.solver or 'auto', config_path=args.config,
                                               threads=threads)
            report['free_dofs'] = sum(s['independent_dofs'] for s in report['sectors'].values())
        else:
            basis, report, mesh = build_basis(gearset, args.preset, args.order, n_modes,
                                              args.solver or 'pardiso', quiet=args.quiet,
                                              config_path=args.config, keep_mesh=True)
    except (ValueError, RuntimeError) as exc:
        print(f'gear_twin_precompute: failed: {exc}', file=sys.stderr)
        return 1
    save_basis(out, basis)
    if args.solution == 'cyclic':
        sec = report['sectors']
        print(f'{out}: cyclic, sectors of {sec["pinion"]["nodes"]} / {sec["wheel"]["nodes"]}'
              f' nodes ({report["nodes"]} in the full rings, order {args.order}),'
              f' {sec["pinion"]["harmonics"]} + {sec["wheel"]["harmonics"]} harmonics,'
              f' {n_modes} modes, {report["seconds"]["total"]:.1f} s on {report["threads"]}'
              f' MKL thread(s), fe hash'
              f' {basis.config_hash}')
    else:
        print(f'{out}: {report["nodes"]} nodes, {report["elements"]} elements (order'
              f' {args.order}), {report["free_dofs"]} free dofs, {n_modes} modes,'
              f' {report["seconds"]["total"]:.1f} s, fe hash {basis.config_hash}')
    print(f'eq. 12 residuals: max|Phi^T M Phi - I| = {report["residual_mass"]:.2e},'
          f' max|Phi^T K Phi - diag(w^2)|/w^2 = {report["residual_stiffness"]:.2e}')
    print(f'FE mesh stiffness: mean {report["mesh_stiffness_mean"]:.4g} N/m,'
          f' min {basis.mesh_stiffness.min():.4g}, max {basis.mesh_stiffness.max():.4g}')
    print(model_summary(report))
    print(_table_with_gear(basis, is_paper_gearset(gearset)))
    if args.export_dir:
        if mesh is None:
            from gear_twin.fe.mesh import mesh_gear_pair
            mesh = mesh_gear_pair(gearset, preset=args.preset, order=args.order)
        paths = export_model(mesh, gearset.material, args.export_dir, n_modes)
        print('exported: ' + ', '.join(str(p) for p in paths))
    return 0


if __name__ == '__main__':
    sys.exit(main())
