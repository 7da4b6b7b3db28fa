"""
Benchmark of TwinNode: latency, CPU share and how many twins one process keeps real time.

1. In-process latency: a publisher thread sends torque + speed at 1 kHz (stamps on whole ms),
   the twin (TwinExecutor; --executor single: rclpy's SingleThreadedExecutor) and a subscriber
   to ``mesh_force`` (on the executor's fast path too) run in the same
   process; latency is the receive time of the window ending at stamp s minus the publish
   time of the speed message stamped s (the input that makes the window computable).
2. Cross-process latency and CPU: the twin runs as ``python -m gear_twin.cli.node`` in a second
   process; the CPU share of one core is that process's user + system time over wall time
   (psutil) during steady 1 kHz input, 50 kHz internal rate, 20 body modes, with this process
   subscribed to its ``mesh_force`` (reliable); the median of --cpu-trials such processes.
3. Twins in real time: N twins in one process (this one), fed at 1 kHz each by a feeder process
   (the rig's sensor drivers: it publishes and subscribes to nothing of the twins; with
   --feeder-subscribes it also takes every twin's mesh_force, reliable); N passes when every
   twin skipped nothing, lags by < 50 ms at the end and published >= 95 % of the expected
   windows. N doubles until it fails, then bisects.
4. Transport floor (--floor-twins, default 32, the target): the same feeder and that many nodes
   with the twins' subscriptions and output publishers but no twin (each speed message
   publishes the two pre-encoded outputs of a window). What the two cores leave over, per twin
   and millisecond, is the budget the twins themselves would have to fit.

5. Start-up: a rig already publishing at 1 kHz, then ``gear_twin_node`` is started as a new
   process; the time from its spawn to the first ``mesh_force`` received here, with the numba
   cache of this checkout (warm: ``start_s``, target <= 3 s) and with an empty one
   (``NUMBA_CACHE_DIR`` a new folder: ``cold_start_s``, the JIT compilation a fresh checkout
   without ``make setup`` pays).
6. Input loss: a twin in this process fed (reliable QoS, so the transport itself loses nothing)
   with 1 kHz stamps from which samples are deliberately dropped (2 % single samples and bursts
   of 20 missing, half of the time sent in clumps of 20 messages); ``lost_detected_pct`` is the
   share of the dropped samples the node reports as ``lost_estimated`` (target 100).

Without ``--basis`` a synthetic 20-mode basis (correct shapes, plausible magnitudes, timing
only) is written to a temporary file. Last line:
``node: p50_ms=<a> p99_ms=<b> cross_process_p99_ms=<c> cpu_pct_1khz=<d> twins_realtime=<n>
start_s=<s> cold_start_s=<c> lost_detected_pct=<p>`` (``--start-only``: only the last three).
"""

import argparse
import json
import os
from pathlib import Path
import struct
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
MS = 1_000_000
EXECUTOR = ['twin']    # executor of the twins: 'twin' (the node's TwinExecutor) or 'single'
THREADS = [1]          # TwinExecutor threads for the many-twins trial (--threads)
SUBSCRIBE = [False]    # the feeder also takes every twin's mesh_force (--feeder-subscribes)


def twin_executor(ctx, threads=1):
    """Return the executor the twins run under (--executor, threads for TwinExecutor)."""
    from rclpy.executors import SingleThreadedExecutor
    from gear_twin.ros.executor import TwinExecutor
    if EXECUTOR[0] == 'single':
        return SingleThreadedExecutor(context=ctx)
    return TwinExecutor(context=ctx, threads=threads)


