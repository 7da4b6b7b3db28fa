"""
The ``make demo`` job: the twin on the built-in gear set, end to end, into one output folder.

Steps: precompute (or reuse, cached by the FE hash) the modal basis of the gear set; generate a
drive cycle (run-up to rated speed, rated power with torque ripple, a load step, a slow speed sweep
through the mesh resonance) and record it as an input bag; run the live node on it in real time for
a short stretch (two processes: ``gear_twin_node`` recording its own bag, and ``gear_twin_replay
--paced`` publishing the input bag); replay the whole cycle through the twin as fast as possible
into an output bag and a rerun recording; write a PNG summary; print the paper's numbers beside the
twin's and the ISO 6336 cross-check.
"""

import argparse
import math
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import threading
import time

from gear_twin.model.params import ConfigError, load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.twin.kernels import TYPICAL_COLD_S
import numpy as np

#: The paper's first four eigenfrequencies (Hz), Figs. 4-7.
PAPER_MODES_HZ = (1631.48, 1650.80, 1755.15, 1849.75)
#: Steady stretch of the drive cycle's hold at rated power (fractions of its duration): the
#: default CyclePhases hold runs from 0.2 to 0.45; its first 0.05 is left to settle.
HOLD = (0.25, 0.45)
#: Longest wait for the live node to say it is ready (s): a cold numba cache compiles ~60 s.
READY_TIMEOUT_S = 600.0
#: After the node is ready: time for DDS discovery before the first paced sample (s).
DISCOVERY_S = 1.5


class StageError(RuntimeError):
    """A demo stage failed: the message says which stage and why."""


_STAGE = ['set-up']


def _step(text):
    _STAGE[0] = text.split(' ', 1)[0] + ' (' + text.split(' ', 1)[-1].split(',')[0] + ')'
    print(f'\n== {text}', flush=True)


def _basis(gearset, config, out_dir, cache_dir, preset):
    """Precompute (or reuse from the cache) the modal basis; return (path, ModalBasis)."""
    from gear_twin.fe.basis import fe_hash, load_basis
    from gear_twin.cli.precompute import main as precompute

    path = Path(cache_dir) / f'basis_{fe_hash(gearset, preset, 2)}.npz'
    path.parent.mkdir(parents=True, exist_ok=True)
    rc = precompute(['--config', str(config), '--out', str(path), '--preset', preset])
    if rc != 0:
        raise RuntimeError(f'gear_twin_precompute failed with exit code {rc}')
    shutil.copy2(path, Path(out_dir) / 'basis.npz')
    return path, load_basis(path, gearset=gearset, preset=preset, order=2, config=str(config))


def _write_input_bag(directory, t, torque, speed, speed_every=1):
    """Record the drive cycle as a rosbag2 MCAP bag of torque and speed messages."""
    from gear_twin.bag import BagRecorder
    from geometry_msgs.msg import TwistStamped, WrenchStamped
    from rclpy.qos import qos_profile_sensor_data
    from rclpy.serialization import serialize_message

    rec = BagRecorder(directory)
    rec.add_topic('/torque', 'geometry_msgs/msg/WrenchStamped', qos_profile_sensor_data)
    rec.add_topic('/speed', 'geometry_msgs/msg/TwistStamped', qos_profile_sensor_data)
    w, v = WrenchStamped(), TwistStamped()
    w.header.frame_id = v.header.frame_id = 'input_shaft'
    stamps = np.round(np.asarray(t) * 1e9).astype(np.int64)
    for i, ns in enumerate(stamps):
        sec, nsec = divmod(int(ns), 1_000_000_000)
        w.header.stamp.sec = v.header.stamp.sec = sec
        w.header.stamp.nanosec = v.header.stamp.nanosec = nsec
        w.wrench.torque.z = float(torque[i])
        rec.write('/torque', serialize_message(w), int(ns))
        if i % speed_every == 0:
            v.twist.angular.z = float(speed[i])
            rec.write('/speed', serialize_message(v), int(ns))
    rec.close()
    if rec.error:
        raise RuntimeError(f'input bag {directory}: {rec.error}')


def _reader(proc, lines, ready, marker='ready: twin kernels'):
    """Collect a process's output lines; set ready at the node's readiness line."""
    for line in proc.stdout:
        lines.append(line.rstrip('\n'))
        if marker in line:
            ready.set()
    ready.set()     # end of output: the process exited


