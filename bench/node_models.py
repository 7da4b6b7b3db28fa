"""
Benchmark: the twin node's CPU per stiffness model (and per tree), measured side by side.

The node's CPU share at 1 kHz input moves by several points of a core from one run to the next on
this shared 2-core machine (load, the other core's work, the VM's own slowness right after a
wake-up), so figures taken in different runs (or days) cannot be compared. This bench measures
the variants in ONE driver process, alternating them round by round, and reports medians:

1. Twin process CPU (as bench/node.py trial 2: ``python -m gear_twin.cli.node`` fed torque +
   speed at 1 kHz by this process, its ``mesh_force`` taken here, reliable; 20 modes, 50 kHz,
   compute_block 0): the process's user + system time over wall time, and the share of its main
   (Python) thread, the rest being the middleware's threads. Each variant is a tree (a checkout
   of gear_twin: this one by default, ``--variant LABEL=PATH[:MODEL]`` for others, e.g. an
   older commit exported with ``git archive``) and a stiffness model (``MODEL``: ``ltca``,
   ``square_wave``, ...; empty: the gear set's own default); the gear set is the tree's
   ``config/paper_gearset.yaml`` with ``model.stiffness_model`` set.
2. In-process split (this checkout, each model): a TwinNode in this process fed over DDS at
   1 kHz (bench/node.py trial 1); its own counters say what the input callbacks cost
   (``compute``) and how much of that is ``Twin.advance_windows`` (``core``), per second of
   wall time, at the node's real cadence (cold caches after every wake-up: the core costs ~2x
   its hot back-to-back time of bench/twin_fast.py there).

3. The node path hot, per function (this checkout, each model): a TwinNode in this process fed
   directly (its input decoding, ``_ingest_stamped``, and ``_process``, 1 ms apart in stamps,
   back to back in time; no DDS input, its outputs published to no subscriber): the wall time
   per 1 ms window (best of --repeats, the models alternating), split into
   ``Twin.advance_windows`` (the core, by the node's own clock on it) and the rest (the node
   layer), and a cProfile of the same loop: the functions whose own time per window differs
   most between the models.

Without ``--basis`` the synthetic 20-mode basis of bench/node.py (timing only) is used, made by
each tree's own bench/node.py. Last line (default variants ``ltca`` and ``square_wave`` of this
checkout): ``node_models: cpu_pct_ltca=<a> cpu_pct_square_wave=<b> cpu_ratio=<a/b>
main_thread_pct_ltca=<c> main_thread_pct_square_wave=<d> compute_pct_ltca=<e>
compute_pct_square_wave=<f> core_pct_ltca=<g> core_pct_square_wave=<h> path_us_ltca=<i>
path_us_square_wave=<j> node_layer_us_ltca=<k> node_layer_us_square_wave=<l>``.
"""

import argparse
import importlib.util
import math
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# Run by a child interpreter with PYTHONPATH = the tree: that tree's synthetic basis and default
# gear set, whatever its module layout (gear_twin.model.* since 2026-12-17, gear_twin.* before).
_MAKE_BASIS = """
import importlib.util, os, sys
root, out = sys.argv[1], sys.argv[2]
path = os.path.join(root, 'bench', 'node.py')
spec = importlib.util.spec_from_file_location('tree_bench_node', path)
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
try:
    from gear_twin.fe.basis import save_basis
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
except ImportError:
    from gear_twin.basis import save_basis
    from gear_twin.params import load_gearset
    from gear_twin.resources import default_gearset_path
gs = load_gearset(default_gearset_path())
save_basis(out, mod.synthetic_basis(gs, gs.model.n_modes))
"""


