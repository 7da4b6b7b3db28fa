"""
Benchmark: replay one hour of 1 kHz torque and speed (7.2 M messages) through the twin.

1. Builds the input bag: geometry_msgs/WrenchStamped ``/rig/torque`` and TwistStamped
   ``/rig/speed``, 1 kHz each for an hour (stamps 1 ms apart, receive times jittered), as a
   rosbag2 MCAP directory written in bulk by gear_twin.bag.
2. Peers on the same file, in the same run: the ``mcap`` library's reader and ``rosbags``'
   AnyReader (messages per second over the first 500 k messages), against gear_twin.bag's bulk
   reader + vectorised CDR decode over the whole bag; and the twin core alone (grid steps per
   second, Twin.advance on precomputed inputs), the floor for any replay.
3. Replays the bag with gear_twin.bag.replay.replay_bag: twin at the gear set's internal rate
   (default config: 50 kHz, 180 M steps), outputs at 100 Hz windows (mesh_force + window with
   instant/peak/min/mean), output bag = the 7.2 M inputs + 720 k outputs.

Last line: ``replay: input_msgs=<n> wall_s=<s> rtf=<r> out_mb=<m>`` (rtf: twin seconds per
wall second; target: one hour in <= 60 s, rtf >= 60).
"""

import argparse
import dataclasses
import os
from pathlib import Path
import shutil
import sys
import tempfile
import time

from gear_twin import bag
from gear_twin.bag import replay
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from geometry_msgs.msg import TwistStamped, WrenchStamped
import numpy as np
from rclpy.serialization import serialize_message

T0 = 1_765_000_000_000_000_000


def template(msg_type):
    m = msg_type()
    m.header.frame_id = 'input_shaft'
    return np.frombuffer(serialize_message(m), np.uint8)


