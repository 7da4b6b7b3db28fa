"""
Benchmark: the FE precompute of the paper-scale gear pair, cyclic symmetry against the full ring.

1. gear_twin's cyclic-symmetry precompute (``cyclic_precompute.build_cyclic_basis``: one
   periodic tooth sector per gear, every harmonic index, modes + static unit loads + stresses +
   the full-ring surface fields), preset 'paper' by default: ``seconds``, ``peak_rss_mb`` (this
   process, measured before anything else runs in it).
2. CalculiX's own cyclic-symmetry modal analysis of the same two sectors (``*CYCLIC SYMMETRY
   MODEL``, ``*SELECT CYCLIC SYMMETRY MODES`` over k = 0 .. z/2; ccx installed with apt-get if
   absent): ``ccx_seconds`` (both sectors), ``ratio_vs_ccx`` = seconds / ccx_seconds,
   ``max_freq_diff_pct`` = the largest difference of the kept frequencies (same mesh).
   ``--ccx-timeout`` (default 900 s for both sectors; CalculiX took 712 s for the pinion
   sector alone at load 9) stops it: ccx keys nan, the rest of the bench still runs.
3. The full-ring path (``precompute.build_basis``, one solve of both whole gears):
   ``--full pair`` (default) the full-pair mesh of ``mesh.mesh_gear_pair`` (fine elements only on
   the teeth in mesh, so its frequencies differ from the cyclic model's by discretisation),
   ``--full ring`` the rings rebuilt from the same sectors (same FE model: the exact check, but
   every tooth fine: much larger than the pair mesh), ``--full none``. ``full_seconds``,
   ``cyclic_speedup`` = full_seconds / seconds, ``full_freq_diff_pct`` (largest difference of the
   frequencies, cyclic vs this full ring). ``--full pinion-ring`` / ``wheel-ring``: the modal
   solve of one gear's ring of the same sectors (the exact check at the paper scale, where
   both rings, 1.55 M dofs, do not fit: the pinion's is 0.5 M dofs), compared over that gear's
   kept modes; ``full_seconds`` is then that solve alone.

Usage: .venv/bin/python bench/modal.py [--preset paper] [--order 2] [--modes N]
                                       [--solver auto|pardiso|scipy]
                                       [--full pair|ring|pinion-ring|wheel-ring|none]
                                       [--workdir DIR] [--no-ccx] [--ccx-timeout S]
                                       [--ccx-diameters all|kept]
Last line: ``modal: nodes=<n> dofs=<d> modes=<k> seconds=<s> peak_rss_mb=<m> f1_hz=<f>
ccx_seconds=<c> ratio_vs_ccx=<s/c> max_freq_diff_pct=<p> full_seconds=<s> cyclic_speedup=<x>
full_freq_diff_pct=<p>`` (nodes and dofs of the full rings the cyclic model stands for).
"""

import argparse
import os
from pathlib import Path
import resource
import shutil
import subprocess
import sys
import tempfile
import time

from gear_twin.fe import cyclic
from gear_twin.fe.cyclic_precompute import build_cyclic_basis
from gear_twin.fe.precompute import build_basis, mode_table
from gear_twin.fe.sector import pair_ring_mesh
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import config_path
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