def _live_stretch(bag_dir, basis_path, config, out_dir, seconds, start_offset,
                  ready_timeout=READY_TIMEOUT_S):
    """
    Run gear_twin_node against the paced replay of the input bag for a few seconds.

    Two processes, as a user would run them: the node records its own bag; once it says it is
    ready (its kernels loaded or compiled), the player publishes the input bag's torque and
    speed at their recorded timing (restamped onto the wall clock) from start_offset on, and is
    stopped after seconds. Return (live_bag, node exit code, node log lines, player exit code).
    Raises StageError when the node exits or does not get ready in ready_timeout s.
    """
    env = dict(os.environ)
    env.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))
    env['PYTHONUNBUFFERED'] = '1'
    bindir = Path(sys.executable).parent
    live_bag = Path(out_dir) / 'live_bag'
    node = subprocess.Popen(
        [str(bindir / 'gear_twin_node'), '--ros-args', '-p', f'gearset_config:={config}']
        + (['-p', f'basis_file:={basis_path}'] if basis_path else [])
        + ['-p', 'record:=true', '-p', f'record_dir:={live_bag}'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines, ready = [], threading.Event()
    reader = threading.Thread(target=_reader, args=(node, lines, ready), daemon=True)
    reader.start()
    t0 = time.perf_counter()
    print('waiting for the node to be ready (a fresh checkout compiles its kernels first,'
          f' ~{TYPICAL_COLD_S:.0f} s; make setup does that once)', flush=True)
    shown = 0
    while not ready.wait(0.2):
        for line in lines[shown:]:
            print(f'  node: {line}', flush=True)
        shown = len(lines)
        if time.perf_counter() - t0 > ready_timeout:
            _stop(node)
            raise StageError(f'live node not ready after {ready_timeout:.0f} s; its log:\n'
                             + '\n'.join(lines[-10:]))
    for line in lines[shown:]:
        print(f'  node: {line}', flush=True)
    if node.poll() is not None or not any('ready: twin kernels' in x for x in lines):
        reader.join(5.0)
        raise StageError(f'live node exited with code {node.wait()} before it was ready;'
                         ' its log:\n' + '\n'.join(lines[-10:]))
    print(f'node ready after {time.perf_counter() - t0:.1f} s', flush=True)
    time.sleep(DISCOVERY_S)
    player = subprocess.Popen(
        [str(bindir / 'gear_twin_replay'), str(bag_dir), '--paced',
         '--start-offset', str(start_offset), '--no-progress'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    t1 = time.perf_counter()
    while not any('running: first inputs' in x for x in lines):   # the player's start-up
        if player.poll() is not None or node.poll() is not None or \
                time.perf_counter() - t1 > ready_timeout:
            break
        time.sleep(0.1)
    time.sleep(seconds)
    player_log = _stop(player)
    rc_player = player.returncode
    if rc_player == -signal.SIGINT:
        # Our SIGINT reached the player outside its handler (start-up or tear-down): it was
        # stopped as asked. Anything else non-zero is the player's own failure.
        player_log += '\n(stopped by the demo with SIGINT)'
        rc_player = 0
    _stop(node)
    reader.join(20.0)
    return live_bag, node.returncode, lines, rc_player, player_log


def _stop(proc, timeout=20.0):
    """SIGINT a process, wait for it (SIGKILL after timeout s); return its remaining output."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out = proc.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        out = proc.communicate()[0]
    except ValueError:      # stdout already read by a reader thread
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        out = ''
    return out or ''


def live_stage(bag_dir, basis_path, config, out_dir, seconds, start_offset,
               ready_timeout=READY_TIMEOUT_S):
    """
    Run the demo's live stage (node + paced player) and check what the node recorded.

    Return (live bag, {topic: count}). Raises StageError naming what failed: the node not
    ready, a non-zero exit code of node or player, or a live bag without outputs.
    """
    live_bag, rc, lines, rc_player, player_log = _live_stretch(
        bag_dir, basis_path, config, out_dir, seconds, start_offset, ready_timeout)
    tail = '\n'.join(lines[-5:])
    print(f'node exit code {rc}; last lines of its log:\n{tail}')
    if rc != 0:
        raise StageError(f'live node exited with code {rc}; its log:\n'
                         + '\n'.join(lines[-10:]))
    if rc_player != 0:
        raise StageError(f'paced player exited with code {rc_player}:\n{player_log[-2000:]}')
    try:
        counts = _bag_count(live_bag)
    except Exception as exc:  # noqa: B902 - any reader failure is this stage's failure
        raise StageError(f'live bag {live_bag} not readable: {exc}') from None
    if not any(t.endswith('/window') and c > 0 for t, c in counts.items()):
        raise StageError(f'live bag {live_bag} has no twin outputs: {counts}')
    return live_bag, counts


def _bag_count(path):
    """Count the messages per topic of a bag (independent reader: rosbags)."""
    from rosbags.highlevel import AnyReader

    counts = {}
    with AnyReader([Path(path)]) as reader:
        for conn, _, _ in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    return counts


def _table(rows, header):
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    line = '  '.join(h.ljust(w) for h, w in zip(header, widths))
    out = [line, '  '.join('-' * w for w in widths)]
    out += ['  '.join(str(c).ljust(w) for c, w in zip(r, widths)) for r in rows]
    return '\n'.join(out)


def read_windows(bag_dir, topic='/window'):
    """
    Read the twin's window messages back from an output bag; return a dict of arrays.

    Keys: 't' (s, window end stamps) and '<quantity>' / '<quantity>_peak' / '<quantity>_min' /
    '<quantity>_mean' for every quantity of gear_twin.twin.windows.QUANTITIES (SI units).
    """
    from gear_twin.bag import read_messages
    from gear_twin.twin.windows import HEADER, QUANTITIES, STATS

    rows = []
    for _, _, data, _ in read_messages(bag_dir, topics=[topic]):
        n = len(HEADER) + len(QUANTITIES) * len(STATS)
        rows.append(np.frombuffer(bytes(data[-8 * n:]), dtype='<f8'))
    if not rows:
        raise RuntimeError(f'{bag_dir}: no {topic} messages')
    a = np.stack(rows)
    t = a[:, 0] + 1e-9 * a[:, 1]
    order = np.argsort(t, kind='stable')
    a, t = a[order], t[order]
    m = a[:, len(HEADER):].reshape(len(a), len(QUANTITIES), len(STATS))
    out = {'t': t}
    for i, (q, _) in enumerate(QUANTITIES):
        out[q] = m[:, i, 0]
        for j, st in enumerate(STATS[1:], start=1):
            out[f'{q}_{st}'] = m[:, i, j]
    return out


def rated_point_detail(gearset, basis, seconds=0.05):
    """Run the twin at the rated point from static equilibrium; return its full-rate block."""
    from gear_twin.twin.twin import Twin

    twin = Twin(gearset, basis=basis)
    twin.reset(torque=gearset.rating.torque)
    n = int(round(seconds * twin.rate))
    return twin.advance(np.full(n, gearset.rating.torque), np.full(n, gearset.rating.speed))


#: Pinion speeds (rpm) of the model comparison rows, at the rated torque.
COMPARE_RPM = (360.0, 800.0)
#: Stiffness models of the comparison: the default loaded tooth contact beside the square wave.
COMPARE_MODELS = ('ltca', 'square_wave')


def model_point(gearset, basis, model, speed, settle=0.04, seconds=0.04):
    """
    Peaks of one short constant-speed run of the twin at the rated torque with a stiffness model.

    The twin (FE basis, its body modes) starts in static equilibrium at speed (rad/s), runs settle
    seconds, then seconds over which the peaks are taken (both cover 12+ mesh periods at 360 rpm).
    Returns a dict: dynamic_factor, root_stress_pinion, root_stress_wheel, contact_stress (SI).
    """
    from gear_twin.twin.twin import Twin

    twin = Twin(gearset.with_model(stiffness_model=model), basis=basis)
    torque = gearset.rating.torque
    twin.reset(torque=torque)
    n_s, n_m = (int(round(x * twin.rate)) for x in (settle, seconds))
    twin.advance(np.full(n_s, torque), np.full(n_s, float(speed)))
    b = twin.advance(np.full(n_m, torque), np.full(n_m, float(speed)))
    return {'dynamic_factor': float(np.max(b.dynamic_factor)),
            'root_stress_pinion': float(np.max(b.root_stress_pinion)),
            'root_stress_wheel': float(np.max(b.root_stress_wheel)),
            'contact_stress': float(np.max(b.contact_stress))}


def model_comparison(gearset, basis, speeds_rpm=COMPARE_RPM, models=COMPARE_MODELS):
    """Return {(model, rpm): model_point(...)} for every model and speed (rated torque)."""
    return {(m, n): model_point(gearset, basis, m, n * math.pi / 30.0)
            for m in models for n in speeds_rpm}


def comparison_model_rows(gearset, points, speeds_rpm=COMPARE_RPM):
    """
    Rows (quantity, reference, twin, note) of the model comparison: ltca (the default) vs ISO.

    points: model_comparison's dict. ISO 6336 at each speed at the rated torque, K_v with the
    running-in relief C_ay (ISO's default) and with the gear set's design tip relief C_a; the
    note carries the square wave's figure of the same run.
    """
    from gear_twin.model.iso6336 import rate_gearset

    torque = gearset.rating.torque
    c_a = max(gearset.pinion.profile_modification.tip_relief,
              gearset.wheel.profile_modification.tip_relief)
    rows = []
    for n in speeds_rpm:
        w = n * math.pi / 30.0
        iso = rate_gearset(gearset, torque * w, w)
        iso_ca = rate_gearset(gearset, torque * w, w, tip_relief=c_a)
        lt, sq = points[('ltca', n)], points[('square_wave', n)]
        rows.append((f'dynamic factor, peak, {n:g} rpm (-)',
                     f'ISO K_v {iso.k_v:.3f} (C_a {c_a * 1e6:g} um: {iso_ca.k_v:.3f})',
                     f'{lt["dynamic_factor"]:.3f}',
                     f'ltca; square wave {sq["dynamic_factor"]:.3f}'))
    n = speeds_rpm[-1]
    w = n * math.pi / 30.0
    iso = rate_gearset(gearset, torque * w, w)
    lt, sq = points[('ltca', n)], points[('square_wave', n)]
    mpa = 1e-6
    rows.append((f'root stress pinion / wheel, peak, {n:g} rpm (MPa)',
                 f'ISO s_F {iso.sigma_f[0] * mpa:.1f} / {iso.sigma_f[1] * mpa:.1f}',
                 f'{lt["root_stress_pinion"] * mpa:.1f} / {lt["root_stress_wheel"] * mpa:.1f}',
                 f'ltca; square wave {sq["root_stress_pinion"] * mpa:.1f}'
                 f' / {sq["root_stress_wheel"] * mpa:.1f}'))
    rows.append((f'contact stress, peak, {n:g} rpm (MPa)',
                 f'ISO s_H {iso.sigma_h[0] * mpa:.1f}',
                 f'{lt["contact_stress"] * mpa:.1f}',
                 f'ltca; square wave {sq["contact_stress"] * mpa:.1f}'))
    return rows


def lste_row(gearset, basis):
    """Row of the loaded static transmission error peak-to-peak at the rated load (LTCA)."""
    from gear_twin.model import tooth_contact as tc
    from gear_twin.model.ltca import without_relief

    f = tc.rated_normal_force(gearset)
    lte = tc.ltca(gearset, basis=basis, loads=[f]).lste_pp[0]
    bare = tc.ltca(without_relief(gearset), basis=basis, loads=[f]).lste_pp[0]
    return ('LSTE peak-to-peak, rated load (um)', 'not given', f'{lte * 1e6:.3f}',
            f'LTCA, FE basis; unmodified teeth {bare * 1e6:.3f}; square wave: none (rigid)')


def hold_stats(windows, duration):
    """Steady-state figures at the rated point: means and peaks over the HOLD stretch."""
    t = windows['t']
    sel = (t >= HOLD[0] * duration) & (t <= HOLD[1] * duration)
    if not np.any(sel):
        return {}
    return {
        'force_static_hold': float(np.mean(windows['force_static_mean'][sel])),
        'force_dynamic_hold_peak': float(np.max(windows['force_dynamic_peak'][sel])),
        'force_dynamic_hold_mean': float(np.mean(windows['force_dynamic_mean'][sel])),
        'dynamic_factor_hold_peak': float(np.max(windows['dynamic_factor_peak'][sel])),
        'root_stress_pinion_hold_peak': float(np.max(windows['root_stress_pinion_peak'][sel])),
        'root_stress_wheel_hold_peak': float(np.max(windows['root_stress_wheel_peak'][sel])),
        'contact_stress_hold_peak': float(np.max(windows['contact_stress_peak'][sel])),
    }


def comparison_rows(gearset, basis, summary, rating):
    """Rows (quantity, paper, twin, note) of the paper-vs-twin table."""
    from gear_twin.model.dynamics import (build_model, characteristic_roots,
                                          characteristic_roots_numeric)
    from gear_twin.model.geometry import pair_geometry

    geom = pair_geometry(gearset)
    rows = []
    for i, f_paper in enumerate(PAPER_MODES_HZ):
        if basis is not None and i < len(basis.frequencies):
            f = basis.frequencies[i]
            rows.append((f'mode {i + 1} (Hz)', f'{f_paper:.2f}', f'{f:.2f}',
                         f'{100.0 * (f - f_paper) / f_paper:+.1f} %'))
    from gear_twin.fe.precompute import is_paper_gearset
    if basis is not None and is_paper_gearset(gearset):
        # the stored result of gear_twin_calibrate on the paper's modes (README: FE model
        # updating); read, not recomputed, so the demo stays fast
        from gear_twin.fe.calibrate import stored_rows
        rows.extend(stored_rows(default_gearset_path().parent / 'paper_calibration.json'))
    n = gearset.rating.speed * 30.0 / math.pi
    f_mesh = gearset.pinion.teeth * n / 60.0
    rows.append(('mesh frequency (Hz)', f'{f_mesh:.1f} (z1 n / 60)', f'{f_mesh:.1f}', 'exact'))
    f_static = gearset.rating.torque / geom.pinion.base_radius
    rows.append(('static mesh force F_bn (N)', f'{f_static:.1f} (T1 / r_b1)',
                 f'{summary.get("force_static_hold", float("nan")):.1f}', 'hold phase mean'))
    rows.append(('dynamic mesh force peak (N)', 'not given',
                 f'{summary.get("force_dynamic_hold_peak", float("nan")):.1f}',
                 'hold phase, 7.5 kW / 800 rpm'))
    rows.append(('dynamic factor (-)', 'not given',
                 f'{summary.get("dynamic_factor_hold_peak", float("nan")):.3f}',
                 f'ISO 6336-1 K_v = {rating.k_v:.3f}'))
    model = build_model(gearset, basis=None)
    roots = characteristic_roots(model)
    roots_n = characteristic_roots_numeric(model)
    mesh_root = roots[np.argmax(np.abs(roots))]
    mesh_root_n = roots_n[np.argmax(np.abs(roots_n))]
    rows.append(('eq. 20 mesh root (1/s)', 'solved numerically',
                 f'{mesh_root.real:.1f} {mesh_root.imag:+.1f}j',
                 f'numeric {mesh_root_n.real:.1f} {abs(mesh_root_n.imag):+.1f}j, and 0 (double)'))
    rows.append(('mesh natural frequency (Hz)', 'not given',
                 f'{abs(mesh_root.imag) / (2 * math.pi):.1f}', 'damped, from eq. 20'))
    rows.append(('root stress pinion (MPa)', f'ISO s_F0 {rating.sigma_f0[0] / 1e6:.1f}',
                 f'{summary.get("root_stress_pinion_hold_peak", float("nan")) / 1e6:.1f}',
                 'twin peak, hold phase'))
    rows.append(('root stress wheel (MPa)', f'ISO s_F0 {rating.sigma_f0[1] / 1e6:.1f}',
                 f'{summary.get("root_stress_wheel_hold_peak", float("nan")) / 1e6:.1f}',
                 'twin peak, hold phase'))
    rows.append(('contact stress (MPa)', f'ISO s_H0 {rating.sigma_h0 / 1e6:.1f}',
                 f'{summary.get("contact_stress_hold_peak", float("nan")) / 1e6:.1f}',
                 'twin peak, hold phase'))
    return rows


def main(argv=None):
    """Entry point of gear_twin_demo (``make demo``); returns the exit code."""
    ap = argparse.ArgumentParser(prog='gear_twin_demo', description=__doc__.split('\n')[1])
    ap.add_argument('--config', default=str(default_gearset_path()), help='gear-set YAML')
    ap.add_argument('--out', default='out/demo', help='output folder')
    ap.add_argument('--cache-dir', default='cache', help='folder of cached modal bases')
    ap.add_argument('--preset', default='coarse',
                    help='FE mesh preset: coarse (default: about the dof count of the'
                         ' paper), medium, paper')
    ap.add_argument('--duration', type=float, default=60.0, help='drive cycle length (s)')
    ap.add_argument('--rate', type=float, default=1000.0, help='input sample rate (Hz)')
    ap.add_argument('--live-seconds', type=float, default=5.0,
                    help='real-time stretch through the live node (s); 0: skip')
    args = ap.parse_args(argv)
    _STAGE[0] = 'set-up'
    try:
        return _run(args)
    except Exception as exc:  # noqa: B902 - every failed stage: its error, exit code 1
        print(f'gear_twin_demo: stage {_STAGE[0]} failed: {type(exc).__name__}: {exc}',
              file=sys.stderr)
        return 1


def _run(args):
    """Run the six stages; return the exit code (raises on a failed stage)."""
    t_start = time.perf_counter()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    try:
        gearset = load_gearset(args.config)
    except ConfigError as exc:
        print(f'gear_twin_demo: {exc}', file=sys.stderr)
        return 2

    _step(f'1/6 modal basis of {gearset.name} (preset {args.preset}, cached by FE hash)')
    basis_path, basis = _basis(gearset, args.config, out, args.cache_dir, args.preset)

    _step(f'2/6 drive cycle: {args.duration:g} s at {args.rate:g} Hz -> input bag')
    from gear_twin.twin.drive_cycle import drive_cycle
    t, torque, speed = drive_cycle(gearset, args.duration, args.rate)
    in_bag = out / 'input_bag'
    shutil.rmtree(in_bag, ignore_errors=True)
    _write_input_bag(in_bag, t, torque, speed)
    print(f'{in_bag}: {_bag_count(in_bag)}')

    if args.live_seconds > 0:
        _step(f'3/6 live node, {args.live_seconds:g} s in real time (node + paced replay)')
        shutil.rmtree(out / 'live_bag', ignore_errors=True)
        try:
            live_bag, counts = live_stage(in_bag, basis_path, args.config, out,
                                          args.live_seconds, HOLD[0] * args.duration)
        except StageError as exc:
            print(f'gear_twin_demo: stage 3/6 (live node) failed: {exc}', file=sys.stderr)
            return 1
        except Exception as exc:  # noqa: B902 - any failure of the stage fails the demo
            print(f'gear_twin_demo: stage 3/6 (live node) failed: {type(exc).__name__}: {exc}',
                  file=sys.stderr)
            return 1
        print(f'{live_bag}: {counts}')
    else:
        _step('3/6 live node skipped (--live-seconds 0)')

    _step('4/6 replay of the whole cycle through the twin -> output bag + rerun recording')
    from gear_twin.bag.replay import replay_bag
    replay_dir = out / 'replay_bag'
    shutil.rmtree(replay_dir, ignore_errors=True)
    rrd = out / 'twin.rrd'
    summary = replay_bag(in_bag, gearset, basis=basis, out_dir=replay_dir, rerun_path=rrd,
                         progress=True)
    print(summary.text())
    if summary.errors or not summary.windows:
        raise StageError('; '.join(summary.errors) or 'the replay computed no window')
    windows = read_windows(replay_dir)

    _step('5/6 PNG summary')
    from gear_twin.model.iso6336 import rate_gearset
    from gear_twin.viz.plot import summary_png
    rating = rate_gearset(gearset)
    series = {'t': windows['t']}
    for q in ('force_dynamic', 'dynamic_factor', 'root_stress_pinion', 'root_stress_wheel',
              'contact_stress', 'mesh_frequency', 'torque', 'speed'):
        series[q] = windows[f'{q}_peak']   # the peak of each window: no extreme is lost
    series['force_static'] = windows['force_static_mean']
    png = summary_png(out / 'summary.png', series, basis=basis, rating=rating,
                      title=f'gear_twin demo: {gearset.name}, {args.duration:g} s drive cycle',
                      detail=rated_point_detail(gearset, basis))
    print(png)

    _step('6/6 the paper beside the twin')
    stats = hold_stats(windows, args.duration)
    points = model_comparison(gearset, basis)
    rows = (comparison_rows(gearset, basis, stats, rating)
            + comparison_model_rows(gearset, points) + [lste_row(gearset, basis)])
    print(_table(rows, ('quantity', 'paper / reference', 'gear_twin', 'note')))
    print(f'\nfiles: {in_bag.name}/ (inputs), live_bag/ (live node), {replay_dir.name}/'
          f' (replay: inputs + outputs), {rrd.name} (rerun), {png.name}, basis.npz')
    print(f'\noutput folder: {out}  ({time.perf_counter() - t_start:.0f} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
