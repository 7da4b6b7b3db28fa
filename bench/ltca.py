"""
Benchmark: gear_twin's loaded tooth contact (LTCA) against a CalculiX static contact FE run.

The check is made on a *slab* of the paper's gear pair: the same teeth, blanks and bores with a
thin face width t (``--thickness``, default 3 mm = 1 module, free faces) and the rated load per
unit face width (torque T t / b). Both sides solve that same 3D body:

- gear_twin: its own FE basis of the slab (``build_basis``, preset ``--preset``, default
  ``paper``: tooth and body compliance from its FE unit loads, cross compliance between pairs)
  and its load-dependent line contact of the flanks (``tooth_contact.LineContact``, Weber's
  flattening to the tooth centre lines), the nonlinear LTCA of ``tooth_contact`` (pair_state +
  solve_loaded) at each phase. The contact term is taken in plane stress on the slab
  (``--contact``): the CalculiX slab is one layer of wedges, quadratic through the thickness,
  so its through-thickness strain is uniform and the free faces make it a plane-stress model
  (the 20 mm gears of the twin use plane strain);
- CalculiX: ``gear_twin.fe.contact_slab``, an independent transverse mesh with gmsh, refined to
  ``--contact-size`` at every contact point and ``--flank-size`` on the flanks in mesh, extruded
  into one layer of 15-node wedges; *CONTACT PAIR surface to surface (frictionless, linear
  penalty K = --penalty-factor x E / contact size) on a patch of +-``--patch`` around each contact
  point, wheel bore fixed, the pinion bore a rigid body loaded by the torque. The pinion rotation
  times r_b1 is CalculiX's LSTE, the CF output of each pair its load.

A slab is used because the Hertzian band (~0.2 mm wide at the rated load) needs elements of a
few hundredths of a millimetre on both flanks, out of reach for a 3D mesh of the 20 mm face
width on a shared 2-core machine; per unit face width the LSTE of the slab and of the 20 mm gears
differ (plane stress vs. nearly plane strain, about 1 / (1 - nu^2) = 1.10 on the tooth
compliance), which is why both sides use the slab. The flanks are unmodified (tip relief 0 on
both sides: the relief's 3.5 um would leave a LSTE p-p of ~0.29 um, below what a penalty contact
check can resolve to 5 %).

Positions: phases (i + 0.5) / n over one base pitch (pair (0, 0) at s = phase p_b); pairs off
the path (tip-corner contact) get no contact surface in CalculiX, and the bench checks that
gear_twin gives them no load either. ``--refine-positions`` repeats the given positions with the
refined sizes halved (mesh convergence); the penalty penetration is estimated as Hertz p0 / K.

Usage: .venv/bin/python bench/ltca.py [--positions 5] [--refine-positions 4] [--workdir DIR]
Last line: ``ltca: positions=<n> seconds=<s> lste_pp_um=<a> ccx_lste_pp_um=<b> lste_diff_pct=<c>
k_quasistatic=<d> k_rated=<e>`` with seconds the CalculiX wall time of the n positions,
lste_diff_pct = max over positions of |(LSTE - mean) - (ccx - mean)| / ccx p-p x 100 (target
<= 5), and k_quasistatic / k_rated the twin's peak dynamic factor of the configured 20 mm gear
set (with its tip relief, coarse FE basis) at 100 rpm / the rated speed, ISO K_v printed beside.
"""

import argparse
from dataclasses import replace
import math
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, str(Path(__file__).resolve().parent))

from gear_twin.fe import contact_slab as cs  # noqa: E402
from gear_twin.fe.precompute import build_basis  # noqa: E402
from gear_twin.model import tooth_contact as tc  # noqa: E402
from gear_twin.model.geometry import pair_geometry  # noqa: E402
from gear_twin.model.iso6336 import rate_gearset  # noqa: E402
from gear_twin.model.params import load_gearset  # noqa: E402
from gear_twin.model.resources import config_path  # noqa: E402
from modal import ensure_ccx  # noqa: E402
import numpy as np  # noqa: E402

