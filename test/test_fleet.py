"""
Tests of gear_twin.bag.fleet on a LocalCluster(n_workers=2, processes=True) against single replays.

The second method for every number of a row is gear_twin.bag.replay.replay_bag run here, in this
process, on the same bag (the fleet's values must be bit-identical); the resonance band times
and gaps against closed forms on a bag with a linear speed ramp and a known hole; the bag hash
against the ``sha256sum`` tool; the per-gearbox sums against the single replays summed in time
order. Bags are generated (a few seconds of 1 kHz input, or 100 Hz for the longer ones).
"""

import hashlib
import importlib.util
import logging
import math
import os
from pathlib import Path
import shutil
import signal
import subprocess
import threading
import time

from gear_twin.bag import bag_files
from gear_twin.bag import fleet
from gear_twin.bag.replay import replay_bag
from gear_twin.cli.fleet import main as fleet_main
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.twin.inputs import REJECT_REASONS
import numpy as np
import pyarrow.parquet as pq
import pytest

T0 = 1_765_000_000_000_000_000
BENCH_NODE = Path(__file__).resolve().parents[1] / 'bench' / 'node.py'


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


@pytest.fixture(scope='module')
def client(gearset):
    """Two worker processes, one thread each; the twin's kernels compiled here first."""
    from distributed import Client
    fleet.warm_worker(gearset)          # the twin's kernels compiled (cached) here first
    cluster = fleet.local_cluster(2, silence_logs=logging.CRITICAL)     # a LocalCluster
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def drive(gearset, seconds, rate=1000.0, load=1.0, t0=T0, rpm=None):
    """(stamps ns, torque N m, speed rad/s): rated torque x load with ripple, speed ramp."""
    n = int(round(seconds * rate)) + 1
    t = np.arange(n) / rate
    torque = load * gearset.rating.torque * (1.0 + 0.1 * np.sin(2 * np.pi * 3.0 * t))
    if rpm is None:
        speed = gearset.rating.speed * (1.0 + 0.05 * t / seconds)
    else:
        speed = (rpm[0] + (rpm[1] - rpm[0]) * t / seconds) * math.pi / 30.0
    return t0 + np.round(t * 1e9).astype(np.int64), torque, speed


def make_bag(path, gearset, seconds=3.0, split_seconds=None, **kw):
    stamps, torque, speed = drive(gearset, seconds, **kw)
    fleet.write_input_bag(path, stamps, torque, speed, split_seconds=split_seconds)
    return Path(path)


def single_file_bag(directory, target):
    """Copy the one storage file of a bag directory to target (a single-file .mcap bag)."""
    (src,) = bag_files(directory)
    shutil.copy(src, target)
    shutil.rmtree(directory)
    return Path(target)


def fleet_of(tmp_path, gearset):
    """rigA: run1 + run2 (split into 3 files), rigB: run1 (other load) + a corrupt file."""
    root = tmp_path / 'bags'
    a1 = make_bag(root / 'rigA' / 'run1', gearset, load=1.0)
    a2 = make_bag(root / 'rigA' / 'run2', gearset, load=1.1, t0=T0 + 3_600 * 10 ** 9,
                  split_seconds=1.0)
    b1 = make_bag(root / 'rigB' / 'run1', gearset, load=1.3)
    bad = root / 'rigB' / 'broken.mcap'
    bad.write_bytes(b'\x89MCAP0\r\n' + bytes(range(256)) * 40)
    return root, [a1, a2, b1], bad


def assert_row_is_the_replay(row, summary, core_teeth=None):
    for name in fleet.SUMMARY_FLOATS:
        assert row[name] == float(getattr(summary, name)), name
    assert row['accepted_torque'] == summary.accepted['torque']
    assert row['accepted_speed'] == summary.accepted['speed']
    for r in REJECT_REASONS:
        assert row[f'rejected_{r}'] == summary.rejected[r], r
    assert row['windows'] == summary.windows
    assert row['input_messages'] == summary.input_messages
    assert row['warnings'] == list(summary.warnings)
    # per-tooth damage: its maximum is the worst tooth's damage the summary reports
    assert max(row['damage_per_tooth_pinion']) == row['damage_pinion']
    assert max(row['damage_per_tooth_wheel']) == row['damage_wheel']
    if core_teeth:
        assert len(row['damage_per_tooth_pinion']) == core_teeth[0]
        assert len(row['damage_per_tooth_wheel']) == core_teeth[1]


# --------------------------------------------------------------------------------------------
# without a cluster
# --------------------------------------------------------------------------------------------

