"""
Benchmark: gear_twin's dynamics kernel against scipy solve_ivp (DOP853) on the same 1 s case.

Case: the paper's gear pair (config/paper_gearset.yaml), square-wave time-varying mesh
stiffness, 50 um backlash, 20 synthetic modal oscillators (1.6-9 kHz, zeta 0.02, smooth
participation over the mesh phase), nominal torque with a 5 % ripple at 30 Hz, and a speed
run-up 5000 -> 7000 rpm that passes the mesh resonance (mesh frequency 3.2 -> 4.4 kHz,
f_n ~ 4.0 kHz), so the teeth separate and re-engage (backlash events). Output at 50 kHz.

The reference integrates the same model equations (same holds of the inputs) with solve_ivp,
method DOP853, rtol 1e-10, stiffness breakpoints as segment ends and contact changes as
terminal events (and gap extrema checked, so grazing separations are not stepped over).
rel_err_peak = max over deflection, dynamic force and every modal coordinate of
max|gear_twin - reference| / max|reference|; the bench also measures the reference's own error
(rtol 1e-10 against rtol 1e-12, mesh only) because near resonance the impacts amplify it.
Real-time factor: simulated seconds per CPU second of the kernel (process time, one core).
"""

import argparse
import math
from pathlib import Path
import time

from gear_twin.model.dynamics import advance, build_model, DynamicsState, ModalSet
from gear_twin.model.params import load_gearset
from gear_twin.model.reference import solve_reference
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def synthetic_modes(n=20, phases=64, seed=7):
    """Return a ModalSet of n modes 1.6-9 kHz with smooth participation over the mesh phase."""
    rng = np.random.default_rng(seed)
    ph = np.arange(phases) / phases
    freqs = np.concatenate([[1631.48, 1650.80, 1755.15, 1849.75],
                            np.linspace(2300.0, 9000.0, max(n - 4, 0))])[:n]
    amp = rng.uniform(0.05, 0.4, n)
    shift = rng.uniform(0.0, 2.0 * np.pi, n)
    part = amp[:, None] * (1.0 + 0.4 * np.cos(2.0 * np.pi * ph[None, :] + shift[:, None])
                           + 0.1 * np.sin(4.0 * np.pi * ph[None, :]))
    return ModalSet(freqs, np.full(n, 0.02), ph, part)


def inputs(gearset, duration, rate):
    """Return torque (N m) and speed (rad/s) samples on the internal grid."""
    n = int(round(duration * rate))
    t = np.arange(1, n + 1) / rate
    torque = gearset.rating.torque * (1.0 + 0.05 * np.sin(2.0 * np.pi * 30.0 * t))
    rpm = 5000.0 + 2000.0 * t / duration
    return torque, rpm * math.pi / 30.0


def cpu_time(fn, repeat=3):
    """Return the best process time (s) of fn() over repeats and its last result."""
    best, result = math.inf, None
    for _ in range(repeat):
        t0 = time.process_time()
        result = fn()
        best = min(best, time.process_time() - t0)
    return best, result


def run_twin(model, torque, speed, block=None):
    """Run the kernel from the static equilibrium; block: samples per advance call."""
    state = DynamicsState(model)
    state.reset(torque=torque[0], speed=speed[0])
    if block is None:
        return advance(model, state, torque, speed)
    parts = [advance(model, state, torque[i:i + block], speed[i:i + block])
             for i in range(0, torque.size, block)]
    return parts