def synthetic_basis(gs, n_modes=20, n_s=21, n_p=200, n_v=64):
    """Return a ModalBasis of the right shapes and magnitudes for timing (not for physics)."""
    from gear_twin.fe.basis import fe_hash, FORMAT_VERSION, ModalBasis
    from gear_twin.model.geometry import pair_geometry
    from gear_twin.model.mesh_stiffness import iso_mesh_stiffness
    from gear_twin.model.tooth_contact import rated_normal_force
    g = pair_geometry(gs)
    rng = np.random.default_rng(7)
    s = np.linspace(0.0, g.path_of_contact, n_s)
    k = np.full(n_p, iso_mesh_stiffness(gs).mesh)
    f = np.linspace(1600.0, 12000.0, n_modes)
    part = 1e-2 * np.sin(np.pi * (1 + np.arange(n_modes))[:, None, None] * s[None, :, None]
                         / s[-1] + rng.uniform(0, 3, (n_modes, 1, 2)))
    return ModalBasis(
        frequencies=f, modal_damping=np.full(n_modes, 0.02),
        mode_gear=(np.arange(n_modes) % 2).astype(np.int8), s_grid=s, participation=part,
        compliance=np.full((n_s, 2), 1.0 / k[0]), cross_compliance=np.zeros((n_s, 2)),
        phase_grid=np.arange(n_p) / n_p, mesh_stiffness=k, load_share=np.full((n_p, 2), 0.5),
        root_stress_unit=np.full((n_s, 2), 1e5), root_point=np.zeros((2, 3)),
        root_direction=np.tile([1.0, 0.0, 0.0], (2, 1)),
        root_stress_modes=rng.normal(0.0, 1e9, (n_modes, 2)),
        surface_vertices=rng.normal(0.0, 0.01, (n_v, 3)),
        surface_triangles=np.array([[0, 1, 2], [1, 2, 3]], dtype=np.int32),
        surface_vertex_gear=np.zeros(n_v, np.int8),
        surface_mode_shapes=np.zeros((n_modes, n_v, 3), np.float32),
        surface_vm_unit=np.zeros((n_s, 2, n_v), np.float32), format_version=FORMAT_VERSION,
        config_hash=fe_hash(gs, 'synthetic', 1, n_modes, n_s), gearset_hash='',
        software='{}', mesh_stats=json.dumps({'preset': 'synthetic', 'order': 1}),
        design_load=rated_normal_force(gs, g))    # its curve is the gear set's own (no recompute)


class Encoder:
    """Pre-serialised WrenchStamped / TwistStamped bytes with stamp and z patched in place."""

    def __init__(self):
        from geometry_msgs.msg import TwistStamped, WrenchStamped
        from rclpy.serialization import serialize_message
        w = WrenchStamped()
        w.header.frame_id = 'input_shaft'
        self.template = bytearray(serialize_message(w))
        end = 16 + struct.unpack_from('<I', self.template, 12)[0]
        self.z_off = 4 + ((end - 4 + 7) & ~7) + 40
        assert len(serialize_message(TwistStamped(header=w.header))) == len(self.template)

    def encode(self, stamp_ns, z):
        """Return message bytes for one sample."""
        b = self.template
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        struct.pack_into('<iI', b, 4, sec, nsec)
        struct.pack_into('<d', b, self.z_off, z)
        return bytes(b)


def _stamp_of(data):
    sec, nsec = struct.unpack_from('<iI', data, 4)
    return sec * 1_000_000_000 + nsec


class Probe:
    """Publisher of torque/speed for one namespace and a raw mesh_force subscriber."""

    def __init__(self, node, ns, record=True, subscribe=True):
        from geometry_msgs.msg import TwistStamped, WrenchStamped
        from gear_twin.ros.parameters import _qos
        qos = _qos('sensor_data', 100)
        self.pt = node.create_publisher(WrenchStamped, f'{ns}/torque', qos)
        self.ps = node.create_publisher(TwistStamped, f'{ns}/speed', qos)
        self.sent = {}
        self.latency = []
        self.count = 0
        self.record = record
        self.sub = None if not subscribe else node.create_subscription(
            WrenchStamped, f'{ns}/mesh_force', self._on_out, _qos('reliable', 1000), raw=True)

    def _on_out(self, data):
        # Take everything queued in one callback (as the twin does), each at its own time.
        while data is not None:
            now = time.perf_counter()
            self.count += 1
            if self.record:
                t = self.sent.pop(_stamp_of(data), None)
                if t is not None:
                    self.latency.append(now - t)
            with self.sub.handle:
                taken = self.sub.handle.take_message(self.sub.msg_type, True)
            data = None if taken is None else taken[0]

    def send(self, enc, stamp, torque, speed):
        self.pt.publish(enc.encode(stamp, torque))
        self.ps.publish(enc.encode(stamp, speed))
        if self.record:
            self.sent[stamp] = time.perf_counter()


def pace(duration, rate, step):
    """Call step(k, stamp_ns) at rate Hz for duration s (stamps on whole ms of wall time)."""
    start_ns = (time.time_ns() // MS + 1) * MS
    start = time.perf_counter() + (start_ns - time.time_ns()) * 1e-9
    period = 1.0 / rate
    n = int(duration * rate)
    for k in range(n):
        due = start + k * period
        delay = due - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        step(k, start_ns + int(round(k * period * 1e9)))


def spin_thread(executor):
    """Spin the executor in a daemon thread; return a stop function."""
    stop = threading.Event()

    def run():
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.05)
    th = threading.Thread(target=run, daemon=True)
    th.start()

    def halt():
        stop.set()
        th.join(timeout=2.0)
        executor.shutdown()
    return halt