def test_bags_are_found_split_bags_are_one_and_outputs_are_skipped(tmp_path, gearset):
    root = tmp_path / 'root'
    split = make_bag(root / 'rig1' / 'day1', gearset, seconds=2.5, split_seconds=1.0)
    assert len(bag_files(split)) >= 2
    loose = single_file_bag(make_bag(root / 'rig1' / 'tmp', gearset, seconds=0.5),
                            root / 'rig1' / 'loose.mcap')
    make_bag(root / '.hidden' / 'x', gearset, seconds=0.5)
    out = root / 'outputs'
    make_bag(out / 'y', gearset, seconds=0.5)
    # a killed recording: storage files named <dir>_<n>.mcap without metadata.yaml
    killed = make_bag(root / 'rig2' / 'rec', gearset, seconds=0.5)
    (killed / 'metadata.yaml').unlink()
    assert fleet.find_bags([root], exclude=[out]) == [split, loose, killed]
    assert fleet.find_bags([loose, split, loose]) == [split, loose]
    assert len(fleet.find_bags([root])) == 4
    (tmp_path / 'empty').mkdir()
    (tmp_path / 'notes.txt').write_text('x')
    for bad, text in ((tmp_path / 'nope', 'no such file'), (tmp_path / 'empty', 'no bag'),
                      (tmp_path / 'notes.txt', 'not a bag')):
        with pytest.raises(fleet.FleetError, match=text):
            fleet.find_bags([bad])


@pytest.mark.skipif(shutil.which('sha256sum') is None, reason='sha256sum not installed')
def test_bag_hash_is_the_sha256sum_of_the_files(tmp_path, gearset):
    split = make_bag(tmp_path / 'split', gearset, seconds=2.5, split_seconds=1.0)
    names = [f.name for f in bag_files(split)]
    listing = subprocess.run(['sha256sum'] + names, cwd=split, check=True,
                             capture_output=True).stdout
    assert fleet.bag_hash(split) == hashlib.sha256(listing).hexdigest()
    one = single_file_bag(make_bag(tmp_path / 'one', gearset, seconds=0.5), tmp_path / 'a.mcap')
    out = subprocess.run(['sha256sum', str(one)], check=True, capture_output=True, text=True)
    assert fleet.bag_hash(one) == out.stdout.split()[0]
    assert fleet.hash_task(str(tmp_path / 'gone'), 0, 0)[0] is None


def test_band_times_and_gaps_against_closed_forms(tmp_path, gearset):
    """Linear ramp 2200 -> 3300 rpm through mesh mode x2; a 0.8 s hole in torque; a NaN."""
    seconds, rpm = 4.0, (2200.0, 3300.0)      # the x2 band (2237-2734 rpm) inside
    stamps, torque, speed = drive(gearset, seconds, rpm=rpm)
    torque[100] = np.nan
    keep = np.ones(stamps.size, bool)
    keep[1001:1800] = False                     # torque samples 1.001 .. 1.799 s missing
    path = tmp_path / 'ramp'
    fleet.write_input_bag(path, stamps[keep], torque[keep], speed, speed_stamps_ns=stamps)
    model = fleet.FleetModel(gearset, None, 'k')
    row = fleet.replay_task(fleet.BagJob(str(path), fleet.bag_hash(path)), model)
    assert row['status'] == 'ok', row['error']
    summary = replay_bag(path, gearset)
    assert_row_is_the_replay(row, summary, (gearset.pinion.teeth, gearset.wheel.teeth))
    assert row['rejected_non_finite'] == 1
    # gaps: one in torque, from sample 1000 to 1800 (0.8 s > 0.5 s), none in speed
    assert (row['gaps_torque'], row['gaps_speed']) == (1, 0)
    assert row['gap_seconds'] == row['gap_max_seconds'] == pytest.approx(0.8, abs=1e-12)
    assert row['t_start'] == stamps[0] and row['t_end'] == stamps[-1]
    # resonance bands: the ramp is linear in time on the twin's grid (same origin as stamps)
    from gear_twin.twin.factory import make_core
    res = make_core(gearset).resonance
    f_mesh = res.modes[0].frequency
    rate = gearset.model.internal_rate
    w0, w1 = (r * math.pi / 30.0 for r in rpm)
    twin = row['twin_seconds']
    assert twin == pytest.approx(seconds, abs=0.011)
    by_label = dict(zip(row['resonance_bands'], row['resonance_seconds']))
    assert len(by_label) == len(res.modes) * res.harmonics
    for h in range(1, res.harmonics + 1):
        lo = 2 * math.pi * f_mesh * (1 - res.band) / (h * res.teeth)
        hi = 2 * math.pi * f_mesh * (1 + res.band) / (h * res.teeth)
        # time at which w(t) = w0 + (w1 - w0) t / seconds lies in [lo, hi], t in (0, twin]
        t_lo = np.clip((lo - w0) / (w1 - w0) * seconds, 0.0, twin)
        t_hi = np.clip((hi - w0) / (w1 - w0) * seconds, 0.0, twin)
        got = by_label[f'mesh mode ({f_mesh:.1f} Hz) x{h}']
        assert got == pytest.approx(t_hi - t_lo, abs=2.0 / rate), h
    assert by_label[f'mesh mode ({f_mesh:.1f} Hz) x2'] > 1.0      # the band really is crossed


