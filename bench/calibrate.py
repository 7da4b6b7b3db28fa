"""
Benchmark: FE model updating on the paper's four natural frequencies (gear_twin_calibrate).

Fits the wheel's face width and bore radius (solid blank, as the paper's Fig. 2) of
config/paper_gearset.yaml to 1631.48 / 1650.80 / 1755.15 / 1849.75 Hz on the coarse preset
(tet10) with the analytic eigenvalue-sensitivity Jacobian, one refit from a fresh mesh of the
fit, then confirms on the medium preset. No solve cache: every FE solve is counted.

Peer in the same run: the Jacobian at the start geometry by central finite differences of
re-solved frequencies on the same morphed mesh (2 P solves, step 1e-4 relative) against the
analytic one (one solve with sensitivities): seconds of each and their largest relative
difference.

Last line: calibrate: fe_solves=<n> seconds=<s> max_residual_pct=<r> modes=<k> (the fit with
its pairing, refit and confirmation; max_residual_pct of the coarse fit), then
medium_max_residual_pct, jac_analytic_seconds, jac_fd_seconds, jac_max_rel_diff.
"""

import argparse
import os
import sys
import time

from gear_twin.fe import calibrate as cal
from gear_twin.fe import sensitivity as sens
from gear_twin.fe.mesh import mesh_single_gear
from gear_twin.model.params import load_gearset
import numpy as np

PAPER = (1631.48, 1650.80, 1755.15, 1849.75)


def _jacobian_peer(gs, params, labels):
    """Analytic vs central-difference Jacobian df/dp of the paired modes at the start (Hz/m)."""
    mesh = mesh_single_gear(gs, 'wheel', 'coarse', order=2)
    n = len(labels) + 6
    t = time.perf_counter()
    r = sens.solve_morphed(mesh, gs, gs, params, n, gears=('wheel',), solver='scipy')
    t_an = time.perf_counter() - t
    idx = [[c['label'] for c in r.classes].index(lab) for lab in labels]
    jac_an = r.d_frequency[idx]
    t = time.perf_counter()
    jac_fd = np.zeros_like(jac_an)
    for j, p in enumerate(params):
        v = sens.gear_value(gs.wheel, p.name)
        h = 1e-4 * v
        f = []
        for x in (v + h, v - h):
            rr = sens.solve_morphed(mesh, gs, sens.with_values(gs, [p], [x]), [], n,
                                    gears=('wheel',), solver='scipy', derivatives=False)
            lab = [c['label'] for c in rr.classes]
            f.append(rr.frequencies[[lab.index(q) for q in labels]])
        jac_fd[:, j] = (f[0] - f[1]) / (2 * h)
    t_fd = time.perf_counter() - t
    diff = float(np.max(np.abs(jac_fd - jac_an) / np.abs(jac_an).max(axis=0)[None, :]))
    return t_an, t_fd, diff, jac_an, jac_fd


def main(argv=None):
    """Run the benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--config', default='config/paper_gearset.yaml')
    ap.add_argument('--free', default='wheel.face_width,wheel.bore_radius')
    ap.add_argument('--confirm', default='medium')
    args = ap.parse_args(argv)
    gs = load_gearset(args.config)
    measured = [cal.Measured(f) for f in PAPER]
    print(f'load: {os.getloadavg()[0]:.2f} (1 min) on {os.cpu_count()} cores', flush=True)
    t0 = time.perf_counter()
    labels, modes = cal.pair_modes(gs, measured, 'coarse', 2)
    pair_s = time.perf_counter() - t0
    params = cal.parse_free(args.free, ['wheel'])
    pairs = zip(measured, labels)
    print('pairing:', ', '.join(f'{m.frequency} Hz -> {lab}' for m, lab in pairs))
    t_an, t_fd, jdiff, jan, jfd = _jacobian_peer(gs, params, labels)
    print(f'Jacobian at the start: analytic {t_an:.1f} s (1 solve), central differences'
          f' {t_fd:.1f} s ({2 * len(params)} solves), max rel diff {jdiff:.2e}', flush=True)
    t = time.perf_counter()
    res = cal.calibrate(gs, measured, params, labels=labels, remesh_passes=1)
    if args.confirm != 'none':
        res = cal.confirm(res, args.confirm)
    seconds = time.perf_counter() - t + pair_s
    for line in cal.report_lines(res):
        print(line)
    print(f'load: {os.getloadavg()[0]:.2f} (1 min)')
    med = (max(abs(x) for x in res.confirm['residual_pct']) if res.confirm else float('nan'))
    print(f'calibrate: fe_solves={res.fe_solves + 2} seconds={seconds:.1f}'
          f' max_residual_pct={res.max_residual_pct:.3f} modes={len(measured)}'
          f' medium_max_residual_pct={med:.3f} jac_analytic_seconds={t_an:.1f}'
          f' jac_fd_seconds={t_fd:.1f} jac_max_rel_diff={jdiff:.2e}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
