"""
Benchmark: gear_twin's loaded tooth contact (LTCA) against a CalculiX static contact FE run.

Builds the FE basis of the gear pair (gear_twin's own unit loads, preset 'coarse' by default) and
keeps its mesh; for n mesh positions over one base pitch it rotates the two gear meshes rigidly
to the position (conjugate angles: the pinion by ds / r_b1, the wheel by -ds / r_b2), writes a
CalculiX input with surface-to-surface contact (*CONTACT PAIR, one per tooth pair that can
touch: pinion drive flank slave, wheel drive flank master, frictionless, linear penalty), the
wheel bore fixed and the rated torque on the pinion bore through a rigid body's rotation node
(a weak torsional spring on that node keeps the first iteration regular; its moment is taken
off the transmitted load) and runs ``ccx``. The pinion rotation times r_b1 is CalculiX's loaded
static transmission error (the FE geometry has no relief: the unmodified teeth are compared);
gear_twin's LTCA with the same basis gives its LSTE and load sharing at the same mesh phases.

Usage: .venv/bin/python bench/ltca.py [--positions 6] [--preset coarse] [--workdir DIR] [--reuse]
Last line: ``ltca: positions=<n> seconds=<s> lste_pp_um=<a> ccx_lste_pp_um=<b> lste_diff_pct=<c>
k_quasistatic=<d> k_rated=<e>`` with seconds the CalculiX wall time of all positions,
lste_diff_pct = max over positions of |(LSTE - mean) - (ccx - mean)| / ccx p-p x 100, and
k_quasistatic / k_rated the twin's peak dynamic factor at 100 rpm / the rated speed with the
ltca pair model (nan until the dynamics run the pair table), ISO K_v printed beside.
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

from gear_twin.fe.export import _inp_real, TET10_TO_ABAQUS  # noqa: E402
from gear_twin.fe.precompute import build_basis  # noqa: E402
from gear_twin.model import tooth_contact as tc  # noqa: E402
from gear_twin.model.geometry import pair_geometry  # noqa: E402
from gear_twin.model.iso6336 import rate_gearset  # noqa: E402
from gear_twin.model.params import load_gearset  # noqa: E402
from gear_twin.model.resources import config_path  # noqa: E402
from modal import ensure_ccx  # noqa: E402
import numpy as np  # noqa: E402

# Faces of a tetrahedron by corner index (0-based, Abaqus/CalculiX C3D10 S1..S4).
TET_FACES = ((0, 1, 2), (0, 3, 1), (1, 3, 2), (2, 3, 0))
PENALTY_FACTOR = 20.0     # contact penalty slope K = factor * E / (typical element size)
SPRING_FRACTION = 1e-4    # torsional spring on the rotation node / mesh torsional stiffness


def _rotate(points, angle, centre):
    c, s = math.cos(angle), math.sin(angle)
    d = points[:, :2] - centre
    out = points.copy()
    out[:, 0] = centre[0] + c * d[:, 0] - s * d[:, 1]
    out[:, 1] = centre[1] + s * d[:, 0] + c * d[:, 1]
    return out


def _face_lookup(elements):
    """Map sorted corner triples to (element id 1-based, face number 1..4)."""
    table = {}
    for f, idx in enumerate(TET_FACES):
        tri = np.sort(elements[:, list(idx)], axis=1)
        for e, key in enumerate(map(tuple, tri.tolist())):
            table[key] = (e + 1, f + 1)
    return table


def _flank_faces(mesh, lookup, name):
    """(element, face) pairs of the outer faces whose corners all lie in node set name."""
    nodes = set(mesh.node_sets[name].tolist())
    out = []
    for tri in mesh.surface_triangles.tolist():
        if all(n in nodes for n in tri):
            out.append(lookup[tuple(sorted(tri))])
    return out


def contact_pairs(mesh, gearset):
    """Tooth pairs (pinion tooth, wheel tooth, s in the meshed position) that can touch."""
    z1, z2 = gearset.pinion.teeth, gearset.wheel.teeth
    ts = mesh.metadata['tooth_contact_s']
    pairs = []
    for k in range(-2, 3):
        p, w = (-k) % z1, k % z2
        if (f'pinion_tooth{p:03d}_drive' in mesh.node_sets
                and f'wheel_tooth{w:03d}_drive' in mesh.node_sets):
            pairs.append((p, w, float(ts['pinion'][p])))
    return pairs


def write_contact_inp(mesh, gearset, geom, ds, torque, path, penalty, spring):
    """Write the CalculiX static contact input of the pair rotated by ds along the LoA."""
    nodes = mesh.nodes.copy()
    pin = np.zeros(mesh.n_nodes, dtype=bool)
    pin[np.unique(mesh.elements[mesh.body == 0])] = True
    nodes[pin] = _rotate(nodes[pin], ds / geom.pinion.base_radius, np.zeros(2))
    nodes[~pin] = _rotate(nodes[~pin], -ds / geom.wheel.base_radius,
                          np.array([geom.centre_distance, 0.0]))
    n = mesh.n_nodes
    ref, rot = n + 1, n + 2
    lines = ['*HEADING', 'gear_twin LTCA check: static contact, rated torque on the pinion',
             '*NODE, NSET=NALL']
    lines += [f'{i + 1}, {_inp_real(x)}, {_inp_real(y)}, {_inp_real(z)}'
              for i, (x, y, z) in enumerate(nodes.tolist())]
    lines += ['*NODE, NSET=REFN', f'{ref}, 0.0, 0.0, 0.0', '*NODE, NSET=ROTN',
              f'{rot}, 0.0, 0.0, 0.0']
    elems = mesh.elements[:, TET10_TO_ABAQUS] if mesh.order == 2 else mesh.elements
    etype = 'C3D10' if mesh.order == 2 else 'C3D4'
    lines.append(f'*ELEMENT, TYPE={etype}, ELSET=EALL')
    lines += [f'{k + 1}, ' + ', '.join(map(str, (e + 1).tolist())) for k, e in enumerate(elems)]
    lines += ['*ELEMENT, TYPE=SPRING1, ELSET=ESPRING', f'{mesh.n_elements + 1}, {rot}']
    for name in ('pinion_bore', 'wheel_bore'):
        lines.append(f'*NSET, NSET={name.upper()}')
        ids = mesh.node_sets[name] + 1
        lines += [', '.join(map(str, ids[i:i + 16].tolist())) for i in range(0, ids.size, 16)]
    lookup = _face_lookup(mesh.elements[:, :4])
    pairs = contact_pairs(mesh, gearset)
    slave = {}
    for i, (p, w, _) in enumerate(pairs):
        for gear, tooth in (('pinion', p), ('wheel', w)):
            faces = _flank_faces(mesh, lookup, f'{gear}_tooth{tooth:03d}_drive')
            lines.append(f'*SURFACE, NAME=S_{gear[0].upper()}{tooth:03d}, TYPE=ELEMENT')
            lines += [f'{e}, S{f}' for e, f in faces]
            if gear == 'pinion':
                slave.update({face: i for face in faces})
    lines += ['*MATERIAL, NAME=STEEL', '*ELASTIC',
              f'{_inp_real(gearset.material.youngs_modulus)},'
              f' {_inp_real(gearset.material.poisson_ratio)}',
              '*SOLID SECTION, ELSET=EALL, MATERIAL=STEEL',
              '*SPRING, ELSET=ESPRING', '3', f'{_inp_real(spring)}',
              '*RIGID BODY, NSET=PINION_BORE, REF NODE=%d, ROT NODE=%d' % (ref, rot),
              '*SURFACE INTERACTION, NAME=SI', '*SURFACE BEHAVIOR, PRESSURE-OVERCLOSURE=LINEAR',
              f'{_inp_real(penalty)}, 1.0']
    for p, w, _ in pairs:
        lines += ['*CONTACT PAIR, INTERACTION=SI, TYPE=SURFACE TO SURFACE',
                  f'S_P{p:03d}, S_W{w:03d}']
    lines += ['*BOUNDARY', 'WHEEL_BORE, 1, 3', f'{ref}, 1, 3', f'{rot}, 1, 2',
              '*STEP, INC=200', '*STATIC', '1.0, 1.0',
              '*CLOAD', f'{rot}, 3, {_inp_real(torque)}',
              '*NODE PRINT, NSET=ROTN', 'U', '*CONTACT PRINT', 'CSTR',
              '*END STEP', '']
    Path(path).write_text('\n'.join(lines))
    return pairs, slave


def read_results(dat, mesh, slave, n_pairs):
    """
    Rotation of the rotation node (rad) and the normal contact force of each pair (N).

    ``*CONTACT PRINT, CF`` is refused by ccx 2.20 on these decks ("no existing contact pair"),
    so the pair loads are integrated from CSTR: the pressure at the integration points of each
    slave face, averaged over the face, times the face's (corner-triangle) area.
    """
    text = Path(dat).read_text()
    blocks = text.split('displacements (vx,vy,vz)')
    if len(blocks) < 2:
        raise RuntimeError(f'{dat}: no displacement output (did ccx converge?)')
    last = blocks[-1].strip().splitlines()
    row = [ln for ln in last if ln.strip() and ln.split()[0].isdigit()][0]
    theta = float(row.split()[3])
    press = {}
    tail = text.split('contact stress')[-1].splitlines()[1:] if 'contact stress' in text else []
    for ln in tail:
        parts = ln.split()
        if len(parts) < 3:
            if press:
                break
            continue
        if not parts[0].isdigit():
            break
        press.setdefault((int(parts[0]), int(parts[1])), []).append(float(parts[2]))
    forces = np.zeros(n_pairs)
    corners = mesh.elements[:, :4]
    for (e, f), values in press.items():
        pair = slave.get((e, f))
        if pair is None:
            continue
        tri = mesh.nodes[corners[e - 1, list(TET_FACES[f - 1])]]
        area = 0.5 * np.linalg.norm(np.cross(tri[1] - tri[0], tri[2] - tri[0]))
        forces[pair] += area * float(np.mean(values))
    return theta, forces


def run_position(exe, workdir, name, threads):
    env = dict(os.environ, OMP_NUM_THREADS=str(threads),
               CCX_NPROC_EQUATION_SOLVER=str(threads))
    t0 = time.perf_counter()
    res = subprocess.run([exe, '-i', name], cwd=workdir, capture_output=True, text=True,
                         env=env)
    seconds = time.perf_counter() - t0
    dat = Path(workdir) / f'{name}.dat'
    if res.returncode != 0 or not dat.exists() or 'ERROR' in res.stdout:
        raise RuntimeError(f'ccx failed on {name} (exit {res.returncode}):'
                           f' {res.stdout[-1500:]}')
    return dat, seconds, res.stdout


def twin_dynamic_factors(gearset, basis):
    """Peak dynamic factor at 100 rpm and at the rated speed with the ltca pair model."""
    from gear_twin.model.ltca import dynamic_factor_vs_speed
    k = dynamic_factor_vs_speed(gearset, [100.0 * math.pi / 30.0, gearset.rating.speed], basis)
    return float(k[0]), float(k[1])


def main(argv=None):
    """Run the benchmark and print the result line last."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--config', default=str(config_path('paper_gearset.yaml')))
    ap.add_argument('--preset', default='coarse', choices=('coarse', 'medium', 'paper'))
    ap.add_argument('--positions', type=int, default=6)
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--workdir', default=None)
    ap.add_argument('--reuse', action='store_true',
                    help='re-read the CalculiX results already in --workdir (same positions)')
    args = ap.parse_args(argv)
    if args.positions < 5:
        raise SystemExit('ltca bench: --positions must be >= 5 (one base pitch)')
    gearset = load_gearset(args.config)
    plain = gearset
    for name in ('pinion', 'wheel'):
        g = getattr(plain, name)
        plain = replace(plain, **{name: replace(g, profile_modification=replace(
            g.profile_modification, tip_relief=0.0, root_relief=0.0))})
    geom = pair_geometry(plain)
    work = Path(args.workdir or tempfile.mkdtemp(prefix='gear_twin_ltca_'))
    work.mkdir(parents=True, exist_ok=True)
    exe = ensure_ccx()
    t0 = time.perf_counter()
    basis, report, mesh = build_basis(plain, args.preset, 2, n_modes=2, keep_mesh=True,
                                      config_path=args.config)
    print(f'basis ({args.preset}): {time.perf_counter() - t0:.1f} s, {mesh.n_nodes} nodes,'
          f' {mesh.n_elements} elements', flush=True)
    torque = plain.rating.torque
    w_rated = torque / geom.pinion.base_radius
    res_ref = tc.ltca(plain, basis, loads=[w_rated], n_phase=200)
    k_mesh = float(np.mean(res_ref.stiffness_secant))
    spring = SPRING_FRACTION * k_mesh * geom.pinion.base_radius ** 2
    from gear_twin.fe.mesh import PRESETS
    h = 0.5 * PRESETS[args.preset].fine * plain.pinion.module
    penalty = PENALTY_FACTOR * plain.material.youngs_modulus / h
    s_ref = mesh.metadata['reference_contact_s']
    p_b = geom.base_pitch
    phases = np.arange(args.positions) / args.positions
    # Pair (pinion tooth z1 - 1, wheel tooth 1) is the one at s mod p_b in the meshed position.
    s0 = s_ref - p_b * math.floor(s_ref / p_b)
    ccx_lste, ccx_forces, seconds, twin_lste, twin_forces = [], [], 0.0, [], []
    for i, ph in enumerate(phases):
        ds = ph * p_b - s0
        name = f'pos{i}'
        pairs, slave = write_contact_inp(mesh, plain, geom, ds, torque,
                                         work / f'{name}.inp', penalty, spring)
        stamp = work / f'{name}.seconds'
        if args.reuse and stamp.exists() and (work / f'{name}.dat').exists():
            dat, sec = work / f'{name}.dat', float(stamp.read_text())   # same .inp: re-read
        else:
            dat, sec, _ = run_position(exe, work, name, args.threads)
            stamp.write_text(repr(sec))
        seconds += sec
        theta, forces = read_results(dat, mesh, slave, len(pairs))
        load = (torque - spring * theta) / geom.pinion.base_radius
        ccx_lste.append(theta * geom.pinion.base_radius)
        # Shares: the CSTR point pressures integrate to a multiple of the load, not the load.
        ccx_forces.append(forces / max(forces.sum(), 1e-300) * load)
        st = tc.pair_state(plain, tc.fe_compliance(basis, plain), geom, np.array([ph]), [0])
        d, f = tc.solve_contact(st.compliance, st.separation[0], load)
        twin_lste.append(d[0])
        # Twin pair loads in the order of the CalculiX pairs (matched by position).
        s_pairs = np.array([sp + ds for _, _, sp in pairs])
        tw = []
        for sp in s_pairs:
            j = np.argmin(np.abs(st.position[0] - sp))
            tw.append(f[0, j] if abs(st.position[0, j] - sp) < 1e-6 else 0.0)
        twin_forces.append(tw)
        print(f'position {i}: phase {ph:.3f}, ds {ds * 1e3:+.3f} mm, ccx {sec:.1f} s,'
              f' LSTE ccx {ccx_lste[-1] * 1e6:.3f} um twin {d[0] * 1e6:.3f} um;'
              f' pair loads (s mm: ccx / twin N) '
              + ', '.join(f'{sp * 1e3:.2f}: {fc:.0f} / {ft:.0f}' for sp, fc, ft in
                          zip(s_pairs, ccx_forces[-1], tw) if fc > 1.0 or ft > 1.0),
              flush=True)
    a, b = np.array(twin_lste), np.array(ccx_lste)
    pp_a, pp_b = float(np.ptp(a)), float(np.ptp(b))
    diff = float(np.max(np.abs((a - a.mean()) - (b - b.mean()))) / pp_b * 100.0)
    print(f'mean LSTE: twin {a.mean() * 1e6:.3f} um, ccx {b.mean() * 1e6:.3f} um'
          f' (offset: penalty and local contact compliance of the FE, linearised Hertz in the'
          ' twin)')
    k_qs, k_rated = twin_dynamic_factors(gearset, basis)     # with the configured relief
    iso = rate_gearset(gearset, tip_relief=gearset.pinion.profile_modification.tip_relief)
    print(f'ISO 6336-1 K_v at the rated speed (C_a = '
          f'{gearset.pinion.profile_modification.tip_relief * 1e6:.1f} um, grade 6):'
          f' {iso.k_v:.3f}; twin k_rated {k_rated:.3f}')
    print(f'ltca: positions={args.positions} seconds={seconds:.1f} lste_pp_um={pp_a * 1e6:.3f}'
          f' ccx_lste_pp_um={pp_b * 1e6:.3f} lste_diff_pct={diff:.1f}'
          f' k_quasistatic={k_qs:.3f} k_rated={k_rated:.3f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