def wait_matched(probe, n_twin_pubs=1, timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if probe.pt.get_subscription_count() >= 1 and probe.ps.get_subscription_count() >= 1:
            return True
        time.sleep(0.05)
    return False


def in_process(ctx, basis_file, duration, block=()):
    """Return latencies (s) with the twin and the probe in this process."""
    import rclpy
    from rclpy.parameter import Parameter
    from gear_twin.ros.node import TwinNode
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
    rated = load_gearset(default_gearset_path()).rating
    twin = TwinNode(context=ctx, namespace='lat', parameter_overrides=[
        Parameter('basis_file', value=basis_file)] + list(block))
    probe_node = rclpy.create_node('bench_probe', context=ctx)
    probe = Probe(probe_node, '/lat')
    probe_node.input_subscriptions = (probe.sub,)     # TwinExecutor's fast path
    ex = twin_executor(ctx)
    ex.add_node(twin)
    ex.add_node(probe_node)
    halt = spin_thread(ex)
    enc = Encoder()
    try:
        wait_matched(probe)
        pace(duration, 1000.0, lambda k, s: probe.send(enc, s, rated.torque, rated.speed))
        st = twin.status()        # rates over the last diagnostics period (1 s)
        time.sleep(0.2)
    finally:
        halt()
        twin.destroy_node()
        probe_node.destroy_node()
    lat = np.array(probe.latency[200:])     # skip the first 0.2 s (JIT caches, discovery)
    return lat, st


def cross_process(ctx, basis_file, duration, env, block=0.0, subscribe=True):
    """
    Return (latencies (s), cpu fraction of one core) with the twin in a second process.

    subscribe False: nothing subscribes to the twin's outputs (no latencies then).
    """
    cmd = [sys.executable, '-m', 'gear_twin.cli.node', '--ros-args', '-r', '__ns:=/xp', '-p',
           f'basis_file:={basis_file}', '-p', f'compute_block:={float(block)!r}',
           '--log-level', 'warn', '--', '--executor', EXECUTOR[0]]
    return _drive_process(ctx, cmd, '/xp', duration, env, subscribe, 'twin process')


def _drive_process(ctx, cmd, ns, duration, env, subscribe, what):
    """
    Start cmd, feed its namespace ns at 1 kHz; return (latencies (s), its CPU share of a core).

    The CPU share is taken over duration s of steady input after 1 s of warm-up; latencies (only
    with subscribe) are those of the mesh_force windows in that time.
    """
    import psutil
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
    rated = load_gearset(default_gearset_path()).rating
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT)
    node = rclpy.create_node('bench_driver', context=ctx)
    probe = Probe(node, ns, record=subscribe, subscribe=subscribe)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    halt = spin_thread(ex)
    enc = Encoder()
    try:
        if not wait_matched(probe, timeout=30.0):
            raise RuntimeError(f'{what} did not subscribe within 30 s')
        p = psutil.Process(proc.pid)
        pace(1.0, 1000.0, lambda k, s: probe.send(enc, s, rated.torque, rated.speed))
        c0, w0 = p.cpu_times(), time.monotonic()
        probe.latency.clear()
        pace(duration, 1000.0, lambda k, s: probe.send(enc, s, rated.torque, rated.speed))
        c1, w1 = p.cpu_times(), time.monotonic()
        time.sleep(0.2)
    finally:
        stop_twin_process(halt, node, proc)
    cpu = (c1.user + c1.system - c0.user - c0.system) / (w1 - w0)
    return np.array(probe.latency), cpu


def stop_twin_process(halt, node, proc):
    """Stop the probe's spinning (halt), destroy its node, then end the twin process."""
    halt()
    node.destroy_node()
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