def build_input(directory, hours):
    """Write the input bag in 10 s slabs; return (messages, seconds)."""
    tq, sp = template(WrenchStamped), template(TwistStamped)
    body_q = bag.cdr_header(bag.MessageBlock.from_array('', '', [0], tq[None, :]))[1][0]
    z = 4 + int(body_q) + 40                         # torque.z / angular.z byte offset
    rec = bag.BagRecorder(directory, background=False)
    qos = replay._qos('best_effort', 100)
    rec.add_topic('/rig/torque', 'geometry_msgs/msg/WrenchStamped', qos)
    rec.add_topic('/rig/speed', 'geometry_msgs/msg/TwistStamped', qos)
    rng = np.random.default_rng(0)
    n_total = int(hours * 3600 * 1000)
    slab = 10_000
    tic = time.perf_counter()
    for k in range(0, n_total, slab):
        i = np.arange(k, min(k + slab, n_total))
        t = i * 1e-3
        torque = 89.5 * (1.0 + 0.2 * np.sin(2 * np.pi * 0.05 * t)
                         + 0.05 * np.sin(2 * np.pi * 3.0 * t)) + rng.normal(0.0, 0.3, len(i))
        speed = 83.78 * (1.0 + 0.1 * np.sin(2 * np.pi * t / 600.0))
        blocks = []
        for name, tmpl, value, offset in (('/rig/torque', tq, torque, 0),
                                          ('/rig/speed', sp, speed, 300_000)):
            stamp = T0 + i * 1_000_000 + offset
            rows = np.tile(tmpl, (len(i), 1))
            rows[:, 4:8] = (stamp // 10 ** 9).astype('<i4').view(np.uint8).reshape(-1, 4)
            rows[:, 8:12] = (stamp % 10 ** 9).astype('<u4').view(np.uint8).reshape(-1, 4)
            rows[:, z:z + 8] = value.astype('<f8').view(np.uint8).reshape(-1, 8)
            recv = stamp + 200_000 + rng.integers(0, 100_000, len(i))
            blocks.append(bag.MessageBlock.from_array(name, '', recv, rows))
        rec.write_blocks(blocks)
    rec.close()
    if rec.error:
        raise SystemExit(f'bench: writing the input bag failed: {rec.error}')
    return rec.message_count, time.perf_counter() - tic


def peer_mcap(path, limit):
    from mcap.reader import make_reader
    tic = time.perf_counter()
    n = 0
    with open(path, 'rb') as fh:
        for _ in make_reader(fh).iter_messages():
            n += 1
            if n >= limit:
                break
    return n / (time.perf_counter() - tic)


def peer_rosbags(directory, limit):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_typestore, Stores
    tic = time.perf_counter()
    n = 0
    with AnyReader([Path(directory)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        for _ in r.messages():
            n += 1
            if n >= limit:
                break
    return n / (time.perf_counter() - tic)


def bulk_decode(directory):
    tic = time.perf_counter()
    n = 0
    total = 0.0
    for block in bag.iter_blocks(directory):
        _, body = bag.cdr_header(block)
        total += float(bag.cdr_float64(block, body + 40).sum())
        n += len(block.t_ns)
    return n / (time.perf_counter() - tic), n


def twin_only(gearset, seconds=20.0):
    from gear_twin.twin.twin import Twin
    twin = Twin(gearset)
    rate = twin.rate
    n = int(seconds * rate)
    t = np.arange(n) / rate
    torque = 89.5 * (1 + 0.2 * np.sin(2 * np.pi * 0.05 * t))
    speed = np.full(n, 83.78)
    twin.advance(torque[:1000], speed[:1000])
    block = int(2.0 * rate)
    tic = time.perf_counter()
    for k in range(0, n, block):
        twin.advance(torque[k:k + block], speed[k:k + block])
    return n / (time.perf_counter() - tic), rate


def main():
    p = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    p.add_argument('--hours', type=float, default=1.0)
    p.add_argument('--internal-rate', type=float, default=None,
                   help='override the gear set internal rate (Hz; default: the config 50 kHz)')
    p.add_argument('--output-rate', type=float, default=replay.DEFAULT_OUTPUT_RATE)
    p.add_argument('--dir', default=None, help='work directory (default: a temporary one)')
    p.add_argument('--keep', action='store_true', help='keep the bags')
    opts = p.parse_args()
    gearset = load_gearset(default_gearset_path())
    if opts.internal_rate:
        gearset = dataclasses.replace(gearset, model=dataclasses.replace(
            gearset.model, internal_rate=opts.internal_rate))
    work = Path(opts.dir or tempfile.mkdtemp(prefix='gear_twin_bench_replay_'))
    work.mkdir(parents=True, exist_ok=True)
    src, out = work / 'hour', work / 'hour_replayed'
    for d in (src, out):
        shutil.rmtree(d, ignore_errors=True)
    try:
        n_in, build_s = build_input(src, opts.hours)
        size_in = sum(f.stat().st_size for f in src.glob('*.mcap')) / 1e6
        print(f'input bag: {n_in} messages, {size_in:.1f} MB, written in {build_s:.2f} s '
              f'({n_in / build_s / 1e6:.2f} M msg/s, BagRecorder.write_blocks)')
        limit = 500_000
        mcap_rate = peer_mcap(src / 'hour_0.mcap', limit)
        rosbags_rate = peer_rosbags(src, limit)
        mine_rate, n_read = bulk_decode(src)
        print(f'read peers ({limit} msgs): mcap reader {mcap_rate / 1e6:.3f} M msg/s, rosbags '
              f'AnyReader {rosbags_rate / 1e6:.3f} M msg/s')
        print(f'gear_twin.bag bulk read + CDR decode ({n_read} msgs): {mine_rate / 1e6:.2f} M '
              f'msg/s = {mine_rate / mcap_rate:.0f}x mcap, {mine_rate / rosbags_rate:.0f}x '
              'rosbags')
        core_rate, rate = twin_only(gearset)
        core_s = opts.hours * 3600 * rate / core_rate
        print(f'twin core alone: {core_rate / 1e6:.2f} M steps/s at {rate:g} Hz -> '
              f'{core_s:.1f} s per {opts.hours:g} h (floor for the replay)')
        cpu0 = time.process_time()
        s = replay.replay_bag(src, gearset, out_dir=out, output_rate=opts.output_rate)
        cpu = time.process_time() - cpu0
        print(s.text())
        print(f'replay wall {s.wall_seconds:.2f} s, cpu {cpu:.1f} s over all threads of which '
              f'{s.core_cpu_seconds:.1f} s in the twin core; twin core floor {core_s:.1f} s: '
              f'replay wall = {s.wall_seconds / core_s:.2f}x the core alone; output rate '
              f'{s.output_rate:g} Hz; load average {os.getloadavg()[0]:.1f} on '
              f'{os.cpu_count()} cores')
        print(f'replay: input_msgs={s.input_messages} wall_s={s.wall_seconds:.2f} '
              f'rtf={s.real_time_factor:.1f} out_mb={s.out_bytes / 1e6:.1f}')
    finally:
        if not opts.keep and opts.dir is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