def kernel_cases(gearset, torque, speed):
    """
    Return {name: (force_dynamic, modal_q)} of both kernels on short cases of the bench.

    The single-stiffness kernel with the smooth ('spline') and the 'linear' participation
    (through the resonance, and with an STE at 800 rpm), the pair kernel with the square
    wave and the ltca table (ModalSet participation and a given per-pair one). A tree's
    outputs saved with --save-outputs are compared with --compare-outputs (a speed change
    must not move them beyond rounding).
    """
    from gear_twin.model.dynamics import with_pairs
    from gear_twin.model.geometry import pair_geometry
    from gear_twin.model.mesh_stiffness import iso_mesh_stiffness
    from gear_twin.model.pairs import square_wave_pairs
    from gear_twin.model.tooth_contact import pair_table

    modes = synthetic_modes()
    linear = ModalSet(modes.frequencies_hz, modes.damping_ratio, modes.phase,
                      modes.participation, 'linear')
    geom = pair_geometry(gearset)
    n = 20000
    i0 = torque.size // 2 - n // 2
    sweep = (torque[i0:i0 + n], speed[i0:i0 + n])
    rated = (np.full(n // 2, gearset.rating.torque), np.full(n // 2, gearset.rating.speed))
    spline_m = build_model(gearset, modal=modes)
    linear_m = build_model(gearset, modal=linear)
    ste_m = build_model(gearset.with_model(transmission_error=(2e-6, 0.5e-6)), modal=linear)
    table = pair_table(gearset, geom)
    rng = np.random.default_rng(3)
    part = rng.uniform(0.05, 0.4, (table.n_slots, table.n_cells, 2, modes.n_modes))
    cases = {'spline_sweep': (spline_m, sweep), 'spline_800rpm': (spline_m, rated),
             'linear_sweep': (linear_m, sweep), 'linear_ste_800rpm': (ste_m, rated),
             'pairs_square_sweep': (with_pairs(spline_m, square_wave_pairs(
                 geom, iso_mesh_stiffness(gearset, geom))), sweep),
             'ltca_sweep': (with_pairs(spline_m, table), sweep),
             'ltca_800rpm': (with_pairs(spline_m, table), rated),
             'ltca_pair_participation_sweep': (with_pairs(spline_m, table, part), sweep)}
    out = {}
    for name, (model, (tq, sp)) in cases.items():
        b = run_twin(model, tq, sp)
        out[name] = (b.force_dynamic, b.modal_q)
    return out


def compare_outputs(path, gearset, torque, speed):
    """Print max |new - old| of force and modal_q per case against the outputs saved at path."""
    old = np.load(path)
    for name, (force, q) in kernel_cases(gearset, torque, speed).items():
        f0, q0 = old[name + '/force'], old[name + '/modal_q']
        print(f'  vs saved outputs {name}: max|dF| {np.max(np.abs(force - f0)):.2e} N'
              f' ({np.max(np.abs(force - f0)) / np.max(np.abs(f0)):.1e} of the peak), max|dq|'
              f' {np.max(np.abs(q - q0)) / np.max(np.abs(q0)):.1e} of the peak')


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--save-outputs', metavar='NPZ', help="save the kernel cases' outputs"
                    ' (force, modal_q) to NPZ and exit')
    ap.add_argument('--compare-outputs', metavar='NPZ', help='print max |new - old| of the'
                    ' kernel cases against outputs saved with --save-outputs')
    args = ap.parse_args(argv)
    gearset = load_gearset(ROOT / 'config' / 'paper_gearset.yaml').with_model(
        backlash=50e-6, stiffness_model='square_wave')
    if args.save_outputs:
        torque, speed = inputs(gearset, 1.0, gearset.model.internal_rate)
        cases = kernel_cases(gearset, torque, speed)
        np.savez(args.save_outputs, **{f'{k}/{w}': v for k, (f, q) in cases.items()
                                       for w, v in (('force', f), ('modal_q', q))})
        print(f'saved {len(cases)} kernel cases to {args.save_outputs}')
        return
    modes = synthetic_modes()
    model = build_model(gearset, modal=modes)
    rate = model.internal_rate
    duration = 1.0
    torque, speed = inputs(gearset, duration, rate)
    print(f'gear pair: m_e = {model.equivalent_mass:.4f} kg, c0 = {model.mean_stiffness:.4e} N/m,'
          f' f_n = {model.natural_frequency_hz:.1f} Hz, zeta = {model.damping_ratio:.3f},'
          f' backlash = {model.backlash * 1e6:.0f} um, {model.n_modes} modes')
    run_twin(model, torque[:10], speed[:10])        # compile (cached on disk afterwards)

    t_twin, block = cpu_time(lambda: run_twin(model, torque, speed))
    rtf = duration / t_twin
    sep = float(np.mean(block.contact == 0))
    back = float(np.mean(block.contact == -1))
    n_events = int(np.count_nonzero(np.diff(block.contact)))
    print(f'gear_twin: {t_twin * 1e3:.1f} ms CPU for {duration:g} s at {rate / 1e3:g} kHz'
          f' (RTF {rtf:.1f}); separated {sep * 100:.1f} % of samples, back flank'
          f' {back * 100:.2f} %, {n_events} contact changes; K_max ='
          f' {block.dynamic_factor.max():.3f}')

    # What bounds the real-time factor: the same case without modes, and at the paper's
    # operating point (800 rpm, nominal torque: no contact loss).
    bare = build_model(gearset)
    t_bare, _ = cpu_time(lambda: run_twin(bare, torque, speed))
    paper_t = np.full(torque.size, gearset.rating.torque)
    paper_w = np.full(torque.size, gearset.rating.speed)
    t_paper, _ = cpu_time(lambda: run_twin(model, paper_t, paper_w))
    t_paper_bare, _ = cpu_time(lambda: run_twin(bare, paper_t, paper_w))
    print(f'  mesh only (no modes): RTF {duration / t_bare:.1f};'
          f' modal part {(t_twin - t_bare) / torque.size * 1e9:.0f} ns/step for'
          f' {model.n_modes} modes')
    print(f'  paper operating point 800 rpm: RTF {duration / t_paper:.1f} with 20 modes,'
          f' {duration / t_paper_bare:.1f} mesh only')
    small = run_twin(model, torque[:20000], speed[:20000], block=500)
    big = run_twin(model, torque[:20000], speed[:20000])
    diff = max(np.max(np.abs(np.concatenate([p.force_dynamic for p in small])
                             - big.force_dynamic)),
               np.max(np.abs(np.concatenate([p.modal_q for p in small]) - big.modal_q)))
    print(f'  blocks of 500 vs one block (0.4 s): max abs difference {diff:.3g}')
    if args.compare_outputs:
        compare_outputs(args.compare_outputs, gearset, torque, speed)

    state = DynamicsState(model)
    state.reset(torque=torque[0], speed=speed[0])
    t0 = time.perf_counter()
    c0 = time.process_time()
    ref = solve_reference(model, state, torque, speed, method='DOP853', rtol=1e-10)
    t_ref = time.process_time() - c0
    wall_ref = time.perf_counter() - t0
    print(f'solve_ivp DOP853 rtol 1e-10: {t_ref:.1f} s CPU ({wall_ref:.1f} s wall),'
          f' {ref["n_rhs"]} RHS evaluations')
    errs = {}
    for key in ('deflection', 'force_dynamic'):
        a, b = getattr(block, key), ref[key]
        errs[key] = float(np.max(np.abs(a - b)) / np.max(np.abs(b)))
    qa, qb = block.modal_q, ref['modal_q']
    per_mode = np.max(np.abs(qa - qb), axis=0) / np.max(np.abs(qb), axis=0)
    errs['modal_q (worst mode)'] = float(per_mode.max())
    mismatch = int(np.count_nonzero(block.contact != ref['contact']))
    for key, val in errs.items():
        print(f'  rel. peak error {key}: {val:.2e}')
    print(f'  contact state mismatches: {mismatch} of {block.contact.size} samples')
    if mismatch:
        i = int(np.flatnonzero(block.contact != ref['contact'])[0])
        w = slice(max(i - 3, 0), i + 4)
        print(f'  first mismatch at t = {block.t[i]:.6f} s: gear_twin contact'
              f' {block.contact[w].tolist()} reference {ref["contact"][w].tolist()}; deflection'
              f' {np.round(block.deflection[w] * 1e9, 3).tolist()} nm')
        err_before = np.max(np.abs(block.force_dynamic[:i] - ref['force_dynamic'][:i])) / \
            np.max(np.abs(ref['force_dynamic']))
        print(f'  rel. peak force error before it: {err_before:.2e}')
    rel_err = max(errs.values())
    # How accurate is the rtol 1e-10 reference itself on this impacting trajectory? The mesh
    # equation does not depend on the (one-way driven) modes, so compare mesh-only solutions
    # at rtol 1e-10 and 1e-12.
    bare_state = DynamicsState(bare)
    bare_state.reset(torque=torque[0], speed=speed[0])
    fine = solve_reference(bare, bare_state, torque, speed, method='DOP853', rtol=1e-12)
    scale = np.max(np.abs(fine['force_dynamic']))
    own = np.max(np.abs(ref['force_dynamic'] - fine['force_dynamic'])) / scale
    ours = np.max(np.abs(block.force_dynamic - fine['force_dynamic'])) / scale
    print(f'  reference accuracy: rtol 1e-10 vs rtol 1e-12 force {own:.2e};'
          f' gear_twin vs rtol 1e-12 force {ours:.2e}')
    speedup = t_ref / t_twin
    pairs = pair_model_section(gearset, model, torque, speed, block, t_twin, duration)
    print(f'dynamics: speedup_vs_solve_ivp={speedup:.0f} rel_err_peak={rel_err:.2e}'
          f' rtf_50khz_20modes={rtf:.1f} rtf_pairs_square={pairs["rtf_square"]:.1f}'
          f' rtf_ltca={pairs["rtf_ltca"]:.1f} rtf_ltca_800rpm={pairs["rtf_ltca_800"]:.1f}'
          f' pairs_rel_err={pairs["rel_err"]:.2e}')


def pair_model_section(gearset, model, torque, speed, block, t_twin, duration):
    """
    Run the pair model (F = sum k_j max(0, delta - r_j)) on the same case.

    (1) the square wave as a PairTable through the pair kernel against the single-stiffness
    kernel (same model: the difference is rounding and the modal quadrature's cut points);
    (2) the loaded-tooth-contact table of the gear set (tooth_contact.pair_table, analytic
    compliance, design relief) at the bench's speeds and at 800 rpm: its cost is set by the
    table cells a step crosses (each is a piece with its own modal quadrature); (3) the pair
    kernel against solve_ivp on the ltca table (solve_pair_reference), 20 ms of the case, and
    the reference's own error there (rtol 1e-10 against 1e-12).
    """
    from gear_twin.model.dynamics import with_pairs
    from gear_twin.model.geometry import pair_geometry
    from gear_twin.model.mesh_stiffness import iso_mesh_stiffness
    from gear_twin.model.pairs import square_wave_pairs
    from gear_twin.model.reference import solve_pair_reference
    from gear_twin.model.tooth_contact import pair_table

    geom = pair_geometry(gearset)
    square = with_pairs(model, square_wave_pairs(geom, iso_mesh_stiffness(gearset, geom)))
    run_twin(square, torque[:10], speed[:10])
    t_sq, b_sq = cpu_time(lambda: run_twin(square, torque, speed))
    diff = float(np.max(np.abs(b_sq.force_dynamic - block.force_dynamic))
                 / np.max(np.abs(block.force_dynamic)))
    print(f'pair kernel, square wave as a PairTable: RTF {duration / t_sq:.1f}'
          f' ({t_sq / t_twin:.2f}x the single-stiffness kernel); force vs that kernel'
          f' {diff:.1e} of the peak')
    table = pair_table(gearset, geom)
    ltca = with_pairs(model, table)
    t_l, b_l = cpu_time(lambda: run_twin(ltca, torque, speed))
    paper_t = np.full(torque.size, gearset.rating.torque)
    paper_w = np.full(torque.size, gearset.rating.speed)
    t_l8, b_l8 = cpu_time(lambda: run_twin(ltca, paper_t, paper_w))
    f_mesh = speed * model.pinion_teeth / (2.0 * np.pi)
    crossed = float(np.mean(f_mesh) * model.dt * table.n_cells)
    crossed8 = float(gearset.rating.speed * model.pinion_teeth / (2.0 * np.pi) * model.dt
                     * table.n_cells)
    print(f'pair kernel, ltca table ({table.n_slots} slots, {table.n_cells} cells,'
          f' {table.n_cycles} cycles): RTF {duration / t_l:.1f} here ({crossed:.1f} cells'
          f' crossed per step), {duration / t_l8:.1f} at 800 rpm ({crossed8:.2f} per step);'
          f' K_max {b_l.dynamic_factor.max():.3f} here, {b_l8.dynamic_factor.max():.3f} at'
          f' 800 rpm rated torque')
    n = int(round(0.02 / model.dt))
    i0 = torque.size // 2
    st = DynamicsState(ltca)
    st.reset(torque=torque[i0], speed=speed[i0])
    mine = advance(ltca, st, torque[i0:i0 + n], speed[i0:i0 + n])
    st = DynamicsState(ltca)
    st.reset(torque=torque[i0], speed=speed[i0])
    c0 = time.process_time()
    ref = solve_pair_reference(ltca, st, torque[i0:i0 + n], speed[i0:i0 + n])
    t_ref = time.process_time() - c0
    errs = [np.max(np.abs(mine.force_dynamic - ref['force_dynamic']))
            / np.max(np.abs(ref['force_dynamic'])),
            np.max(np.abs(mine.pair_force - ref['pair_force']))
            / np.max(np.abs(ref['force_dynamic'])),
            np.max(np.abs(mine.modal_q - ref['modal_q'])) / np.max(np.abs(ref['modal_q']))]
    print(f'  vs solve_pair_reference (DOP853 rtol 1e-10, {n} steps, {t_ref:.1f} s CPU):'
          f' force {errs[0]:.1e}, pair forces {errs[1]:.1e}, modal q {errs[2]:.1e};'
          f' contact mismatches {int(np.count_nonzero(mine.contact != ref["contact"]))}')
    # The reference's own error on this impacting case (rtol 1e-10 against 1e-12), and the
    # kernel against the tighter one: what of pairs_rel_err is the reference's.
    st = DynamicsState(ltca)
    st.reset(torque=torque[i0], speed=speed[i0])
    fine = solve_pair_reference(ltca, st, torque[i0:i0 + n], speed[i0:i0 + n], rtol=1e-12)
    peak = np.max(np.abs(fine['force_dynamic']))
    own = np.max(np.abs(ref['force_dynamic'] - fine['force_dynamic'])) / peak
    tight = max(np.max(np.abs(mine.force_dynamic - fine['force_dynamic'])) / peak,
                np.max(np.abs(mine.pair_force - fine['pair_force'])) / peak,
                np.max(np.abs(mine.modal_q - fine['modal_q'])) / np.max(np.abs(fine['modal_q'])))
    print(f'  reference accuracy: rtol 1e-10 vs rtol 1e-12 force {own:.2e}; the kernel vs rtol'
          f' 1e-12 {tight:.2e} (force, pair forces, modal q)')
    return {'rtf_square': duration / t_sq, 'rtf_ltca': duration / t_l,
            'rtf_ltca_800': duration / t_l8, 'rel_err': float(max(errs))}


if __name__ == '__main__':
    main()
