"""
Benchmark: the whole FE precompute of the paper-scale gear pair against CalculiX on the same mesh.

Builds the pair mesh (10-node tetrahedra, preset 'paper' by default), runs gear_twin's complete
precompute (mesh + assembly + factorisation + eigen solve + static unit loads + stresses) in this
process, exports the same mesh as a CalculiX .inp (*FREQUENCY, bores fixed) and runs ``ccx`` on
it (installed with apt-get if absent), then compares frequencies and times.

Usage: .venv/bin/python bench/modal.py [--preset paper] [--order 2] [--modes N]
                                       [--solver pardiso|scipy] [--workdir DIR] [--no-ccx]
Last line: ``modal: nodes=<n> dofs=<d> modes=<k> seconds=<s> peak_rss_mb=<m> f1_hz=<f>
ccx_seconds=<c> ratio_vs_ccx=<s/c> max_freq_diff_pct=<p>``.
"""

import argparse
from pathlib import Path
import resource
import shutil
import subprocess
import sys
import tempfile
import time

from gear_twin.fe import export
from gear_twin.params import load_gearset
from gear_twin.precompute import build_basis, mode_table
from gear_twin.resources import config_path
import numpy as np


def ensure_ccx():
    """Return the path of ccx, installing Debian's calculix-ccx with apt-get if needed."""
    exe = shutil.which('ccx')
    if exe:
        return exe
    print('ccx not found: apt-get install calculix-ccx', flush=True)
    env = {'DEBIAN_FRONTEND': 'noninteractive', 'PATH': '/usr/sbin:/usr/bin:/sbin:/bin'}
    subprocess.run(['apt-get', 'update', '-qq'], check=False, env=env)
    subprocess.run(['apt-get', 'install', '-y', '-qq', 'calculix-ccx'], check=True, env=env)
    exe = shutil.which('ccx')
    if not exe:
        raise SystemExit('modal bench: could not install CalculiX (ccx)')
    return exe


def ccx_safe_fields(inp):
    """
    Rewrite numeric fields longer than CalculiX's 20-character limit (in place).

    ccx rejects a card such as ``1936,2.0387128321786005E-17,...`` (22 characters in a field);
    such fields are re-printed with 14 significant digits (20 characters at most).
    """
    lines = Path(inp).read_text().splitlines()
    changed = False
    in_nodes = False
    for i, line in enumerate(lines):
        if line.startswith('*'):
            in_nodes = line.upper().startswith('*NODE') and not line.upper().startswith(
                '*NODE FILE')
            continue
        if not in_nodes:
            continue
        parts = line.split(',')
        if any(len(p.strip()) > 20 for p in parts):
            parts = [p if len(p.strip()) <= 20 else f'{float(p):.13e}' for p in parts]
            lines[i] = ','.join(parts)
            changed = True
    if changed:
        Path(inp).write_text('\n'.join(lines) + '\n')
    return changed


def run_ccx(exe, mesh, material, n_modes, workdir, name='gear_twin_modal', threads=2):
    """Export the .inp, run ccx on it; return (frequencies Hz, seconds, inp path)."""
    inp = export.write_inp(mesh, Path(workdir) / f'{name}.inp', material, n_modes=n_modes,
                           node_sets='bc')
    if ccx_safe_fields(inp):
        print('note: .inp fields longer than 20 characters re-printed for ccx', flush=True)
    env = {'OMP_NUM_THREADS': str(threads), 'CCX_NPROC_EQUATION_SOLVER': str(threads),
           'PATH': '/usr/bin:/bin'}
    t0 = time.perf_counter()
    res = subprocess.run([exe, '-i', name], cwd=workdir, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - t0
    dat = Path(workdir) / f'{name}.dat'
    if res.returncode != 0 or not dat.exists():
        raise SystemExit(f'ccx failed (exit {res.returncode}): {res.stdout[-1500:]}')
    return export.read_ccx_frequencies(dat), seconds, inp


def main(argv=None):
    """Run the benchmark and print the result line last."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--config', default=str(config_path('paper_gearset.yaml')))
    ap.add_argument('--preset', default='paper', choices=('coarse', 'medium', 'paper'))
    ap.add_argument('--order', type=int, default=2, choices=(1, 2))
    ap.add_argument('--modes', type=int, default=None)
    ap.add_argument('--solver', default='pardiso', choices=('pardiso', 'scipy'))
    ap.add_argument('--eigen', default='arpack', choices=('arpack', 'block'))
    ap.add_argument('--workdir', default=None)
    ap.add_argument('--no-ccx', action='store_true', help='skip CalculiX (no comparison)')
    args = ap.parse_args(argv)
    gearset = load_gearset(args.config)
    n_modes = gearset.model.n_modes if args.modes is None else args.modes
    work = Path(args.workdir or tempfile.mkdtemp(prefix='gear_twin_modal_'))
    work.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    basis, report, mesh = build_basis(gearset, args.preset, args.order, n_modes, args.solver,
                                      quiet=False, config_path=args.config, keep_mesh=True,
                                      method=args.eigen)
    seconds = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    f = basis.frequencies
    print(f'gear_twin precompute: {seconds:.1f} s, stages {report["seconds"]},'
          f' peak RSS {peak_mb:.0f} MB', flush=True)
    print(f'  nodes {report["nodes"]}, elements {report["elements"]} (order {args.order}),'
          f' free dofs {report["free_dofs"]}, solver {report["solver"]},'
          f' eq. 12 residuals M {report["residual_mass"]:.1e} K'
          f' {report["residual_stiffness"]:.1e}', flush=True)

    ccx_s, diff = float('nan'), float('nan')
    if not args.no_ccx:
        exe = ensure_ccx()
        f_ccx, ccx_s, inp = run_ccx(exe, mesh, gearset.material, n_modes, work)
        k = min(len(f_ccx), len(f))
        rel = 100.0 * (f[:k] - f_ccx[:k]) / f_ccx[:k]
        diff = float(np.max(np.abs(rel)))
        print(f'CalculiX {exe} on {inp}: {ccx_s:.1f} s', flush=True)
        print(' mode   gear_twin (Hz)   CalculiX (Hz)   diff (%)')
        for i in range(k):
            print(f'{i + 1:5d} {f[i]:16.3f} {f_ccx[i]:15.3f} {rel[i]:+10.4f}')
    print(mode_table(f))
    ratio = seconds / ccx_s if ccx_s == ccx_s else float('nan')
    print(f'modal: nodes={report["nodes"]} dofs={report["dofs"]} modes={n_modes}'
          f' seconds={seconds:.2f} peak_rss_mb={peak_mb:.0f} f1_hz={f[0]:.2f}'
          f' ccx_seconds={ccx_s:.2f} ratio_vs_ccx={ratio:.3f} max_freq_diff_pct={diff:.4f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