def test_accumulation_and_group_patterns():
    rows = [dict(fleet._empty_row(p, h, 'k'), status='ok', t_start=t, t_end=t + 10,
                 damage_pinion=d, damage_wheel=2 * d, twin_seconds=10.0,
                 peak_force_dynamic=f, peak_dynamic_factor=1.0, max_root_stress_pinion=1.0,
                 max_root_stress_wheel=1.0, max_contact_stress=1.0)
            for p, h, t, d, f in (('/d/rig17/b.mcap', 'b', 200, 0.25, 5.0),
                                  ('/d/rig17/a.mcap', 'a', 100, 0.125, 7.0),
                                  ('/d/rig2/c.mcap', 'c', 50, 0.5, 1.0))]
    rows.append(fleet._empty_row('/d/rig2/bad.mcap', None, 'k'))
    groups = {g['group']: g for g in fleet.accumulate(rows, 'parent')}
    assert [r['cum_damage_pinion'] for r in rows] == [0.375, 0.125, 0.5, None]
    g = groups['rig17']
    assert (g['bags'], g['bags_failed']) == (2, 0)
    assert (g['damage_pinion'], g['damage_wheel']) == (0.375, 0.75)
    assert (g['t_start'], g['t_end'], g['peak_force_dynamic']) == (100, 210, 7.0)
    assert g['life_remaining_pinion'] == 20.0 * (1 - 0.375) / 0.375
    assert groups['rig2']['bags_failed'] == 1
    assert fleet.group_of('/d/rig17/x/a.mcap', r'rig(\d+)') == '17'
    assert fleet.group_of('/d/rig17/x/a.mcap', r'rig\d+') == 'rig17'
    assert fleet.group_of('/d/x/a.mcap', r'rig(\d+)') is None
    assert fleet.group_of('/d/x/a.mcap', 'none') == ''
    with pytest.raises(fleet.FleetError, match='not a regular expression'):
        fleet.check_group_by('rig(')


def test_a_table_that_is_not_a_fleet_table_is_refused(tmp_path):
    import pyarrow as pa
    other = tmp_path / 'other.parquet'
    pq.write_table(pa.table({'a': [1]}), other)
    with pytest.raises(fleet.FleetError, match='not a gear_twin fleet table'):
        fleet.read_table(other)
    junk = tmp_path / 'junk.parquet'
    junk.write_bytes(b'not parquet')
    with pytest.raises(fleet.FleetError, match='not a readable Parquet file'):
        fleet.read_table(junk)


# --------------------------------------------------------------------------------------------
# on the cluster
# --------------------------------------------------------------------------------------------

def test_fleet_equals_single_replays_with_a_corrupt_bag_and_reruns(tmp_path, gearset, client):
    root, good, bad = fleet_of(tmp_path, gearset)
    out = tmp_path / 'fleet.parquet'
    res = fleet.run_fleet(client, [root], out, gearset, bags_out=tmp_path / 'outbags')
    assert (res.bags, res.ran, res.skipped, res.failed) == (4, 4, 0, 1)
    rows = {r['path']: r for r in fleet.read_table(out)}
    assert len(rows) == 4
    summaries = {}
    for p in good:
        row = rows[str(p)]
        assert row['status'] == 'ok' and row['error'] is None
        summaries[p] = s = replay_bag(p, gearset)
        assert_row_is_the_replay(row, s)
        assert row['bag_hash'] == fleet.bag_hash(p)
        assert row['worker'].startswith('tcp://')
        assert Path(row['out_bag']).is_dir() and bag_files(row['out_bag'])
    broken = rows[str(bad)]
    assert broken['status'] == 'failed' and str(bad) in broken['error']
    # the per-gearbox table: the single replays summed in time order
    groups = {g['group']: g for g in pq.read_table(fleet.groups_path(out)).to_pylist()}
    a1, a2, b1 = (summaries[p] for p in good)
    assert groups['rigA']['damage_pinion'] == a1.damage_pinion + a2.damage_pinion
    assert groups['rigA']['damage_wheel'] == a1.damage_wheel + a2.damage_wheel
    assert rows[str(good[1])]['cum_damage_wheel'] == a1.damage_wheel + a2.damage_wheel
    assert groups['rigB']['bags_failed'] == 1
    assert groups['rigB']['damage_wheel'] == b1.damage_wheel
    # the model went to every worker once, as a worker plugin, removed after the run
    assert res.model_key.startswith('gear_twin-model-') and res.model_workers == 2
    assert not any(client.run(fleet.holds_model, res.model_key).values())
    # local_cluster's workers run without Dask's MALLOC_TRIM_THRESHOLD_ (see its docstring)
    assert set(client.run(os.getenv, 'MALLOC_TRIM_THRESHOLD_').values()) == {None}

    # re-run: only the failed bag is redone; finished rows are kept as they were
    before = {p: r['finished_at'] for p, r in rows.items()}
    res2 = fleet.run_fleet(client, [root], out, gearset, bags_out=tmp_path / 'outbags')
    assert (res2.ran, res2.skipped, res2.failed) == (1, 3, 1)
    after = {r['path']: r['finished_at'] for r in fleet.read_table(out)}
    assert all(after[str(p)] == before[str(p)] for p in good)
    assert after[str(bad)] > before[str(bad)]
    # a new bag and a copy of an old one (same content: not done twice)
    make_bag(root / 'rigB' / 'run2', gearset, load=0.9, t0=T0 + 7_200 * 10 ** 9)
    shutil.copytree(good[0], root / 'rigC' / 'copy')
    res3 = fleet.run_fleet(client, [root], out, gearset)
    assert (res3.ran, res3.skipped, res3.duplicates) == (2, 3, 1)
    assert len(fleet.read_table(out)) == 5