SPRING_FRACTION = 1e-4    # torsional spring on the rotation node / mesh torsional stiffness


def slab_gearset(gearset, thickness):
    """Return the gear set with face width = thickness and no profile modification."""
    out = gearset
    for name in ('pinion', 'wheel'):
        g = getattr(out, name)
        pm = replace(g.profile_modification, tip_relief=0.0, root_relief=0.0)
        out = replace(out, **{name: replace(g, face_width=thickness, profile_modification=pm)})
    return out


def run_ccx(exe, workdir, name, threads):
    """Run ccx on workdir/name.inp; return (dat path, wall seconds)."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), CCX_NPROC_EQUATION_SOLVER=str(threads))
    t0 = time.perf_counter()
    with open(Path(workdir) / f'{name}.log', 'w') as log:
        res = subprocess.run([exe, '-i', name], cwd=workdir, stdout=log, stderr=subprocess.STDOUT,
                             env=env)
    seconds = time.perf_counter() - t0
    dat = Path(workdir) / f'{name}.dat'
    text = (Path(workdir) / f'{name}.log').read_text()
    if res.returncode != 0 or not dat.exists() or '*ERROR' in text:
        raise RuntimeError(f'ccx failed on {workdir}/{name}.inp (exit {res.returncode}):'
                           f' {text[-1500:]}')
    return dat, seconds


def hertz_penetration(force, gearset, geom, s, thickness, penalty):
    """Penalty penetration p0 / K (m) of a pair carrying force (N) at s (Hertz line contact)."""
    e, nu = gearset.material.youngs_modulus, gearset.material.poisson_ratio
    e_star = e / (2.0 * (1.0 - nu ** 2))
    rho1 = geom.roll_distance_pinion(s)
    rho2 = geom.roll_distance_wheel(s)
    r = rho1 * rho2 / (rho1 + rho2)
    p0 = np.sqrt(np.maximum(force, 0.0) / thickness * e_star / (math.pi * r))
    return p0 / penalty


def ccx_position(exe, work, tag, gs, geom, s, sizes, torque, args, spring, reuse):
    """Mesh, write and solve one position; return (theta, pair list, forces (P,), seconds, n)."""
    slab = cs.slab_mesh(gs, s, sizes, geom, interference=args.interference)
    wedges = cs.extrude(slab, args.thickness)
    on_path = [i for i, (_, _, sp) in enumerate(slab.pairs) if 0.0 <= sp <= geom.path_of_contact]
    penalty = args.penalty_factor * gs.material.youngs_modulus / sizes.contact
    names = cs.write_deck(slab, wedges, gs, torque, work / f'{tag}.inp', penalty, spring,
                          patch=args.patch, pairs=on_path)
    stamp = work / f'{tag}.seconds'
    if reuse and stamp.exists() and (work / f'{tag}.dat').exists():
        dat, sec = work / f'{tag}.dat', float(stamp.read_text())
    else:
        dat, sec = run_ccx(exe, work, tag, args.threads)
        stamp.write_text(repr(sec))
    theta, fxy = cs.read_results(dat, names)
    pairs = [slab.pairs[i] for i in on_path]
    lste = theta * geom.pinion.base_radius + args.interference
    return theta, lste, pairs, np.hypot(fxy[:, 0], fxy[:, 1]), sec, wedges.nodes.shape[0], penalty


def twin_position(gs, comp, geom, phase, load):
    """gear_twin's LSTE (m) and pair loads {s: N} at a phase."""
    st = tc.pair_state(gs, comp, geom, np.array([phase]), [0])
    d, f, _ = tc.solve_loaded(st.compliance, st.separation[0], load, comp.contact, st.position)
    return float(d[0]), {float(sp): float(fj) for sp, fj in zip(st.position[0], f[0])}


def twin_dynamic_factors(gearset, basis):
    """Peak dynamic factor at 100 rpm and at the rated speed with the ltca pair model."""
    from gear_twin.model.ltca import dynamic_factor_vs_speed
    k = dynamic_factor_vs_speed(gearset, [100.0 * math.pi / 30.0, gearset.rating.speed], basis)
    return float(k[0]), float(k[1])