def run_ccx_cyclic(exe, sectors, material, nodal_diameters, workdir, threads=2,
                   timeout=None, kept_only=False):
    """
    Run ccx's cyclic-symmetry modal analysis of each gear's sector; return ({g: {k: Hz}}, s).

    timeout: seconds for all sectors together (None: no limit). When ccx fails or the time is
    up (the run is stopped; the reason is printed) the seconds are None and the dict holds the
    gears done before, so that the bench still compares those and prints its last line.
    kept_only: nodal diameters 0 .. (highest kept) + 1 instead of 0 .. z/2 (the kept modes are
    checked, not that no other diameter has a lower one).
    """
    out, seconds = {}, 0.0
    env = {'OMP_NUM_THREADS': str(threads), 'CCX_NPROC_EQUATION_SOLVER': str(threads),
           'PATH': '/usr/bin:/bin'}
    for name, sec in sectors.items():
        nd = nodal_diameters[name]
        stem = f'{name}_sector'
        nd_max = min(max(nd, default=0) + 1, sec.teeth // 2) if kept_only else None
        inp = cyclic.write_ccx_cyclic_inp(sec, Path(workdir) / f'{stem}.inp', material,
                                          cyclic.ccx_modes_needed(nd) if len(nd) else 2,
                                          nd_max=nd_max)
        ccx_safe_fields(inp)
        left = None if timeout is None else max(timeout - seconds, 1.0)
        t0 = time.perf_counter()
        try:
            res = subprocess.run([exe, '-i', stem], cwd=workdir, capture_output=True,
                                 text=True, env=env, timeout=left)
        except subprocess.TimeoutExpired:
            seconds += time.perf_counter() - t0
            print(f'CalculiX cyclic on {inp} stopped at the --ccx-timeout of {timeout:g} s'
                  f' ({seconds:.0f} s in ccx): no CalculiX comparison', flush=True)
            return out, None
        seconds += time.perf_counter() - t0
        dat = Path(workdir) / f'{stem}.dat'
        if res.returncode != 0 or not dat.exists():
            print(f'ccx failed on {inp} (exit {res.returncode}): {res.stdout[-1500:]}',
                  flush=True)
            return out, None
        out[name] = cyclic.read_ccx_cyclic_frequencies(dat)
        print(f'CalculiX cyclic {exe} on {inp}: {time.perf_counter() - t0:.1f} s', flush=True)
    return out, seconds


def ccx_comparison(per_k, sectors, basis, nd, n_modes):
    """Print the kept frequencies beside CalculiX's; return the largest difference (%)."""
    f = basis.frequencies
    rows = []
    for name in ('pinion', 'wheel'):
        fk, kk = cyclic.ring_frequencies(per_k[name], sectors[name].teeth, n_modes)
        rows.extend((float(a), name, int(b)) for a, b in zip(fk, kk))
    rows.sort()
    f_ccx = np.array([r[0] for r in rows[:n_modes]])
    rel = 100.0 * (f - f_ccx) / f_ccx
    print(' mode  gear    k   gear_twin cyclic (Hz)   CalculiX cyclic (Hz)   diff (%)   ccx k')
    names = ('pinion', 'wheel')
    for i in range(n_modes):
        print(f'{i + 1:5d}  {names[basis.mode_gear[i]]:6s} {nd[i]:3d} {f[i]:22.3f}'
              f' {f_ccx[i]:22.3f} {rel[i]:+10.4f} {rows[i][2]:7d}')
    return float(np.max(np.abs(rel)))


def ccx_gear_comparison(per_k, sectors, basis, nd):
    """
    Compare the kept modes of the gears CalculiX finished; return the largest difference (%).

    For a CalculiX run stopped before the last gear: each finished gear's kept modes against
    the lowest of that gear's CalculiX modes (ccx_seconds stays nan).
    """
    f = basis.frequencies
    worst = float('nan')
    for g, name in enumerate(('pinion', 'wheel')):
        mine = np.nonzero(basis.mode_gear == g)[0]
        if name not in per_k or mine.size == 0:
            continue
        fk, kk = cyclic.ring_frequencies(per_k[name], sectors[name].teeth, mine.size)
        rel = 100.0 * (f[mine] - fk) / fk
        print(f'{name} only (CalculiX finished this gear): mode, k, gear_twin, CalculiX (Hz),'
              ' diff (%), ccx k')
        for j, i in enumerate(mine):
            print(f'{i + 1:5d} {nd[i]:3d} {f[i]:14.3f} {fk[j]:14.3f} {rel[j]:+10.4f}'
                  f' {kk[j]:5d}')
        worst = float(np.nanmax([worst, np.max(np.abs(rel))]))
    return worst


def one_ring_check(name, parts, gearset, method):
    """
    Solve the modes of one gear's full ring rebuilt from its sector; return (seconds, diff %).

    The ring is the same FE model as the cyclic one; its lowest modes are printed beside that
    gear's kept cyclic modes, and the largest difference (%) is returned.
    """
    from gear_twin.fe import assembly, eigen
    res, ring = parts[name][1], parts[name][2]
    f_cyc = res.modes.frequencies_hz
    n = max(int(f_cyc.size), 1)
    t0 = time.perf_counter()
    mat = assembly.Elasticity.from_material(gearset.material)
    free = assembly.free_dofs(ring.n_nodes, ring.node_sets[f'{name}_bore'])
    k = assembly.reduce_matrix(assembly.stiffness_matrix(ring.nodes, ring.elements, mat), free)
    m = assembly.reduce_matrix(assembly.mass_matrix(ring.nodes, ring.elements, mat), free)
    fac = eigen.factorise(k, 'pardiso', positive_definite=True)
    full = eigen.modes(k, m, n, solver='pardiso', shift=0.0, factor=fac, method=method)
    fac.free()
    seconds = time.perf_counter() - t0
    f_ring = full.frequencies_hz
    rel = 100.0 * (f_cyc - f_ring[:f_cyc.size]) / f_ring[:f_cyc.size]
    mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f'{name} full ring of the same sector: {ring.n_nodes} nodes, {free.size} free dofs,'
          f' {seconds:.1f} s (assembly, factorisation, {n} modes), peak RSS of the process'
          f' now {mb:.0f} MB', flush=True)
    print(' mode   k   cyclic (Hz)   full ring (Hz)   diff (%)')
    for i in range(f_cyc.size):
        print(f'{i + 1:5d} {int(res.modes.nodal_diameter[i]):3d} {f_cyc[i]:13.3f}'
              f' {f_ring[i]:16.3f} {rel[i]:+10.5f}')
    return seconds, float(np.max(np.abs(rel))) if rel.size else float('nan')