def start_to_output(ctx, basis_file, env, timeout=900.0):
    """
    Return s from spawning a twin process to its first mesh_force, the rig already publishing.

    env: the twin process's environment (NUMBA_CACHE_DIR chooses a warm or an empty cache).
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
    rated = load_gearset(default_gearset_path()).rating
    node = rclpy.create_node('bench_start', context=ctx)
    probe = Probe(node, '/start', record=False)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    halt = spin_thread(ex)
    stop = threading.Event()
    enc = Encoder()

    def rig():          # 1 kHz, stamps on the wall clock, from before the twin exists
        k0 = time.perf_counter()
        k = 0
        while not stop.is_set():
            delay = k0 + k * 1e-3 - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            probe.send(enc, time.time_ns() // MS * MS, rated.torque, rated.speed)
            k += 1
    th = threading.Thread(target=rig, daemon=True)
    th.start()
    time.sleep(0.5)
    cmd = [sys.executable, '-m', 'gear_twin.cli.node', '--ros-args', '-r', '__ns:=/start', '-p',
           f'basis_file:={basis_file}', '--log-level', 'warn']
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT)
    try:
        while probe.count == 0 and time.perf_counter() - t0 < timeout \
                and proc.poll() is None:
            time.sleep(0.002)
        seconds = time.perf_counter() - t0
        if probe.count == 0:
            raise RuntimeError(f'twin process gave no output in {seconds:.0f} s'
                               f' (exit code {proc.poll()})')
    finally:
        stop.set()
        th.join(2.0)
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        halt()
        node.destroy_node()
    return seconds


def lost_detection(ctx, duration, seed=5):
    """
    Return (dropped, reported lost_estimated, RMW transport_lost) of a deliberately lossy feed.

    Reliable QoS and a deep queue, so the samples the publisher leaves out are the only ones
    missing: the node must report exactly those.
    """
    import rclpy
    from geometry_msgs.msg import TwistStamped, WrenchStamped
    from rclpy.parameter import Parameter
    from gear_twin.ros.parameters import _qos
    from gear_twin.ros.node import TwinNode
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
    rated = load_gearset(default_gearset_path()).rating
    twin = TwinNode(context=ctx, namespace='loss', parameter_overrides=[
        Parameter('input_qos', value='reliable'), Parameter('input_qos_depth', value=5000),
        Parameter('stale_timeout', value=5.0), Parameter('max_lag', value=5.0)])
    pub_node = rclpy.create_node('bench_lossy', context=ctx)
    qos = _qos('reliable', 5000)
    pt = pub_node.create_publisher(WrenchStamped, '/loss/torque', qos)
    ps = pub_node.create_publisher(TwistStamped, '/loss/speed', qos)
    ex = twin_executor(ctx)
    ex.add_node(twin)
    halt = spin_thread(ex)
    enc = Encoder()
    n = int(duration * 1000)
    rng = np.random.default_rng(seed)
    keep = rng.random(n) >= 0.02
    for start in rng.choice(np.arange(50, n - 50), 5, replace=False):
        keep[start:start + 20] = False
    keep[:20] = keep[-1] = True     # the stream opens and closes with a sample
    dropped = int((~keep).sum())
    clump = []
    try:
        end = time.monotonic() + 20.0
        while not (pt.get_subscription_count() and ps.get_subscription_count()):
            if time.monotonic() > end:
                raise RuntimeError('lossy feed: the twin did not subscribe in 20 s')
            time.sleep(0.05)

        def step(k, stamp):
            if keep[k]:
                clump.append(stamp)
            if k >= n // 2 and len(clump) < 20 and k < n - 1:
                return      # the second half arrives in clumps of 20 messages
            for st in clump:
                pt.publish(enc.encode(st, rated.torque))
                ps.publish(enc.encode(st, rated.speed))
            clump.clear()
        pace(duration, 1000.0, step)
        end = time.monotonic() + 10.0
        while twin.status()['accepted']['speed'] < int(keep.sum()) and time.monotonic() < end:
            time.sleep(0.05)
        st = twin.status()
    finally:
        halt()
        twin.destroy_node()
        pub_node.destroy_node()
    reported = st['lost_estimated']['torque'] + st['lost_estimated']['speed']
    transport = [v for v in st['transport_lost'].values() if v is not None]
    return 2 * dropped, reported, (sum(transport) if transport else None)


def start_and_loss(ctx, basis_file, env, duration):
    """Run trials 5 and 6; print them; return (start_s, cold_start_s, lost_detected_pct)."""
    start_s = start_to_output(ctx, basis_file, env)
    print(f'start-up to first output, warm numba cache: {start_s:.2f} s; load average'
          f' {os.getloadavg()[0]:.2f}', flush=True)
    with tempfile.TemporaryDirectory() as cold_dir:
        cold_s = start_to_output(ctx, basis_file, dict(env, NUMBA_CACHE_DIR=cold_dir))
    print(f'start-up to first output, empty numba cache (JIT compilation of the node path):'
          f' {cold_s:.2f} s; load average {os.getloadavg()[0]:.2f}', flush=True)
    dropped, reported, transport = lost_detection(ctx, duration)
    pct = 100.0 * reported / dropped if dropped else float('nan')
    print(f'input loss: {dropped} samples dropped on purpose (torque + speed), {reported}'
          f' reported lost_estimated ({pct:.1f} %); the RMW reported'
          f' {transport if transport is not None else "no"} message-lost events', flush=True)
    return start_s, cold_s, pct


def empty_subscriber(prefix, kind):
    """Child process: a node with raw torque/speed subscriptions whose callbacks do nothing."""
    import rclpy
    from geometry_msgs.msg import TwistStamped, WrenchStamped
    from rclpy.executors import SingleThreadedExecutor
    from gear_twin.ros.parameters import _qos
    from gear_twin.ros.executor import TwinExecutor
    rclpy.init()
    node = rclpy.create_node('bench_empty', namespace=prefix)
    qos = _qos('sensor_data', 100)
    node.input_subscriptions = (
        node.create_subscription(WrenchStamped, 'torque', lambda d: None, qos, raw=True),
        node.create_subscription(TwistStamped, 'speed', lambda d: None, qos, raw=True))
    ex = TwinExecutor() if kind == 'twin' else SingleThreadedExecutor()
    ex.add_node(node)
    try:
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.25)
    except Exception:   # noqa: B902 -- SIGTERM shuts the context down mid-spin
        pass


def rclpy_floor(ctx, duration, env, kind):
    """Return the CPU fraction of one core of a process doing only rclpy's 2 kHz dispatch."""
    cmd = [sys.executable, __file__, '--empty-sub', '--prefix', '/floor', '--executor', kind]
    return _drive_process(ctx, cmd, '/floor', duration, env, False, 'empty subscriber')[1]