def _bench_node():
    """Return bench/node.py of this checkout as a module (its Probe, Encoder, pace, ...)."""
    path = ROOT / 'bench' / 'node.py'
    spec = importlib.util.spec_from_file_location('gear_twin_bench_node', path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def gearset_with_model(tree, model, folder):
    """
    Return the path of tree's paper gear-set YAML with model.stiffness_model = model.

    model empty: the file itself (its own default). Raises ValueError if the file has no
    ``model`` section to set it in.
    """
    import yaml
    src = Path(tree) / 'config' / 'paper_gearset.yaml'
    if not model:
        return str(src)
    data = yaml.safe_load(src.read_text())
    if not isinstance(data.get('model'), dict):
        raise ValueError(f'{src}: no model section to set stiffness_model = {model!r} in')
    data['model']['stiffness_model'] = model
    out = Path(folder) / f'{Path(tree).name}_{model}.yaml'
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return str(out)


def node_module(tree):
    """Return the node's module in tree: gear_twin.cli.node, or gear_twin.node (before 12-17)."""
    if (Path(tree) / 'gear_twin' / 'cli' / 'node.py').exists():
        return 'gear_twin.cli.node'
    if (Path(tree) / 'gear_twin' / 'node.py').exists():
        return 'gear_twin.node'
    raise ValueError(f'--variant: {tree} has neither gear_twin/cli/node.py nor gear_twin/node.py')


def parse_variant(spec):
    """Return (label, tree, model) of ``LABEL=PATH[:MODEL]``; ValueError names the fix."""
    label, sep, rest = spec.partition('=')
    tree, _, model = rest.partition(':')
    if not sep or not label or not tree:
        raise ValueError(f'--variant {spec!r}: expected LABEL=PATH[:MODEL], e.g.'
                         ' main_ltca=/work/main:ltca')
    if not Path(tree).is_dir():
        raise ValueError(f'--variant {spec!r}: {tree} is not a directory (a gear_twin checkout)')
    return label, str(Path(tree).resolve()), model


def drive_twin_process(bn, ctx, cmd, tree, env, duration, rated):
    """
    Start cmd (a twin process in tree), feed it 1 kHz; return (cpu, main-thread cpu, windows).

    CPU as fractions of one core over duration s of steady input, after the first output
    (kernels loaded or compiled) and 1 s more of warm-up; windows: mesh_force received then.
    """
    import psutil
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    proc = subprocess.Popen(cmd, env=dict(env, PYTHONPATH=tree), cwd=tree)
    node = rclpy.create_node('bench_models', context=ctx)
    probe = bn.Probe(node, '/xp', record=False)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    halt = bn.spin_thread(ex)
    enc = bn.Encoder()

    def send(k, s):
        probe.send(enc, s, rated.torque, rated.speed)
    try:
        if not bn.wait_matched(probe, timeout=30.0):
            raise RuntimeError(f'twin process of {tree} did not subscribe within 30 s')
        p = psutil.Process(proc.pid)
        end = time.monotonic() + 300.0
        while probe.count == 0:             # kernels loading (or compiling in a fresh tree)
            if time.monotonic() > end or proc.poll() is not None:
                raise RuntimeError(f'twin process of {tree} gave no output'
                                   f' (exit code {proc.poll()})')
            bn.pace(0.2, 1000.0, send)
        bn.pace(1.0, 1000.0, send)
        main0, c0, w0, n0 = _main_thread(p), p.cpu_times(), time.monotonic(), probe.count
        bn.pace(duration, 1000.0, send)
        main1, c1, w1, n1 = _main_thread(p), p.cpu_times(), time.monotonic(), probe.count
    finally:
        bn.stop_twin_process(halt, node, proc)
    wall = w1 - w0
    return ((c1.user + c1.system - c0.user - c0.system) / wall, (main1 - main0) / wall, n1 - n0)


def _main_thread(p):
    """Return the CPU seconds of process p's main thread (thread id = pid)."""
    for t in p.threads():
        if t.id == p.pid:
            return t.user_time + t.system_time
    raise RuntimeError(f'process {p.pid} has no main thread listed')


def _inputs(enc, rated, k0, n):
    """Return the encoded torque and speed messages of the 1 ms samples k0 .. k0 + n - 1."""
    out = []
    for k in range(k0, k0 + n):
        stamp = 1_000_000_000_000 + k * 1_000_000
        out.append((k, stamp, enc.encode(stamp, rated.torque), enc.encode(stamp, rated.speed)))
    return out


def _feed(twin, inputs, t0):
    """Feed twin the encoded samples directly (decode, ingest, process); return the next k."""
    from geometry_msgs.msg import TwistStamped, WrenchStamped
    ingest, process = twin._ingest_stamped, twin._process
    torque, speed = twin._sync.torque, twin._sync.speed
    for k, stamp, b_torque, b_speed in inputs:
        now = t0 + k * 1e-3
        ingest(b_torque, torque, WrenchStamped, now, stamp)
        ingest(b_speed, speed, TwistStamped, now, stamp)
        process(now)
    return inputs[-1][0] + 1


def node_path_profile(bn, ctx, basis, gearsets, rated, windows=3000, repeats=5):
    """
    Return {model: (us per window, us of it in Twin.advance_windows, {function: own us})}.

    gearsets: {model: gear-set YAML}. Each model's TwinNode is fed directly (see the module
    doc, part 3); the wall time and the node's own clock on Twin.advance_windows
    (``_stat_core``, perf_counter around the call) are those of the fastest of repeats runs of
    windows windows, the models alternating, no profiler; the own times per function come from
    one more cProfile run of windows windows per model (its overhead falls mostly on the Python
    functions, so they add up to more than the wall time).
    """
    import cProfile
    import pstats
    from rclpy.parameter import Parameter
    from gear_twin.ros.node import TwinNode
    enc = bn.Encoder()
    t0 = time.monotonic()
    twins = {m: TwinNode(context=ctx, namespace=f'/prof_{m}', parameter_overrides=[
        Parameter('basis_file', value=basis), Parameter('gearset_config', value=g)])
        for m, g in gearsets.items()}
    k = {m: _feed(tw, _inputs(enc, rated, 0, 500), t0) for m, tw in twins.items()}
    best = dict.fromkeys(twins, (math.inf, math.inf))
    out = {}
    try:
        for _ in range(repeats):
            for m, tw in twins.items():
                batch = _inputs(enc, rated, k[m], windows)
                core0 = tw._stat_core         # the node's own clock on advance_windows
                a = time.perf_counter()
                k[m] = _feed(tw, batch, t0)
                wall = time.perf_counter() - a
                best[m] = min(best[m], (wall / windows, (tw._stat_core - core0) / windows))
        for m, tw in twins.items():
            before = tw._windows_out
            batch = _inputs(enc, rated, k[m], windows)
            prof = cProfile.Profile()
            prof.enable()
            k[m] = _feed(tw, batch, t0)
            prof.disable()
            if tw._windows_out - before != windows:
                raise RuntimeError(f'node path profile ({m}): {tw._windows_out - before} windows'
                                   f' published of {windows}')
            stats = pstats.Stats(prof).stats
            own = {}
            for (file, line, name), v in stats.items():
                if name == '_feed' or 'disable' in name:
                    continue        # the bench's own loop
                key = name if file == '~' else f'{Path(file).name}:{name}'
                own[key] = own.get(key, 0.0) + v[2] / windows * 1e6
            out[m] = (best[m][0] * 1e6, best[m][1] * 1e6, own)
    finally:
        for tw in twins.values():
            tw.destroy_node()
    return out


def main():
    """Run the benchmark and print the summary line."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--basis', default='', help='modal basis .npz (default: synthetic 20 modes)')
    ap.add_argument('--duration', type=float, default=5.0, help='seconds per measurement')
    ap.add_argument('--rounds', type=int, default=3, help='rounds over all variants (medians)')
    ap.add_argument('--variant', action='append', default=[],
                    help='LABEL=PATH[:MODEL]: also the twin process of the checkout PATH with'
                    ' stiffness model MODEL (empty: its gear set default); repeatable')
    ap.add_argument('--no-in-process', action='store_true', help='skip part 2')
    ap.add_argument('--windows', type=int, default=3000,
                    help='windows per run of the hot node-path profile (part 3)')
    ap.add_argument('--repeats', type=int, default=5, help='runs of part 3 (best of)')
    opts = ap.parse_args()
    if opts.rounds < 1 or opts.duration <= 1.0 or opts.windows < 100 or opts.repeats < 1:
        ap.error('--rounds and --repeats must be >= 1, --duration > 1 s, --windows >= 100')
    try:
        extra = [parse_variant(v) for v in opts.variant]
    except ValueError as exc:
        ap.error(str(exc))
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
    bn = _bench_node()
    gs = load_gearset(default_gearset_path())
    rated = gs.rating
    tmp = tempfile.TemporaryDirectory()
    here = str(ROOT)
    variants = [('ltca', here, 'ltca'), ('square_wave', here, 'square_wave')] + extra
    runs = []
    for label, tree, model in variants:
        basis = opts.basis
        if not basis:
            basis = os.path.join(tmp.name, f'{label}.npz')
            subprocess.run([sys.executable, '-c', _MAKE_BASIS, tree, basis], check=True,
                           cwd=tree, env=dict(os.environ, PYTHONPATH=tree))
        gfile = gearset_with_model(tree, model, tmp.name)
        runs.append((label, tree, [
            sys.executable, '-m', node_module(tree), '--ros-args', '-r', '__ns:=/xp', '-p',
            f'basis_file:={basis}', '-p', f'gearset_config:={gfile}', '-p',
            'compute_block:=0.0', '--log-level', 'warn', '--', '--executor', 'twin']))
    domain = 200 + os.getpid() % 30
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    cpu = {label: [] for label, _, _ in runs}
    main_cpu = {label: [] for label, _, _ in runs}
    split = {m: [] for m in ('ltca', 'square_wave')}
    print(f'twin process CPU at 1 kHz input, {opts.rounds} rounds of {len(runs)} variants'
          f' ({opts.duration:g} s each), alternating:', flush=True)
    try:
        for r in range(opts.rounds):
            for label, tree, cmd in runs:
                c, mc, n = drive_twin_process(bn, ctx, cmd, tree, env, opts.duration, rated)
                cpu[label].append(c)
                main_cpu[label].append(mc)
                print(f'  round {r + 1} {label:>12s}: {c * 100:5.1f} % of one core, main thread'
                      f' {mc * 100:5.1f} %, {n} windows; load average'
                      f' {os.getloadavg()[0]:.2f}', flush=True)
            if opts.no_in_process:
                continue
            basis = opts.basis or os.path.join(tmp.name, 'ltca.npz')
            for m in split:
                gfile = gearset_with_model(here, m, tmp.name)
                _, st = bn.in_process(ctx, basis, opts.duration,
                                      [Parameter('gearset_config', value=gfile)])
                split[m].append((st['compute_s_per_s'], st['core_s_per_s']))
                print(f'  round {r + 1} in-process {m:>12s}: input callbacks'
                      f' {st["compute_s_per_s"] * 100:5.1f} % of a core, of which'
                      f' Twin.advance_windows {st["core_s_per_s"] * 100:5.1f} %', flush=True)
        basis = opts.basis or os.path.join(tmp.name, 'ltca.npz')
        path = node_path_profile(bn, ctx, basis, {m: gearset_with_model(here, m, tmp.name)
                                                  for m in split}, rated, opts.windows,
                                 opts.repeats)
    finally:
        rclpy.shutdown(context=ctx)
        tmp.cleanup()
    med = {k: float(np.median(v)) * 100 for k, v in cpu.items()}
    mmed = {k: float(np.median(v)) * 100 for k, v in main_cpu.items()}
    for label, _, _ in runs:
        print(f'{label:>12s}: twin process {med[label]:.1f} % (main thread {mmed[label]:.1f} %)'
              f' median of {", ".join(f"{c * 100:.1f}" for c in sorted(cpu[label]))} %')
    comp = {m: float(np.median([s[0] for s in v])) * 100 if v else float('nan')
            for m, v in split.items()}
    core = {m: float(np.median([s[1] for s in v])) * 100 if v else float('nan')
            for m, v in split.items()}
    print(f'node path hot, fed directly ({opts.windows} windows, best of {opts.repeats}; load'
          f' average {os.getloadavg()[0]:.2f}), us per 1 ms window:')
    layer = {}
    for m, (us, core_us, own) in path.items():
        layer[m] = us - core_us
        print(f'  {m:>12s}: {us:6.1f} us, of which Twin.advance_windows {core_us:6.1f} us and the'
              f' node layer {layer[m]:6.1f} us')
    own_l, own_s = path['ltca'][2], path['square_wave'][2]
    names = sorted(set(own_l) | set(own_s),
                   key=lambda n: -abs(own_l.get(n, 0.0) - own_s.get(n, 0.0)))
    print('  own time per window (cProfile), ltca / square_wave, largest differences first:')
    for n in names[:12]:
        print(f'    {n:<48s} {own_l.get(n, 0.0):7.2f} / {own_s.get(n, 0.0):7.2f} us')
    print(f'node_models: cpu_pct_ltca={med["ltca"]:.1f}'
          f' cpu_pct_square_wave={med["square_wave"]:.1f}'
          f' cpu_ratio={med["ltca"] / med["square_wave"]:.3f}'
          f' main_thread_pct_ltca={mmed["ltca"]:.1f}'
          f' main_thread_pct_square_wave={mmed["square_wave"]:.1f}'
          f' compute_pct_ltca={comp["ltca"]:.1f}'
          f' compute_pct_square_wave={comp["square_wave"]:.1f}'
          f' core_pct_ltca={core["ltca"]:.1f} core_pct_square_wave={core["square_wave"]:.1f}'
          f' path_us_ltca={path["ltca"][0]:.1f} path_us_square_wave={path["square_wave"][0]:.1f}'
          f' node_layer_us_ltca={layer["ltca"]:.1f}'
          f' node_layer_us_square_wave={layer["square_wave"]:.1f}')


if __name__ == '__main__':
    main()
