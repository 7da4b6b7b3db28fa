"""
Benchmark of Twin.advance_windows against Twin.advance + windows.window_values.

The node's case: 1 ms output windows of 50 internal steps (50 kHz), the synthetic 20-mode basis
of bench/node.py, rated torque and speed. Each variant runs from the same state in its own twin;
timings are the best of several repeats (per window, microseconds), for k = 1 and k = 20 windows
per call, a noisy measured speed, and where the time goes (the three compiled calls alone;
dynamics._kernel is the floor). These run the square-wave stiffness (the compiled 2-pair
pipeline is its subject). The gear set's default stiffness model (``ltca``: the loaded tooth
contact, a pair model) takes the Python path in advance_windows (advance + window_values); it is
timed in the same run beside the square wave, k = 1 and k = 20. Last line:
``twin_fast: us_per_window=<a> us_per_window_slow=<b> speedup=<c> modes=20
us_per_window_ltca=<d> us_per_window_ltca_k20=<e> ltca_vs_square=<d/a>``.
"""

import argparse
import importlib.util
from pathlib import Path
import sys
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _synthetic_basis(gs, n_modes):
    path = ROOT / 'bench' / 'node.py'
    spec = importlib.util.spec_from_file_location('gear_twin_bench_node', path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.synthetic_basis(gs, n_modes)


def _best(fn, calls, repeats):
    """Return the best mean seconds per call of fn over repeats runs of calls calls."""
    for _ in range(max(calls // 10, 5)):
        fn()
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


def main(argv=None):
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--modes', type=int, default=20)
    ap.add_argument('--window', type=int, default=50, help='internal steps per window')
    ap.add_argument('--calls', type=int, default=2000, help='calls per repeat (k = 1)')
    ap.add_argument('--repeats', type=int, default=7)
    args = ap.parse_args(argv)

    from gear_twin.model import dynamics
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
    from gear_twin.twin.twin import Twin
    from gear_twin.twin.windows import window_values

    gs_default = load_gearset(default_gearset_path())
    gs = gs_default.with_model(stiffness_model='square_wave')   # the compiled pipeline's case
    basis = _synthetic_basis(gs, args.modes)
    m = args.window
    rows = {}
    for k in (1, 20):
        n = k * m
        torque, speed = np.full(n, gs.rating.torque), np.full(n, gs.rating.speed)
        slow, fast = Twin(gs, basis), Twin(gs, basis)
        for t in (slow, fast):
            t.reset(torque=gs.rating.torque)
        check = fast.advance_windows(torque, speed, m).values
        assert np.array_equal(check, window_values(slow.advance(torque, speed), k))
        calls = max(args.calls // k, 20)
        t_slow = _best(lambda: window_values(slow.advance(torque, speed), k), max(calls // 4, 10),
                       args.repeats)
        t_fast = _best(lambda: fast.advance_windows(torque, speed, m), calls, args.repeats)
        rows[k] = (t_slow / k * 1e6, t_fast / k * 1e6)
        print(f'k={k:2d} windows/call ({n} steps, {fast.model.n_modes} modes): '
              f'advance+window_values {rows[k][0]:7.1f} us/window   '
              f'advance_windows {rows[k][1]:6.1f} us/window   x{rows[k][0] / rows[k][1]:.1f}')
    # A measured speed: noisy, so the mean speed (and the resonance texts) change every block.
    rng = np.random.default_rng(1)
    n_noisy = 4000
    tq = [np.full(m, gs.rating.torque) for _ in range(n_noisy)]
    sp = [gs.rating.speed * (1.0 + 1e-3 * rng.standard_normal(m)) for _ in range(n_noisy)]
    slow, fast = Twin(gs, basis), Twin(gs, basis)
    for t in (slow, fast):
        t.reset(torque=gs.rating.torque)
    noisy = []
    for tw, call, count in ((slow, lambda i: window_values(slow.advance(tq[i], sp[i]), 1),
                             n_noisy // 4),
                            (fast, lambda i: fast.advance_windows(tq[i], sp[i], m), n_noisy)):
        for i in range(50):
            call(i)
        t0 = time.perf_counter()
        for i in range(count):
            call(i)
        noisy.append((time.perf_counter() - t0) / count * 1e6)
    print(f'noisy speed (1e-3), k=1: advance+window_values {noisy[0]:7.1f} us/window   '
          f'advance_windows {noisy[1]:6.1f} us/window   x{noisy[0] / noisy[1]:.1f}'
          f'   active: {len(fast.active_warnings)} resonance warnings')
    # Where the fast path's time goes (k = 1): its three compiled calls, timed alone.
    ref = Twin(gs, basis)
    ref.reset(torque=gs.rating.torque)
    one_t, one_s = np.full(m, gs.rating.torque), np.full(m, gs.rating.speed)
    ref.advance_windows(one_t, one_s, m)
    fp = ref._fast
    kargs = fp.kargs              # exactly what advance passes dynamics._kernel
    kargs[27], kargs[28] = one_t, one_s
    st0, er0, ei0 = ref.state._st.copy(), ref.state._er.copy(), ref.state._ei.copy()

    def restore():
        ref.state._st[:] = st0
        ref.state._er[:] = er0
        ref.state._ei[:] = ei0

    def kernel():
        restore()
        fp.kernel(*kargs)
    t_restore = _best(restore, args.calls, args.repeats) * 1e6
    t_kernel = _best(kernel, args.calls, args.repeats) * 1e6 - t_restore
    t_disp = _best(lambda: (restore(), dynamics._kernel(*kargs)), args.calls,
                   args.repeats) * 1e6 - t_restore
    t_check = _best(lambda: fp.check(one_t, one_s, fp.st, fp.block), args.calls,
                    args.repeats) * 1e6
    vals = np.empty((1, 14, 4))
    lw, cw = np.empty(1, dtype=np.bool_), np.empty(1, dtype=np.bool_)
    t_post = _best(lambda: fp.post(fp.ws, one_t, one_s, m, vals, lw, cw, 0, 0.1, 4),
                   args.calls, args.repeats) * 1e6
    print(f'breakdown (k=1): input check {t_check:.1f} us, dynamics._kernel {t_kernel:.1f} us'
          f' (through its dispatcher: {t_disp:.1f} us), stress + teeth + fatigue + windows'
          f' pipeline {t_post:.1f} us, Python rest'
          f' {rows[1][1] - t_check - t_kernel - t_post:.1f} us')
    # The default stiffness model of the gear set (ltca, a pair model) through advance_windows.
    lt = {}
    for k in (1, 20):
        n = k * m
        torque, speed = np.full(n, gs.rating.torque), np.full(n, gs.rating.speed)
        twin, ref = Twin(gs_default, basis), Twin(gs_default, basis)
        for t in (twin, ref):
            t.reset(torque=gs.rating.torque)
        check = twin.advance_windows(torque, speed, m).values
        assert np.array_equal(check, window_values(ref.advance(torque, speed), k))
        lt[k] = _best(lambda: twin.advance_windows(torque, speed, m),
                      max(args.calls // (4 * k), 10), args.repeats) / k * 1e6
    cells = twin.model.pairs.n_cells
    print(f'default stiffness model {gs_default.model.stiffness_model!r} ({cells} cells):'
          f' advance_windows k=1 {lt[1]:.1f} us/window, k=20 {lt[20]:.1f} us/window'
          f' (square wave k=1 {rows[1][1]:.1f}); a 1 ms window of real time is 1000 us')
    slow_us, fast_us = rows[1]
    print(f'twin_fast: us_per_window={fast_us:.1f} us_per_window_slow={slow_us:.1f}'
          f' speedup={slow_us / fast_us:.2f} modes={args.modes}'
          f' us_per_window_ltca={lt[1]:.1f} us_per_window_ltca_k20={lt[20]:.1f}'
          f' ltca_vs_square={lt[1] / fast_us:.2f}')


if __name__ == '__main__':
    main()