def twin_block_us(gs, basis_file, n_blocks=2000):
    """Return (Twin.advance, dynamics.advance, Twin.advance_windows) us per 50-sample block."""
    from gear_twin.fe.basis import load_basis
    from gear_twin.model.dynamics import advance
    from gear_twin.twin.twin import Twin
    twin = Twin(gs, load_basis(basis_file))
    twin.reset(torque=gs.rating.torque)
    steps = int(round(gs.model.internal_rate / 1000.0))
    tq = np.full(steps, gs.rating.torque)
    sp = np.full(steps, gs.rating.speed)
    for _ in range(200):
        twin.advance(tq, sp)
        twin.advance_windows(tq, sp, steps)    # loads its compiled code before the timing
    t0 = time.perf_counter()
    for _ in range(n_blocks):
        twin.advance(tq, sp)
    t1 = time.perf_counter()
    for _ in range(n_blocks):
        advance(twin.model, twin.state, tq, sp)
    t2 = time.perf_counter()
    for _ in range(n_blocks):
        twin.advance_windows(tq, sp, steps)
    t3 = time.perf_counter()
    return tuple((b - a) / n_blocks * 1e6 for a, b in ((t0, t1), (t1, t2), (t2, t3)))


def feeder(n, prefix, duration, start_ns):
    """Feeder process: publish 1 kHz torque + speed to n twins (namespaces prefix0..)."""
    import rclpy
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
    rated = load_gearset(default_gearset_path()).rating
    rclpy.init()
    node = rclpy.create_node('bench_feeder')
    # The feeder is the rig's sensor drivers: it does not subscribe to the twins' outputs.
    probes = [Probe(node, f'/{prefix}{i}', record=False, subscribe=SUBSCRIBE[0])
              for i in range(n)]
    enc = Encoder()
    end = time.monotonic() + 20.0
    while time.monotonic() < end and not all(
            p.pt.get_subscription_count() and p.ps.get_subscription_count() for p in probes):
        time.sleep(0.05)

    handles = [(p.pt.handle, p.ps.handle) for p in probes]

    def step(k, stamp):
        # Same sample for every twin: encode once, publish the bytes (the feeder shares the
        # two cores with the twins: keep its own cost down).
        bt = enc.encode(stamp, rated.torque)
        bs = enc.encode(stamp, rated.speed)
        for ht, hs in handles:
            with ht, hs:
                ht.publish_raw(bt)
                hs.publish_raw(bs)
    pace(duration, 1000.0, step)
    node.destroy_node()
    rclpy.shutdown()


def twins_trial(ctx, n, basis_file, duration, env, trial, block=0.0):
    """Return True when n twins in this process keep real time at 1 kHz input each."""
    from rclpy.parameter import Parameter
    from gear_twin.ros.node import TwinNode
    prefix = f'rt{trial}_'
    twins = [TwinNode(context=ctx, namespace=f'{prefix}{i}', parameter_overrides=[
        Parameter('basis_file', value=basis_file), Parameter('diagnostics_period', value=60.0),
        Parameter('compute_block', value=float(block))]) for i in range(n)]
    halt, proc = _spin_fed(ctx, twins, prefix, duration, env)
    try:
        # CPU of this process (the twins) and of the feeder over 1 s of steady feeding: from
        # 0.5 s after every twin published its first window (the feeder waits for discovery).
        end = time.monotonic() + 30.0
        while time.monotonic() < end and proc.poll() is None and \
                min(t.status()['windows_published'] for t in twins) == 0:
            time.sleep(0.05)
        time.sleep(0.5)
        twins_cpu, feed_cpu = _cpu_shares(proc.pid)
        proc.wait(timeout=duration + 60)
        time.sleep(0.3)
        stats = [t.status() for t in twins]
    finally:
        halt()
        for t in twins:
            t.destroy_node()
    expected = duration * 1000.0 - 1
    ok = [s['skipped_s'] == 0.0 and s['lag_s'] < 0.05
          and s['windows_published'] >= 0.95 * expected for s in stats]
    worst = max(s['lag_s'] for s in stats)
    least = min(s['windows_published'] for s in stats)
    print(f'  {n:3d} twins: {"real time" if all(ok) else "NOT real time"}'
          f' (worst lag {worst * 1e3:.1f} ms, fewest windows {least}/{expected:.0f},'
          f' skipped {sum(s["skipped_s"] for s in stats):.2f} s; CPU: twins process'
          f' {twins_cpu * 100:.0f} %, feeder {feed_cpu * 100:.0f} % of one core)', flush=True)
    return all(ok)