def main(argv=None):
    """Run the benchmark and print the result line last."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--config', default=str(config_path('paper_gearset.yaml')))
    ap.add_argument('--preset', default='paper', choices=('coarse', 'medium', 'paper'),
                    help="gear_twin's FE basis of the slab")
    ap.add_argument('--positions', type=int, default=5)
    ap.add_argument('--thickness', type=float, default=3.0e-3, help='slab face width (m)')
    ap.add_argument('--contact-size', type=float, default=0.04e-3, help='m, at contact points')
    ap.add_argument('--flank-size', type=float, default=0.3e-3, help='m, on the flanks in mesh')
    ap.add_argument('--patch', type=float, default=0.4e-3,
                    help='half length (m) of the contact surfaces around each contact point')
    ap.add_argument('--penalty-factor', type=float, default=5.0)
    ap.add_argument('--interference', type=float, default=0.3e-6,
                    help='initial overlap (m) of the flanks along the line of action')
    ap.add_argument('--refine-positions', default='',
                    help='comma-separated position indices to repeat with the sizes halved')
    ap.add_argument('--contact', default='plane-stress', choices=('plane-stress', 'plane-strain'),
                    help="state of gear_twin's line-contact term on the slab (see the docstring)")
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--workdir', default=None)
    ap.add_argument('--reuse', action='store_true',
                    help='re-read the CalculiX results already in --workdir (same inputs)')
    ap.add_argument('--skip-dynamics', action='store_true',
                    help='report k_quasistatic / k_rated as nan (no pair dynamics run)')
    args = ap.parse_args(argv)
    if args.positions < 5:
        raise SystemExit('ltca bench: --positions must be >= 5 (one base pitch)')
    gearset = load_gearset(args.config)
    gs = slab_gearset(gearset, args.thickness)
    geom = pair_geometry(gs)
    rb1 = geom.pinion.base_radius
    work = Path(args.workdir or tempfile.mkdtemp(prefix='gear_twin_ltca_'))
    work.mkdir(parents=True, exist_ok=True)
    exe = ensure_ccx()
    t0 = time.perf_counter()
    basis, _ = build_basis(gs, args.preset, 2, n_modes=2, config_path=args.config)
    comp = tc.fe_compliance(basis, gs)
    comp = replace(comp, contact=replace(comp.contact,
                                         plane_strain=args.contact == 'plane-strain'))
    print(f'slab t = {args.thickness * 1e3:.2f} mm: gear_twin basis ({args.preset}) in'
          f' {time.perf_counter() - t0:.1f} s; workdir {work}', flush=True)
    torque = gearset.rating.torque * args.thickness / gearset.pinion.face_width
    k_mesh = 1.0 / float(np.mean(comp.own(np.linspace(0.0, geom.path_of_contact, 21),
                                          torque / rb1)))
    spring = SPRING_FRACTION * k_mesh * rb1 ** 2
    sizes = cs.SlabSizes(contact=args.contact_size, flank=args.flank_size)
    pb = geom.base_pitch
    phases = (np.arange(args.positions) + 0.5) / args.positions
    refine = [int(i) for i in args.refine_positions.split(',') if i.strip()]
    a, b, seconds, share_err, pen = [], [], 0.0, 0.0, []
    conv = []
    for i, ph in enumerate(phases):
        s = ph * pb
        theta, lste, pairs, force, sec, n_nodes, penalty = ccx_position(
            exe, work, f'pos{i}', gs, geom, s, sizes, torque, args, spring, args.reuse)
        seconds += sec
        load = (torque - spring * theta) / rb1
        d_tw, f_tw = twin_position(gs, comp, geom, ph, load)
        off = sum(v for sp, v in f_tw.items()
                  if not (0.0 <= sp <= geom.path_of_contact))
        if off > 1e-6 * load:
            print(f'  WARNING position {i}: gear_twin loads pairs off the path ({off:.2f} N)'
                  ' that have no contact surface in CalculiX')
        a.append(d_tw)
        b.append(lste)
        rows = []
        for (p, w, sp), fc in zip(pairs, force):
            ft = f_tw.get(min(f_tw, key=lambda x: abs(x - sp)), 0.0)
            share_err = max(share_err, abs(fc / force.sum() - ft / load))
            pen.append(float(hertz_penetration(fc, gs, geom, sp, args.thickness, penalty)))
            rows.append(f's={sp * 1e3:6.2f} mm ccx {fc:7.2f} N twin {ft:7.2f} N')
        print(f'position {i}: phase {ph:.3f}, {n_nodes} nodes, ccx {sec:.0f} s, LSTE ccx'
              f' {b[-1] * 1e6:.4f} um twin {d_tw * 1e6:.4f} um; sum F ccx {force.sum():.2f} N'
              f' (load {load:.2f} N); ' + '; '.join(rows), flush=True)
        if i in refine:
            _, lste2, _, force2, sec2, n2, _ = ccx_position(
                exe, work, f'pos{i}_fine', gs, geom, s, sizes.refined(2.0), torque, args,
                spring, args.reuse)
            conv.append((i, b[-1], lste2, force / force.sum(), force2 / force2.sum()))
            print(f'  refined x2 ({n2} nodes, {sec2:.0f} s): LSTE {lste2 * 1e6:.4f} um'
                  f' ({(lste2 - b[-1]) * 1e9:+.1f} nm), shares'
                  f' {np.round(force2 / force2.sum(), 4).tolist()} vs'
                  f' {np.round(force / force.sum(), 4).tolist()}', flush=True)
    a, b = np.array(a), np.array(b)
    pp_a, pp_b = float(np.ptp(a)), float(np.ptp(b))
    diff = float(np.max(np.abs((a - a.mean()) - (b - b.mean()))) / pp_b * 100.0)
    print(f'mean LSTE: twin {a.mean() * 1e6:.4f} um, ccx {b.mean() * 1e6:.4f} um'
          f' ({(a.mean() / b.mean() - 1.0) * 100:+.2f} %; lste_diff_pct compares the shapes,'
          ' the mean removed)')
    print(f'load sharing: max |share ccx - share twin| = {share_err * 100:.2f} % of the load')
    print(f'penalty penetration (Hertz p0 / K): {min(pen) * 1e9:.2f} .. {max(pen) * 1e9:.2f} nm'
          f' ({(max(pen) - min(pen)) / pp_b * 100:.2f} % of the ccx LSTE p-p)')
    for i, b1, b2, s1, s2 in conv:
        print(f'mesh convergence at position {i}: LSTE change {(b2 - b1) * 1e9:+.2f} nm'
              f' ({(b2 - b1) / pp_b * 100:+.2f} % of the p-p), share change'
              f' {np.max(np.abs(s2 - s1)) * 100:.2f} % of the load')
    if args.skip_dynamics:
        k_qs = k_rated = float('nan')
    else:
        full_basis, _ = build_basis(gearset, 'coarse', 2, n_modes=2, config_path=args.config)
        k_qs, k_rated = twin_dynamic_factors(gearset, full_basis)
        iso = rate_gearset(gearset, tip_relief=gearset.pinion.profile_modification.tip_relief)
        print(f'ISO 6336-1 K_v at the rated speed (C_a = '
              f'{gearset.pinion.profile_modification.tip_relief * 1e6:.1f} um, grade'
              f' {gearset.pinion.quality.grade}): {iso.k_v:.3f}; twin k_rated {k_rated:.3f}')
    print(f'ltca: positions={args.positions} seconds={seconds:.1f} lste_pp_um={pp_a * 1e6:.3f}'
          f' ccx_lste_pp_um={pp_b * 1e6:.3f} lste_diff_pct={diff:.1f}'
          f' k_quasistatic={k_qs:.3f} k_rated={k_rated:.3f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
