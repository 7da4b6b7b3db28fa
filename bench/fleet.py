"""
Benchmark: a fleet of generated bags on a Dask LocalCluster against the same replays in series.

1. Writes ``--bags`` bags (default 8) of ``--seconds`` (default 300 s) of 1 kHz torque and speed
   each: the test drive cycle (gear_twin.ros.drive) at a different load per bag, in rig folders.
2. Peer, in the same run: the same task function (gear_twin.bag.fleet.replay_task, i.e. replay_bag
   with the fleet's observer) over every bag one after the other in this process: serial_s.
3. The fleet: fleet.local_cluster(W) (LocalCluster of W processes, one thread each), the workers
   warmed up first (twin kernels loaded: the start-up is reported, not counted), then
   gear_twin.bag.fleet.run_fleet over the folder (hashing, model plugin, tasks, Parquet): wall_s.
4. Checks every row against the serial row bit for bit, and reports what bounds the speed-up:
   the workers' busy share (task wall time / (W x wall_s)), the tasks' CPU share (CPU / wall:
   below 1 when other processes take the cores) and the serial replay's own CPU use (its
   output thread overlaps the core: it uses more than one core by itself), the cores the run
   got in each phase and the efficiency it would have with W x the serial run's cores. On a
   shared machine with Linux autogroup every process of one session shares one CPU weight: more
   worker processes do not get more of the machine.

Last line: ``fleet: bags=<n> workers=<w> wall_s=<s> serial_s=<t> speedup=<t/s>
efficiency=<speedup/w>`` (target efficiency >= 0.85 on 2 workers).
"""

import argparse
import logging
import os
from pathlib import Path
import shutil
import sys
import tempfile
import time

from gear_twin.bag import fleet
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.twin.drive_cycle import drive_cycle
import numpy as np

T0 = 1_765_000_000_000_000_000
COMPARED = fleet.SUMMARY_FLOATS + ('accepted_torque', 'accepted_speed', 'resonance_seconds',
                                   'damage_per_tooth_pinion', 'damage_per_tooth_wheel',
                                   'gaps_torque', 'gaps_speed')


def build(root, gearset, n, seconds):
    paths = []
    for i in range(n):
        t, torque, speed = drive_cycle(gearset, seconds, 1000.0)
        path = Path(root) / f'rig{i % 4 + 1}' / f'run{i // 4 + 1:03d}'
        fleet.write_input_bag(path, T0 + i * 3_600 * 10 ** 9 + np.round(t * 1e9).astype(
            np.int64), (0.7 + 0.1 * i) * torque, speed)
        paths.append(path)
    return paths


def load():
    return f'load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores'


def _autogroup():
    """Linux autogroup: on, all processes of one session share one CPU weight."""
    try:
        return Path('/proc/sys/kernel/sched_autogroup_enabled').read_text().strip()
    except OSError:
        return 'unknown'


def main():
    p = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    p.add_argument('--bags', type=int, default=8)
    p.add_argument('--seconds', type=float, default=300.0, help='input seconds per bag')
    p.add_argument('--workers', type=int, default=2)
    opts = p.parse_args()
    from distributed import Client
    gearset = load_gearset(default_gearset_path())
    tmp = Path(tempfile.mkdtemp(prefix='gear_twin_bench_fleet_'))
    try:
        tic = time.perf_counter()
        bags = build(tmp / 'bags', gearset, opts.bags, opts.seconds)
        print(f'{opts.bags} bags of {opts.seconds:g} s at 1 kHz written in '
              f'{time.perf_counter() - tic:.1f} s', flush=True)
        fleet.warm_worker(gearset)

        print(f'serial: {load()}', flush=True)
        model = fleet.FleetModel(gearset, None, fleet.run_key(gearset))
        serial, serial_cpu = {}, 0.0
        tic = time.perf_counter()
        for b in bags:
            c0 = time.process_time()
            serial[str(b)] = fleet.replay_task(fleet.BagJob(str(b), fleet.bag_hash(b)), model)
            serial_cpu += time.process_time() - c0
        serial_s = time.perf_counter() - tic
        print(f'serial: {serial_s:.2f} s wall, {serial_cpu:.2f} s CPU (all threads) = '
              f'{serial_cpu / serial_s:.2f} cores; {load()}', flush=True)

        tic = time.perf_counter()
        cluster = fleet.local_cluster(opts.workers, silence_logs=logging.ERROR)
        client = Client(cluster)
        client.run(fleet.warm_worker, gearset)
        print(f'cluster start + warm-up: {time.perf_counter() - tic:.1f} s', flush=True)
        print(f'fleet: {load()}', flush=True)
        try:
            res = fleet.run_fleet(client, [tmp / 'bags'], tmp / 'fleet.parquet', gearset)
        finally:
            client.close()
            cluster.close()
        wall_s = res.wall_seconds
        print(res.text())
        rows = {r['path']: r for r in res.rows}
        bad = [(k, name) for k, ref in serial.items() for name in COMPARED
               if rows[k][name] != ref[name]]
        if res.failed or bad:
            raise SystemExit(f'bench: fleet rows differ from the serial replays: {bad[:5]} '
                             f'(failed {res.failed})')
        print(f'all {len(rows)} rows equal the serial replays bit for bit '
              f'({len(COMPARED)} columns each)')
        task_wall = sum(r['wall_s'] for r in rows.values())
        task_cpu = sum(r['cpu_s'] for r in rows.values())
        speedup = serial_s / wall_s
        serial_cores, fleet_cores = serial_cpu / serial_s, task_cpu / wall_s
        print(f'bounds: workers busy {task_wall / (opts.workers * wall_s):.2f} of wall, task '
              f'CPU share {task_cpu / task_wall:.2f} (CPU/wall per task process), serial '
              f'task wall {sum(r["wall_s"] for r in serial.values()):.2f} s vs fleet task '
              f'wall {task_wall:.2f} s; {load()}')
        print(f'cores used: serial {serial_cores:.2f}, fleet {fleet_cores:.2f} (the tasks) of '
              f'{os.cpu_count()}; CPU time serial {serial_cpu:.1f} s, fleet tasks '
              f'{task_cpu:.1f} s (CPU efficiency {serial_cpu / task_cpu:.2f}); efficiency with '
              f'{opts.workers} x the cores of the serial run '
              f'{speedup * serial_cores / fleet_cores:.2f}; sched_autogroup {_autogroup()}')
        print(f'fleet: bags={opts.bags} workers={opts.workers} wall_s={wall_s:.2f} '
              f'serial_s={serial_s:.2f} speedup={speedup:.2f} '
              f'efficiency={speedup / opts.workers:.2f}')
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