def transport_floor(ctx, n, duration, env, trial):
    """
    Return (this process, feeder) CPU fractions of n twins' ROS traffic with no twin at all.

    n nodes with the twins' raw torque/speed subscriptions (polled by the same executor) and
    their two reliable output publishers; each speed message publishes the two pre-encoded
    outputs a window would (mesh_force, window), so this is the take + publish cost of n
    twins at 1 kHz, fed by the same feeder process.
    """
    import rclpy
    from geometry_msgs.msg import TwistStamped, WrenchStamped
    from std_msgs.msg import Float64MultiArray
    from gear_twin.bag.messages import ArrayEncoder, WrenchEncoder
    from gear_twin.ros.parameters import _qos
    prefix = f'fl{trial}_'
    b_force = WrenchEncoder('gear_mesh').encode(0, 1.0)
    b_window = ArrayEncoder().encode(np.zeros(ArrayEncoder().length))
    nodes = []
    for i in range(n):
        node = rclpy.create_node('floor', namespace=f'/{prefix}{i}', context=ctx)
        pf = node.create_publisher(WrenchStamped, 'mesh_force', _qos('reliable', 100))
        pw = node.create_publisher(Float64MultiArray, 'window', _qos('reliable', 100))

        def window(data, pf=pf, pw=pw):
            with pf.handle, pw.handle:
                pf.handle.publish_raw(b_force)
                pw.handle.publish_raw(b_window)
        qos = _qos('sensor_data', 100)
        node.input_subscriptions = (
            node.create_subscription(WrenchStamped, 'torque', lambda d: None, qos, raw=True),
            node.create_subscription(TwistStamped, 'speed', window, qos, raw=True))
        nodes.append(node)
    halt, proc = _spin_fed(ctx, nodes, prefix, duration, env)
    try:
        time.sleep(min(duration - 1.5, 3.0))
        shares = _cpu_shares(proc.pid)
        proc.wait(timeout=duration + 60)
    finally:
        halt()
        for node in nodes:
            node.destroy_node()
    return shares


def _spin_fed(ctx, nodes, prefix, duration, env):
    """
    Spin nodes (namespaces prefix0..) on the twins' executor, fed by a feeder process.

    Return (halt, feeder process): halt() stops the executor (see spin_thread).
    """
    ex = twin_executor(ctx, THREADS[0])
    for node in nodes:
        ex.add_node(node)
    halt = spin_thread(ex)
    proc = subprocess.Popen([sys.executable, __file__, '--feed', str(len(nodes)), '--prefix',
                             prefix, '--duration', str(duration)]
                            + (['--feeder-subscribes'] if SUBSCRIBE[0] else []), env=env, cwd=ROOT)
    return halt, proc


def _cpu_shares(feeder_pid, seconds=1.0):
    """Return (this process, feeder) CPU fractions of one core over the next seconds."""
    import psutil
    me = psutil.Process()
    c0, f0, w0 = me.cpu_times(), _cpu(feeder_pid), time.monotonic()
    time.sleep(seconds)
    c1, f1, w1 = me.cpu_times(), _cpu(feeder_pid), time.monotonic()
    return ((c1.user + c1.system - c0.user - c0.system) / (w1 - w0), (f1 - f0) / (w1 - w0))


def _cpu(pid):
    """Return user + system CPU seconds of process pid (0 once it has exited)."""
    import psutil
    try:
        t = psutil.Process(pid).cpu_times()
    except psutil.NoSuchProcess:
        return 0.0
    return t.user + t.system


def search(ctx, basis_file, opts, env, block, label):
    """Return the largest number of twins that keeps real time (doubling, then bisection)."""
    print(f'twins in one process at 1 kHz input each ({label}, {THREADS[0]} polling'
          f' thread(s)):', flush=True)
    good, bad, n, trial = 0, None, 1, 0
    while n <= opts.max_twins:
        trial += 1
        if twins_trial(ctx, n, basis_file, min(opts.duration, 4.0), env,
                       f'{int(block * 1e3)}_{trial}', block):
            good = n
            n = n * 2 if bad is None else (good + bad) // 2
        else:
            bad = n
            n = (good + bad) // 2
        if bad is not None and (n <= good or bad - good <= 1):
            break
    return good