def main(argv=None):
    """Run the benchmark and print the result line last."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--config', default=str(config_path('paper_gearset.yaml')))
    ap.add_argument('--preset', default='paper', choices=('coarse', 'medium', 'paper'))
    ap.add_argument('--order', type=int, default=2, choices=(1, 2))
    ap.add_argument('--modes', type=int, default=None)
    ap.add_argument('--solver', default='auto', choices=('auto', 'pardiso', 'scipy'))
    ap.add_argument('--eigen', default='arpack', choices=('arpack', 'block'))
    ap.add_argument('--full', default='pair',
                    choices=('pair', 'ring', 'pinion-ring', 'wheel-ring', 'none'),
                    help='full-ring reference: the pair mesh, the rings of the same sectors,'
                         ' or none')
    ap.add_argument('--threads', default='auto',
                    type=lambda v: v if v == 'auto' else int(v),
                    help='MKL threads of the cyclic harmonics: auto (the idle cores) or N')
    ap.add_argument('--workdir', default=None)
    ap.add_argument('--no-ccx', action='store_true', help='skip CalculiX (no comparison)')
    ap.add_argument('--ccx-timeout', type=float, default=900.0,
                    help='seconds for the CalculiX runs of both sectors (0: no limit);'
                         ' stopped runs give ccx_seconds=nan')
    ap.add_argument('--ccx-diameters', default='all', choices=('all', 'kept'),
                    help='nodal diameters CalculiX solves: all 0 .. z/2, or 0 .. the highest'
                         ' kept + 1')
    args = ap.parse_args(argv)
    gearset = load_gearset(args.config)
    n_modes = gearset.model.n_modes if args.modes is None else args.modes
    work = Path(args.workdir or tempfile.mkdtemp(prefix='gear_twin_modal_'))
    work.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    basis, report, parts = build_cyclic_basis(gearset, args.preset, args.order, n_modes,
                                              args.solver, config_path=args.config,
                                              method=args.eigen, keep=True,
                                              threads=args.threads)
    seconds = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    f = basis.frequencies
    nd = report['nodal_diameter']
    print(f'gear_twin cyclic precompute: {seconds:.1f} s on {report["threads"]} MKL thread(s)'
          f' (load average {os.getloadavg()[0]:.1f} at the end), stages {report["seconds"]},'
          f' peak RSS {peak_mb:.0f} MB', flush=True)
    for name, sec in report['sectors'].items():
        print(f'  {name}: z = {sec["teeth"]}, sector {sec["nodes"]} nodes / {sec["elements"]}'
              f' elements, {sec["harmonics"]} harmonics (eigen solve skipped for'
              f' {len(sec["skipped_eigen_harmonics"])}), largest system {sec["largest_system"]}'
              f' dofs, solver {sec["solver"]}, eq. 12 residuals M {sec["residual_mass"]:.1e}'
              f' K {sec["residual_stiffness"]:.1e}; full ring {sec["ring_nodes"]} nodes',
              flush=True)

    ccx_s, diff = float('nan'), float('nan')
    if not args.no_ccx:
        exe = ensure_ccx()
        sectors = {n: parts[n][0] for n in parts}
        kept = {n: [nd[i] for i in range(n_modes) if basis.mode_gear[i] == g]
                for g, n in enumerate(('pinion', 'wheel'))}
        per_k, ccx_run = run_ccx_cyclic(exe, sectors, gearset.material, kept, work,
                                        timeout=args.ccx_timeout or None,
                                        kept_only=args.ccx_diameters == 'kept')
        if ccx_run is not None:
            ccx_s, diff = ccx_run, ccx_comparison(per_k, sectors, basis, nd, n_modes)
        elif per_k:
            diff = ccx_gear_comparison(per_k, sectors, basis, nd)

    full_s, full_diff = float('nan'), float('nan')

    if args.full in ('pinion-ring', 'wheel-ring'):
        full_s, full_diff = one_ring_check(args.full.split('-')[0], parts, gearset, args.eigen)
    elif args.full != 'none':
        mesh = None
        if args.full == 'ring':
            mesh, _ = pair_ring_mesh({n: parts[n][2] for n in parts})
        t1 = time.perf_counter()
        fb, frep = build_basis(gearset, args.preset, args.order, n_modes, 'pardiso',
                               quiet=False, config_path=args.config, method=args.eigen,
                               mesh=mesh)
        full_s = time.perf_counter() - t1
        full_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        full_diff = float(np.max(np.abs(100.0 * (f - fb.frequencies) / fb.frequencies)))
        print(f'full-ring path ({args.full} mesh): {full_s:.1f} s, {frep["nodes"]} nodes,'
              f' {frep["free_dofs"]} free dofs, stages {frep["seconds"]}, peak RSS of the'
              f' process now {full_mb:.0f} MB', flush=True)
        print(' mode   cyclic (Hz)   full ring (Hz)   diff (%)')
        for i in range(n_modes):
            print(f'{i + 1:5d} {f[i]:13.3f} {fb.frequencies[i]:16.3f}'
                  f' {100.0 * (f[i] - fb.frequencies[i]) / fb.frequencies[i]:+10.4f}')
    print(mode_table(f))
    ratio = seconds / ccx_s if ccx_s == ccx_s else float('nan')
    speedup = full_s / seconds if full_s == full_s else float('nan')
    print(f'modal: nodes={report["nodes"]} dofs={report["dofs"]} modes={n_modes}'
          f' seconds={seconds:.2f} peak_rss_mb={peak_mb:.0f} f1_hz={f[0]:.2f}'
          f' ccx_seconds={ccx_s:.2f} ratio_vs_ccx={ratio:.3f} max_freq_diff_pct={diff:.4f}'
          f' full_seconds={full_s:.2f} cyclic_speedup={speedup:.2f}'
          f' full_freq_diff_pct={full_diff:.4f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