def test_basis_and_cli_on_the_cluster(tmp_path, gearset, client, capsys):
    spec = importlib.util.spec_from_file_location('gear_twin_bench_node', BENCH_NODE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    basis = mod.synthetic_basis(gearset, 20)
    p = make_bag(tmp_path / 'b' / 'rig9' / 'run', gearset, seconds=1.0)
    res = fleet.run_fleet(client, [tmp_path / 'b'], tmp_path / 'f.parquet', gearset, basis)
    (row,) = res.rows
    assert row['status'] == 'ok', row['error']
    assert_row_is_the_replay(row, replay_bag(p, gearset, basis=basis))
    assert row['basis_hash'] == fleet._basis_hash(basis) != ''
    assert len(row['resonance_bands']) == 4 * 21          # mesh mode + 20 body modes
    # the console script against the same cluster, with a corrupt bag: exit code 1
    (tmp_path / 'b' / 'rig9' / 'bad.mcap').write_bytes(b'garbage')
    rc = fleet_main(['gear_twin_fleet', str(tmp_path / 'b'), '--out',
                     str(tmp_path / 'cli.parquet'), '--scheduler',
                     client.scheduler.address, '--no-progress', '--output-rate', '200'])
    text = capsys.readouterr().out
    assert rc == 1
    assert '2 found: 2 replayed, 0 already done, 0 duplicate content, 1 failed' in text
    assert 'bad.mcap' in text
    cli_rows = {r['path']: r for r in fleet.read_table(tmp_path / 'cli.parquet')}
    assert_row_is_the_replay(cli_rows[str(p)], replay_bag(p, gearset, output_rate=200.0))
    assert cli_rows[str(p)]['run_key'] != row['run_key']     # other options, other key


def test_a_killed_worker_is_retried_and_gives_the_same_result(tmp_path, gearset, client):
    """SIGKILL the worker process while it executes a replay; Dask retries it elsewhere."""
    for i in range(3):
        make_bag(tmp_path / 'k' / f'run{i}', gearset, seconds=60.0, rate=100.0, load=1.0 + 0.1 * i)
    out = tmp_path / 'k.parquet'
    pids = client.run(os.getpid)
    box = {}
    thread = threading.Thread(target=lambda: box.update(
        res=fleet.run_fleet(client, [tmp_path / 'k'], out, gearset)), daemon=True)
    thread.start()
    victim = killed_key = None
    deadline = time.monotonic() + 120.0
    while victim is None and thread.is_alive() and time.monotonic() < deadline:
        for worker, keys in client.run(fleet.executing).items():
            replays = [k for k in keys if k.startswith('gear_twin-replay-')]
            if replays:
                os.kill(pids[worker], signal.SIGKILL)      # mid-replay: it was executing
                victim, killed_key = worker, replays[0]
                break
        else:
            time.sleep(0.02)
    assert victim is not None, 'no replay was seen executing'
    thread.join(300.0)
    assert not thread.is_alive(), 'the fleet run did not finish after the worker was killed'
    res = box['res']
    assert res.failed == 0, [r['error'] for r in res.rows]
    assert all(r['status'] == 'ok' for r in res.rows) and len(res.rows) == 3
    (row,) = [r for r in res.rows if killed_key.startswith(
        f'gear_twin-replay-{r["bag_hash"][:24]}')]
    assert row['worker'] != victim                      # computed again, by another process
    assert_row_is_the_replay(row, replay_bag(row['path'], gearset))
    assert victim not in client.run(os.getpid)          # that worker process is gone