def main():
    """Run the benchmark and print the summary line."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--basis', default='', help='modal basis .npz (default: synthetic 20 modes)')
    ap.add_argument('--duration', type=float, default=5.0, help='seconds per measurement')
    ap.add_argument('--max-twins', type=int, default=64)
    ap.add_argument('--block', type=float, default=0.02,
                    help='also measure with this compute_block (s; 0: skip)')
    ap.add_argument('--feed', type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument('--prefix', default='', help=argparse.SUPPRESS)
    ap.add_argument('--empty-sub', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument('--executor', choices=('twin', 'single'), default='twin',
                    help='executor of the twins: twin (TwinExecutor, default) or single'
                    ' (rclpy SingleThreadedExecutor)')
    ap.add_argument('--async-publish', action='store_true',
                    help="Fast DDS's asynchronous publication mode (measured: higher latency)")
    ap.add_argument('--threads', type=int, default=1,
                    help='TwinExecutor threads in the many-twins trial (measured: 2 is no faster,'
                    ' the Python parts take turns on the GIL)')
    ap.add_argument('--cpu-trials', type=int, default=3,
                    help='twin processes the CPU share is the median of')
    ap.add_argument('--floor-twins', type=int, default=32,
                    help='also measure the ROS traffic of this many twins with no twin'
                    ' (0: skip)')
    ap.add_argument('--start-only', action='store_true',
                    help='only the start-up and input-loss trials (start_s, cold_start_s,'
                    ' lost_detected_pct)')
    ap.add_argument('--feeder-subscribes', action='store_true',
                    help="the many-twins feeder also subscribes to every twin's mesh_force"
                    ' (reliable): the twins then also pay for sending it')
    opts = ap.parse_args()
    EXECUTOR[0] = opts.executor
    SUBSCRIBE[0] = opts.feeder_subscribes
    THREADS[0] = opts.threads
    if opts.empty_sub:
        empty_subscriber(opts.prefix, opts.executor)
        return
    if opts.feed:
        feeder(opts.feed, opts.prefix, opts.duration, 0)
        return
    import rclpy
    from rclpy.context import Context
    from gear_twin.fe.basis import save_basis
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
    gs = load_gearset(default_gearset_path())
    tmp = tempfile.TemporaryDirectory()
    basis_file = opts.basis
    if not basis_file:
        basis_file = os.path.join(tmp.name, 'synthetic20.npz')
        save_basis(basis_file, synthetic_basis(gs, gs.model.n_modes))
    if opts.async_publish:     # before any rclpy context exists; inherited by the twin process
        os.environ['RMW_FASTRTPS_PUBLICATION_MODE'] = 'ASYNCHRONOUS'
    domain = 200 + os.getpid() % 30
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    print(f'gear set {gs.name}: internal rate {gs.model.internal_rate:g} Hz, {gs.model.n_modes}'
          f' modes, basis {opts.basis or "synthetic (timing only)"}; 1 kHz input,'
          f' 1 kHz output (defaults of config/twin_node.yaml); executor {opts.executor},'
          f' publication mode {os.environ.get("RMW_FASTRTPS_PUBLICATION_MODE", "default")}',
          flush=True)
    if opts.start_only:
        try:
            start_s, cold_s, pct = start_and_loss(ctx, basis_file, env, opts.duration)
        finally:
            rclpy.shutdown(context=ctx)
            tmp.cleanup()
        print(f'node: start_s={start_s:.2f} cold_start_s={cold_s:.1f}'
              f' lost_detected_pct={pct:.1f}')
        return
    try:
        us, dyn_us, win_us = twin_block_us(gs, basis_file)
        print(f'Twin.advance per 1 ms block ({int(gs.model.internal_rate / 1000)} samples,'
              f' {gs.model.n_modes} modes, rated load): {us:.1f} us, of which dynamics.advance'
              f' {dyn_us:.1f} us; Twin.advance_windows (the node path) {win_us:.1f} us;'
              f' load average {os.getloadavg()[0]:.2f}', flush=True)
        lat, st = in_process(ctx, basis_file, opts.duration)
        print(f'in-process: {lat.size} windows, latency p50 {np.percentile(lat, 50) * 1e3:.3f}'
              f' ms, p99 {np.percentile(lat, 99) * 1e3:.3f} ms, max {lat.max() * 1e3:.3f} ms;'
              f' twin skipped {st["skipped_s"]:.3f} s, lag {st["lag_s"] * 1e3:.1f} ms',
              flush=True)
        print(f'  in the input callbacks: {st["compute_s_per_s"] * 100:.1f} % of a core, of'
              f' which Twin.advance {st["core_s_per_s"] * 100:.1f} % (the node layer: the rest'
              ' plus the executor)', flush=True)
        # At the node's cadence (a wake-up per window) the core costs about twice its hot time
        # above: compare models and trees with bench/node_models.py, not across runs.
        print(f'  Twin.advance_windows at this cadence: {st["core_s_per_s"] * 1e3:.1f} us per'
              f' 1 ms window (hot, back to back: {win_us:.1f} us)', flush=True)
        # The machine is shared: CPU shares of one trial vary by a few points, so the figure
        # is the median of --cpu-trials twin processes (latencies of all of them pooled).
        trials = [cross_process(ctx, basis_file, opts.duration, env)
                  for _ in range(max(opts.cpu_trials, 1))]
        xlat = np.concatenate([t[0] for t in trials])
        cpus = sorted(t[1] for t in trials)
        cpu = float(np.median(cpus))
        print(f'cross-process: {xlat.size} windows, latency p50'
              f' {np.percentile(xlat, 50) * 1e3:.3f} ms, p99 {np.percentile(xlat, 99) * 1e3:.3f}'
              f' ms; twin process CPU {cpu * 100:.1f} % of one core (median of {len(cpus)}'
              f' processes: {", ".join(f"{c * 100:.1f}" for c in cpus)} %)', flush=True)
        _, cpu_alone = cross_process(ctx, basis_file, opts.duration, env, subscribe=False)
        print(f'  the same twin process with nothing subscribed to its outputs:'
              f' {cpu_alone * 100:.1f} %', flush=True)
        floor = {k: rclpy_floor(ctx, opts.duration, env, k) for k in ('single', 'twin')}
        print(f'rclpy floor: a process with two raw subscriptions and empty callbacks at 1 kHz'
              f' each uses {floor["single"] * 100:.1f} % of one core under'
              f' SingleThreadedExecutor, {floor["twin"] * 100:.1f} % under TwinExecutor; the'
              f' twin process above: {cpu * 100:.1f} %; load average {os.getloadavg()[0]:.2f}',
              flush=True)
        good = search(ctx, basis_file, opts, env, 0.0, 'default config')
        if opts.floor_twins > 0:
            n_fl = opts.floor_twins
            here, feed = transport_floor(ctx, n_fl, min(opts.duration, 4.0) + 1.5, env, 0)
            left = max(2.0 - here - feed, 0.0)
            print(f'transport floor of {n_fl} twins (their subscriptions, takes and two'
                  f' publishes per window, no twin): this process {here * 100:.0f} %, feeder'
                  f' {feed * 100:.0f} % of one core; the 2 cores leave {left * 100:.0f} %'
                  f' = {left / n_fl * 1e3:.1f} us per twin per ms for the twins themselves,'
                  f' against {win_us:.1f} us for Twin.advance_windows alone (hot, back to'
                  ' back)', flush=True)
        if opts.block > 0.0:
            from rclpy.parameter import Parameter
            blat, bst = in_process(ctx, basis_file, opts.duration,
                                   [Parameter('compute_block', value=opts.block)])
            _, bcpu = cross_process(ctx, basis_file, opts.duration, env, opts.block)
            print(f'with compute_block {opts.block:g} s: in-process latency p50'
                  f' {np.percentile(blat, 50) * 1e3:.3f} ms, p99'
                  f' {np.percentile(blat, 99) * 1e3:.3f} ms, skipped {bst["skipped_s"]:.3f} s;'
                  f' twin process CPU {bcpu * 100:.1f} % of one core', flush=True)
            search(ctx, basis_file, opts, env, opts.block, f'compute_block {opts.block:g} s')
        start_s, cold_s, pct = start_and_loss(ctx, basis_file, env, opts.duration)
    finally:
        rclpy.shutdown(context=ctx)
        tmp.cleanup()
    p50, p99 = np.percentile(lat, 50) * 1e3, np.percentile(lat, 99) * 1e3
    xp99 = np.percentile(xlat, 99) * 1e3 if xlat.size else float('nan')
    print(f'node: p50_ms={p50:.3f} p99_ms={p99:.3f} cross_process_p99_ms={xp99:.3f}'
          f' cpu_pct_1khz={cpu * 100:.1f} twins_realtime={good} start_s={start_s:.2f}'
          f' cold_start_s={cold_s:.1f} lost_detected_pct={pct:.1f}')


if __name__ == '__main__':
    main()
