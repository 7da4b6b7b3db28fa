"""
Fleet analysis on Dask: replay many bags on many machines into one Parquet table.

One Dask task per bag (a split rosbag2 directory is one bag, a directory of bags expands), each
the offline replay of :func:`gear_twin.bag.replay.replay_bag` with the same input validation and
the same numbers as ``gear_twin_replay`` (the task calls that function; nothing is re-implemented).
The gear set and the modal basis go to each worker once, as a worker plugin
(:class:`ModelPlugin`, also handed to workers that join or restart later), never per task.

The table has one row per bag (keyed by the SHA-256 of its storage files, see
:func:`bag_hash`): path, hash, time span, samples accepted and rejected by reason, gaps, peaks
of dynamic force, K, root and contact stress, damage increment and remaining life per gear (and
per tooth as list columns), seconds within each resonance band, twin version, config and basis
hashes; a failed bag is a row with ``status = 'failed'`` and its ``error``. Rows of one gearbox
(``group``, from ``--group-by``) are accumulated in time order (``cum_damage_*``) and
summarised in a second table (``<out>_groups.parquet``). Re-running with the same output redoes
only the bags that are missing or failed, or whose run key (twin version, config, basis, replay
options) changed. A worker lost mid-task is retried by Dask on another worker; the task is a
pure function of its inputs and its output bag is written under a temporary name and renamed,
so the retried result is the same.

No argparse here: the command line is :mod:`gear_twin.cli.fleet`.
"""

from dataclasses import dataclass
import hashlib
import json
import math
import os
from pathlib import Path
import re
import shutil
import sys
import time
from typing import Optional, Tuple
import uuid

from distributed.diagnostics.plugin import WorkerPlugin
from gear_twin import __version__
from gear_twin.twin.inputs import InputConfig, REJECT_REASONS
import numpy as np

#: Version of the table layout (column set and meanings).
TABLE_FORMAT = 1
#: Accepted samples of one stream further apart than this are a gap (s), as the node counts.
MAX_GAP = InputConfig.max_gap
BAG_SUFFIXES = ('.mcap', '.db3')
_READ_BYTES = 1 << 20


class FleetError(RuntimeError):
    """The fleet run cannot start (bad path, unreadable table, no scheduler): a clear message."""


# --------------------------------------------------------------------------------------------
# bags: discovery and content hash
# --------------------------------------------------------------------------------------------

def is_bag_directory(path):
    """
    Return True when a directory is one rosbag2 bag (not a folder of bags).

    A bag directory holds ``metadata.yaml``, or only storage files named ``<dir>_<n>.mcap`` /
    ``.db3`` (a recording killed before it wrote its metadata).
    """
    path = Path(path)
    if (path / 'metadata.yaml').is_file():
        return True
    files = [p for p in path.iterdir() if p.is_file() and p.suffix in BAG_SUFFIXES]
    pattern = re.compile(re.escape(path.name) + r'_\d+')
    return bool(files) and all(pattern.fullmatch(p.stem) for p in files)


def find_bags(paths, exclude=()):
    """
    Expand bag files and directories into a sorted list of bags (Paths).

    A ``.mcap`` / ``.db3`` file is a bag; a bag directory (``is_bag_directory``: split files
    included) is one bag; any other directory is searched recursively (hidden entries and the
    ``exclude`` directories, e.g. the output bags, skipped). Raises FleetError naming a path
    that does not exist, is not a bag, or holds none.
    """
    skip = {Path(p).resolve() for p in exclude if p is not None}
    found = []

    def walk(d):
        if d.resolve() in skip:
            return
        if is_bag_directory(d):
            found.append(d)
            return
        for child in sorted(d.iterdir()):
            if child.name.startswith('.'):
                continue
            if child.is_dir():
                walk(child)
            elif child.is_file() and child.suffix in BAG_SUFFIXES:
                found.append(child)

    for p in paths:
        p = Path(p)
        if p.is_file():
            if p.suffix not in BAG_SUFFIXES:
                raise FleetError(f'{p}: not a bag (expected an .mcap or .db3 file or a rosbag2 '
                                 'directory)')
            found.append(p)
        elif p.is_dir():
            before = len(found)
            walk(p)
            if len(found) == before:
                raise FleetError(f'{p}: no bag in this directory (no metadata.yaml, .mcap or '
                                 '.db3 file below it)')
        else:
            raise FleetError(f'{p}: no such file or directory')
    unique = {}
    for p in found:
        unique.setdefault(p.resolve(), p)
    return sorted(unique.values(), key=lambda p: str(p))


def _file_sha256(path):
    h = hashlib.sha256()
    with open(path, 'rb') as f:
        while True:
            chunk = f.read(_READ_BYTES)
            if not chunk:
                break
            h.update(chunk)
    return h.hexdigest()


def bag_hash(path):
    """
    Return the content hash of a bag (hex SHA-256), the key of its row.

    A single file: the SHA-256 of its bytes (= ``sha256sum FILE``). A directory: the SHA-256
    of the ``sha256sum`` listing of its storage files in bag order (``<hex>  <name>`` lines),
    so ``sha256sum bag_0.mcap bag_1.mcap | sha256sum`` run inside it gives the same value;
    metadata.yaml is not hashed (a reindex does not change the data).
    """
    from gear_twin import bag
    path = Path(path)
    if path.is_file():
        return _file_sha256(path)
    listing = ''.join(f'{_file_sha256(f)}  {f.relative_to(path).as_posix()}\n'
                      for f in bag.bag_files(path))
    return hashlib.sha256(listing.encode()).hexdigest()


def hash_task(path, size, mtime_ns):
    """Dask task: (hash, None) or (None, error text) of a bag; size/mtime key the task."""
    try:
        return bag_hash(path), None
    except (OSError, ValueError) as exc:
        return None, f'cannot read {path}: {type(exc).__name__}: {exc}'


def _stat_key(path):
    """Return (total size, newest mtime ns) of a bag path (what changes when it is rewritten)."""
    p = Path(path)
    try:
        files = [p] if p.is_file() else [f for f in p.iterdir() if f.is_file()]
        stats = [f.stat() for f in files]
    except OSError:
        return -1, -1
    return sum(s.st_size for s in stats), max((s.st_mtime_ns for s in stats), default=0)


# --------------------------------------------------------------------------------------------
# what the worker computes for one bag
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FleetModel:
    """The gear set and basis every task uses (scattered to the workers once) and its key."""

    gearset: object
    basis: object = None
    run_key: str = ''


@dataclass(frozen=True)
class BagJob:
    """One task: the bag, its hash, where its output bag goes and the replay options."""

    path: str
    bag_hash: str
    out_bag: Optional[str] = None
    options: Tuple[Tuple[str, object], ...] = ()


def run_key(gearset, basis=None, options=()):
    """Hash (16 hex) of what a row depends on besides the bag: version, config, basis, options."""
    from gear_twin.model.params import config_hash
    text = json.dumps({'table_format': TABLE_FORMAT, 'twin_version': __version__,
                       'config_hash': config_hash(gearset), 'basis': _basis_hash(basis),
                       'options': sorted((k, v) for k, v in dict(options).items())},
                      sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _basis_hash(basis):
    """Hash (16 hex) of a basis's arrays and strings; '' without a basis."""
    if basis is None:
        return ''
    h = hashlib.sha256()
    for name in sorted(vars(basis)):
        value = getattr(basis, name)
        h.update(name.encode())
        if isinstance(value, np.ndarray):
            h.update(str(value.dtype).encode() + str(value.shape).encode())
            h.update(np.ascontiguousarray(value).tobytes())
        else:
            h.update(repr(value).encode())
    return h.hexdigest()[:16]


def resonance_bands(core):
    """
    Return (labels, lo, hi): the pinion-speed interval (rad/s) of every resonance band.

    Band (mode m, harmonic h) is the twin's resonance rule |h f_z / f_m - 1| <= band with
    f_z = z1 |omega| / (2 pi), i.e. |omega| in [2 pi f_m (1 - band) / (h z1),
    2 pi f_m (1 + band) / (h z1)]. Labels: '<mode> (<f_m> Hz) x<h>'.
    """
    res = core.resonance
    labels, lo, hi = [], [], []
    for mode in res.modes:
        for h in range(1, res.harmonics + 1):
            scale = 2.0 * math.pi * mode.frequency / (h * res.teeth)
            labels.append(f'{mode.name} ({mode.frequency:.1f} Hz) x{h}')
            lo.append(scale * (1.0 - res.band))
            hi.append(scale * (1.0 + res.band))
    return tuple(labels), np.array(lo), np.array(hi)


class FleetObserver:
    """
    What a row needs beyond the ReplaySummary, collected during replay_bag (its observer).

    accepted(): time span and gaps of the accepted input stamps; block(): internal samples
    whose speed lies in each resonance band (min/max of the block first: only blocks that
    straddle a band edge are counted sample by sample).
    """

    def __init__(self, core, max_gap=MAX_GAP):
        """Prepare the band intervals of the core's resonance checker."""
        self.labels, self.lo, self.hi = resonance_bands(core)
        self.samples = np.zeros(len(self.labels), np.int64)
        self.dt = 1.0 / float(core.rate)
        self.max_gap_ns = max_gap * 1e9
        self.t_start = self.t_end = None
        self.gaps = {'torque': 0, 'speed': 0}
        self.gap_total = 0.0
        self.gap_max = 0.0

    def accepted(self, torque_stamps, speed_stamps):
        """Record the span and the gaps of the accepted stamps (int64 ns, in order)."""
        self.t_start = int(min(torque_stamps[0], speed_stamps[0]))
        self.t_end = int(max(torque_stamps[-1], speed_stamps[-1]))
        for name, st in (('torque', torque_stamps), ('speed', speed_stamps)):
            d = np.diff(np.asarray(st, np.int64)).astype(np.float64)
            big = d[d > self.max_gap_ns]
            self.gaps[name] = int(big.size)
            self.gap_total += float(big.sum()) * 1e-9
            if big.size:
                self.gap_max = max(self.gap_max, float(big.max()) * 1e-9)

    def block(self, block):
        """Count the block's samples inside each resonance band."""
        s = np.abs(np.asarray(block.speed, np.float64))
        if s.size == 0:
            return
        s_min, s_max = float(s.min()), float(s.max())
        inside = (self.lo <= s_min) & (s_max <= self.hi)
        self.samples[inside] += s.size
        for k in np.flatnonzero(~inside & (self.lo <= s_max) & (s_min <= self.hi)):
            self.samples[k] += int(np.count_nonzero((s >= self.lo[k]) & (s <= self.hi[k])))

    @property
    def seconds(self):
        """Seconds spent in each band (internal samples x dt)."""
        return (self.samples * self.dt).tolist()


#: ReplaySummary fields copied into the row unchanged (bit for bit).
SUMMARY_FLOATS = ('twin_seconds', 'peak_force_dynamic', 'peak_force_static',
                  'peak_dynamic_factor', 'max_root_stress_pinion', 'max_root_stress_wheel',
                  'max_contact_stress', 'damage_pinion', 'damage_wheel',
                  'life_remaining_pinion', 'life_remaining_wheel')


def _empty_row(path, h, key):
    row = dict.fromkeys(COLUMN_NAMES)
    row.update(path=str(path), bag_hash=h, run_key=key, twin_version=__version__,
               table_format=TABLE_FORMAT, status='failed')
    return row


class ModelPlugin(WorkerPlugin):
    """
    Dask worker plugin that carries the FleetModel to every worker once.

    Registered with ``Client.register_plugin``: the scheduler keeps it and hands it to every
    worker, also to workers that join or are restarted later (a killed worker's replacement);
    tasks read it from the worker (``replay_task`` with the plugin's name) instead of getting
    the basis with every task. (A scattered future would do the same until the scheduler's
    memory manager drops replicas no waiting task needs, and then be sent again.)
    """

    def __init__(self, model):
        """Hold the model; the plugin's name is keyed by the model's run key."""
        self.model = model
        self.name = plugin_name(model.run_key)

    def setup(self, worker):
        """Nothing to do: the model arrived with the plugin."""

    def teardown(self, worker):
        """Drop the model."""
        self.model = None


def plugin_name(key):
    """Return the worker-plugin name of the model of run key ``key``."""
    return f'gear_twin-model-{key}'


def holds_model(name, dask_worker=None):
    """Return True when this worker holds the model plugin ``name`` (for Client.run)."""
    return dask_worker is not None and name in dask_worker.plugins


def executing(dask_worker=None):
    """Return the keys of the tasks this worker is executing now (for Client.run)."""
    return sorted(str(ts.key) for ts in dask_worker.state.executing)


def _resolve_model(model):
    if isinstance(model, FleetModel):
        return model
    from distributed import get_worker
    plugin = get_worker().plugins.get(model)
    if plugin is None or plugin.model is None:
        raise FleetError(f'this worker has no model {model!r} (the fleet run registers it as '
                         'a worker plugin before submitting tasks)')
    return plugin.model


def replay_task(job, model):
    """
    Dask task: replay one bag, return its row (dict). Never raises for a bad bag.

    model: a FleetModel, or the name of the ModelPlugin that holds it on this worker.

    The replay is gear_twin.bag.replay.replay_bag with the fleet's observer and a fresh core;
    a bag it cannot replay, or one it replays with errors or without a whole output window
    (what makes gear_twin_replay exit 1), gives a row with status 'failed' and the error.
    """
    from gear_twin.bag import replay
    from gear_twin.twin.factory import make_core
    from gear_twin.model.params import config_hash
    wall0, cpu0 = time.perf_counter(), time.process_time()
    model = _resolve_model(model)
    row = _empty_row(job.path, job.bag_hash, model.run_key)
    row['config_hash'] = config_hash(model.gearset)
    row['basis_hash'] = _basis_hash(model.basis)
    tmp = None
    try:
        core = make_core(model.gearset, model.basis)
        obs = FleetObserver(core)
        if job.out_bag:
            final = Path(job.out_bag)
            final.parent.mkdir(parents=True, exist_ok=True)
            tmp = final.with_name(f'.{final.name}.partial-{uuid.uuid4().hex[:8]}')
        summary = replay.replay_bag(job.path, model.gearset, basis=model.basis, out_dir=tmp,
                                    progress=False, core=core, observer=obs,
                                    **dict(job.options))
        if tmp is not None:
            if final.exists():      # a finished copy of an earlier attempt: same content
                shutil.rmtree(final)
            os.replace(tmp, final)
            tmp = None
            row['out_bag'] = str(final)
        row.update(_summary_columns(summary, core, obs))
        problems = list(summary.errors)
        if not summary.windows:
            problems.append(f'no whole output window of {1.0 / summary.output_rate:g} s in '
                            f'{summary.twin_seconds:g} s of input')
        row['status'] = 'failed' if problems else 'ok'
        row['error'] = '; '.join(problems) or None
    except Exception as exc:  # noqa: B902 - a bad bag is a row with its error
        row['error'] = f'{job.path}: {type(exc).__name__}: {exc}'
    finally:
        if tmp is not None and Path(tmp).exists():
            shutil.rmtree(tmp, ignore_errors=True)
    row['wall_s'] = time.perf_counter() - wall0
    row['cpu_s'] = time.process_time() - cpu0
    row['worker'] = _worker_address()
    row['finished_at'] = time.time_ns()
    return row


def warm_worker(gearset, basis=None):
    """Load the twin's compiled kernels in this process (Client.run before timing a run)."""
    from gear_twin.twin.factory import make_core
    core = make_core(gearset, basis)
    n = int(round(core.rate / 100.0))
    core.advance(np.full(n, gearset.rating.torque), np.full(n, gearset.rating.speed))
    return True


def _worker_address():
    try:
        from distributed import get_worker
        return get_worker().address
    except (ImportError, ValueError):
        return None


def _summary_columns(s, core, obs):
    out = {name: float(getattr(s, name)) for name in SUMMARY_FLOATS}
    out.update(
        input_messages=int(s.input_messages), accepted_torque=int(s.accepted.get('torque', 0)),
        accepted_speed=int(s.accepted.get('speed', 0)), windows=int(s.windows),
        internal_rate=float(s.internal_rate), output_rate=float(s.output_rate),
        read_complete=bool(s.read_complete), read_report=str(s.read_report),
        warnings=[str(w) for w in s.warnings], replay_errors=[str(e) for e in s.errors],
        core=str(s.core), torque_topic=s.topics.torque or s.topics.joint_states,
        speed_topic=s.topics.speed or s.topics.joint_states,
        t_start=obs.t_start, t_end=obs.t_end,
        span_seconds=None if obs.t_start is None else (obs.t_end - obs.t_start) * 1e-9,
        gaps_torque=obs.gaps['torque'], gaps_speed=obs.gaps['speed'],
        gap_seconds=obs.gap_total, gap_max_seconds=obs.gap_max,
        resonance_bands=list(obs.labels), resonance_seconds=obs.seconds)
    for r in REJECT_REASONS:
        out[f'rejected_{r}'] = int(s.rejected.get(r, 0))
    pinion, wheel = core.damage_per_tooth()
    out['damage_per_tooth_pinion'] = np.asarray(pinion, np.float64).tolist()
    out['damage_per_tooth_wheel'] = np.asarray(wheel, np.float64).tolist()
    return out


# --------------------------------------------------------------------------------------------
# the table
# --------------------------------------------------------------------------------------------

def _columns():
    import pyarrow as pa
    f64, i64, s, b = pa.float64(), pa.int64(), pa.string(), pa.bool_()
    ts = pa.timestamp('ns', tz='UTC')
    cols = [
        ('path', s, '', 'bag file or directory as given'),
        ('bag_hash', s, '', 'SHA-256 of the storage files (gear_twin.bag.fleet.bag_hash)'),
        ('status', s, '', "'ok' or 'failed'"),
        ('error', s, '', 'why the bag failed (null when ok)'),
        ('group', s, '', 'gearbox of the bag (--group-by)'),
        ('t_start', ts, 'ns', 'first accepted input stamp'),
        ('t_end', ts, 'ns', 'last accepted input stamp'),
        ('span_seconds', f64, 's', 't_end - t_start'),
        ('twin_seconds', f64, 's', 'time replayed through the twin (whole windows)'),
        ('input_messages', i64, '', 'input messages read'),
        ('accepted_torque', i64, '', 'accepted torque samples'),
        ('accepted_speed', i64, '', 'accepted speed samples'),
    ]
    cols += [(f'rejected_{r}', i64, '', f'samples rejected: {r}') for r in REJECT_REASONS]
    cols += [
        ('gaps_torque', i64, '', f'accepted torque samples > {MAX_GAP:g} s apart'),
        ('gaps_speed', i64, '', f'accepted speed samples > {MAX_GAP:g} s apart'),
        ('gap_seconds', f64, 's', 'total duration of the gaps (both streams)'),
        ('gap_max_seconds', f64, 's', 'longest gap'),
        ('peak_force_dynamic', f64, 'N', 'peak |dynamic mesh force|'),
        ('peak_force_static', f64, 'N', 'peak |static mesh force|'),
        ('peak_dynamic_factor', f64, '1', 'peak dynamic factor K'),
        ('max_root_stress_pinion', f64, 'Pa', 'peak |root stress| pinion'),
        ('max_root_stress_wheel', f64, 'Pa', 'peak |root stress| wheel'),
        ('max_contact_stress', f64, 'Pa', 'peak contact stress'),
        ('damage_pinion', f64, '1', 'Miner damage of this bag, most damaged pinion tooth'),
        ('damage_wheel', f64, '1', 'Miner damage of this bag, most damaged wheel tooth'),
        ('life_remaining_pinion', f64, 's', 'remaining life at the end of the bag, pinion'),
        ('life_remaining_wheel', f64, 's', 'remaining life at the end of the bag, wheel'),
        ('damage_per_tooth_pinion', pa.list_(f64), '1', 'Miner damage per pinion tooth'),
        ('damage_per_tooth_wheel', pa.list_(f64), '1', 'Miner damage per wheel tooth'),
        ('cum_damage_pinion', f64, '1', 'damage_pinion summed over the group up to this bag'),
        ('cum_damage_wheel', f64, '1', 'damage_wheel summed over the group up to this bag'),
        ('resonance_bands', pa.list_(s), '', 'resonance bands: mode (Hz) x harmonic'),
        ('resonance_seconds', pa.list_(f64), 's', 'time within each band, same order'),
        ('windows', i64, '', 'output windows computed'),
        ('internal_rate', f64, 'Hz', 'twin internal rate'),
        ('output_rate', f64, 'Hz', 'output window rate'),
        ('read_complete', b, '', 'the bag was read to its end without damage'),
        ('read_report', s, '', 'what the bag reader found'),
        ('warnings', pa.list_(s), '', 'warnings raised during the replay'),
        ('replay_errors', pa.list_(s), '', 'errors of the replay'),
        ('torque_topic', s, '', 'torque input topic'),
        ('speed_topic', s, '', 'speed input topic'),
        ('out_bag', s, '', 'output bag directory (--bags-out)'),
        ('twin_version', s, '', 'gear_twin version'),
        ('config_hash', s, '', 'params.config_hash of the gear set'),
        ('basis_hash', s, '', 'hash of the modal basis arrays (empty: none)'),
        ('run_key', s, '', 'hash of version, config, basis and replay options'),
        ('table_format', i64, '', 'table layout version'),
        ('core', s, '', 'twin core'),
        ('worker', s, '', 'Dask worker that computed the row'),
        ('wall_s', f64, 's', 'wall time of the task'),
        ('cpu_s', f64, 's', 'CPU time of the task process'),
        ('finished_at', ts, 'ns', 'when the row was computed'),
    ]
    return cols


COLUMN_NAMES = tuple(c[0] for c in _columns())


def schema():
    """Return the pyarrow schema of the fleet table (units in each field's metadata)."""
    import pyarrow as pa
    return pa.schema([pa.field(n, t, metadata={'unit': u, 'description': d})
                      for n, t, u, d in _columns()],
                     metadata={'gear_twin_table': 'fleet', 'table_format': str(TABLE_FORMAT)})


GROUP_COLUMNS = (
    ('group', 'string'), ('bags', 'int64'), ('bags_failed', 'int64'), ('t_start', 'ts'),
    ('t_end', 'ts'), ('twin_seconds', 'float64'), ('damage_pinion', 'float64'),
    ('damage_wheel', 'float64'), ('life_remaining_pinion', 'float64'),
    ('life_remaining_wheel', 'float64'), ('peak_force_dynamic', 'float64'),
    ('peak_dynamic_factor', 'float64'), ('max_root_stress_pinion', 'float64'),
    ('max_root_stress_wheel', 'float64'), ('max_contact_stress', 'float64'))


def group_of(path, group_by):
    """
    Return the gearbox of a bag path: 'parent' (its folder's name), 'none' (''), or a regex.

    With a regular expression the first capture group of its first match in the path (or the
    whole match without a group) is the gearbox; no match gives None.
    """
    if group_by in (None, 'parent'):
        return Path(path).parent.name
    if group_by == 'none':
        return ''
    m = re.search(group_by, Path(path).as_posix())
    if m is None:
        return None
    return m.group(1) if m.re.groups else m.group(0)


def check_group_by(group_by):
    """Raise FleetError when group_by is not 'parent', 'none' or a valid regular expression."""
    if group_by in (None, 'parent', 'none'):
        return
    try:
        re.compile(group_by)
    except re.error as exc:
        raise FleetError(f'--group-by {group_by!r}: not a regular expression ({exc}); use '
                         "'parent', 'none' or e.g. 'rig(\\d+)'") from None


def accumulate(rows, group_by='parent'):
    """
    Set each row's group and cumulative damage; return the per-group summary rows.

    Within a group the ok rows are taken in time order (t_start): cum_damage_* is the sum of
    damage_* up to and including the row, conservative where teeth cannot be matched across
    recordings (the most damaged tooth of each bag is summed). life_remaining_* of a group is
    the remaining life at its mean damage rate: twin_seconds x (1 - D) / D (inf for D = 0,
    0 once D >= 1).
    """
    groups = {}
    for r in rows:
        r['group'] = group_of(r['path'], group_by)
        r['cum_damage_pinion'] = r['cum_damage_wheel'] = None
        groups.setdefault(r['group'], []).append(r)
    out = []
    for name in sorted(groups, key=lambda g: (g is None, g or '')):
        members = groups[name]
        ok = sorted((r for r in members if r['status'] == 'ok'),
                    key=lambda r: (r['t_start'] if r['t_start'] is not None else 0, r['path']))
        d_p = d_w = twin = 0.0
        for r in ok:
            d_p += r['damage_pinion']
            d_w += r['damage_wheel']
            twin += r['twin_seconds']
            r['cum_damage_pinion'], r['cum_damage_wheel'] = d_p, d_w
        peak = {k: max((r[k] for r in ok), default=None)
                for k in ('peak_force_dynamic', 'peak_dynamic_factor', 'max_root_stress_pinion',
                          'max_root_stress_wheel', 'max_contact_stress')}
        out.append(dict(
            group=name, bags=len(members), bags_failed=len(members) - len(ok),
            t_start=ok[0]['t_start'] if ok else None,
            t_end=max(r['t_end'] for r in ok) if ok else None, twin_seconds=twin,
            damage_pinion=d_p, damage_wheel=d_w,
            life_remaining_pinion=_group_life(twin, d_p),
            life_remaining_wheel=_group_life(twin, d_w), **peak))
    return out


def _group_life(seconds, damage):
    if damage <= 0.0:
        return math.inf
    return max(0.0, seconds * (1.0 - damage) / damage)


def _group_schema():
    import pyarrow as pa
    types = {'string': pa.string(), 'int64': pa.int64(), 'float64': pa.float64(),
             'ts': pa.timestamp('ns', tz='UTC')}
    return pa.schema([(n, types[t]) for n, t in GROUP_COLUMNS],
                     metadata={'gear_twin_table': 'fleet_groups'})


def groups_path(out):
    """Return the path of the per-group table beside the fleet table."""
    out = Path(out)
    return out.with_name(out.stem + '_groups' + (out.suffix or '.parquet'))


def read_table(path):
    """
    Return the rows (list of dicts) of an existing fleet table; [] when it does not exist.

    Raises FleetError when the file is not a readable fleet table (naming the file and the fix).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq
    path = Path(path)
    if not path.exists():
        return []
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise FleetError(f'{path}: not a readable Parquet file ({exc}); choose another --out '
                         'or remove it') from None
    meta = table.schema.metadata or {}
    missing = {'path', 'bag_hash', 'status', 'run_key'} - set(table.column_names)
    if meta.get(b'gear_twin_table') != b'fleet' or missing:
        raise FleetError(f'{path}: not a gear_twin fleet table (columns {sorted(missing)} '
                         'missing or no fleet metadata); choose another --out')
    for name in ('t_start', 't_end', 'finished_at'):
        if name in table.column_names:      # int64 ns in the rows, as the tasks make them
            i = table.column_names.index(name)
            table = table.set_column(i, name, table[name].cast(pa.int64()))
    return [{**dict.fromkeys(COLUMN_NAMES), **r} for r in table.to_pylist()]


def write_table(path, rows, group_rows=None):
    """Write the fleet table (and the group table) atomically: temporary file, then rename."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tables = [(path, pa.Table.from_pylist([{k: r.get(k) for k in COLUMN_NAMES} for r in rows],
                                          schema=schema()))]
    if group_rows is not None:
        tables.append((groups_path(path), pa.Table.from_pylist(group_rows,
                                                               schema=_group_schema())))
    for target, table in tables:
        tmp = target.with_name(f'.{target.name}.{os.getpid()}.tmp')
        pq.write_table(table, tmp)
        os.replace(tmp, target)


# --------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------

@dataclass
class FleetResult:
    """Outcome of run_fleet."""

    table: str
    groups_table: str
    rows: list              # every row of the table, in table order
    groups: list            # per-group summary rows
    bags: int               # bags found
    ran: int                # tasks computed in this run
    skipped: int            # bags already done with the same run key
    duplicates: int         # bags with the content of another bag of this run (not redone)
    failed: int             # rows of this run's bags with status 'failed'
    wall_seconds: float
    model_key: str = ''     # name of the worker plugin that carried the model
    model_workers: int = 0  # workers that held it when the last bag finished

    def text(self):
        """Return the summary the CLI prints."""
        lines = [f'bags           {self.bags} found: {self.ran} replayed, {self.skipped} already '
                 f'done, {self.duplicates} duplicate content, {self.failed} failed '
                 f'({self.wall_seconds:.1f} s)',
                 f'table          {self.table} ({len(self.rows)} rows)',
                 f'groups         {self.groups_table}']
        for g in self.groups:
            name = g['group'] if g['group'] is not None else '(no --group-by match)'
            text = (f'  {name}: {g["bags"]} bags ({g["bags_failed"]} failed), '
                    f'{g["twin_seconds"] / 3600.0:.4g} h, damage pinion '
                    f'{g["damage_pinion"]:.4g}, wheel {g["damage_wheel"]:.4g}')
            life = min(g['life_remaining_pinion'], g['life_remaining_wheel'])
            if math.isfinite(life):
                text += f'; life left at this rate {life / 3600.0:.4g} h'
            lines.append(text)
        for r in self.rows:
            if r['status'] != 'ok' and r.get('_this_run'):
                lines.append(f'failed         {r["path"]}: {r["error"]}')
        return '\n'.join(lines)


def run_fleet(client, paths, out, gearset, basis=None, options=None, group_by='parent',
              bags_out=None, progress=False, checkpoint_seconds=30.0, log=None):
    """
    Replay every bag of ``paths`` on the Dask ``client``'s cluster into the table ``out``.

    options: replay_bag keyword arguments (gear_twin.cli.replay.replay_options). bags_out: a
    directory for each bag's output bag (``<name>-<hash12>``), or None. progress: a tqdm bar
    on stderr. log: callable for progress lines (None: silent). Returns a FleetResult; the
    table is written at the end and every checkpoint_seconds while bags complete.
    """
    from distributed import as_completed
    wall0 = time.perf_counter()
    say = log or (lambda text: None)
    check_group_by(group_by)
    options = dict(options or {})
    key = run_key(gearset, basis, options)
    bags = find_bags(paths, exclude=[bags_out] if bags_out else ())
    table = read_table(out)
    old = {r['bag_hash']: r for r in table if r.get('bag_hash')}
    old_by_path = {r['path']: r for r in table if not r.get('bag_hash')}
    rows = dict(old)
    stats = [_stat_key(b) for b in bags]
    hashes = client.gather(client.map(hash_task, [str(b) for b in bags],
                                      [s[0] for s in stats], [s[1] for s in stats]))
    jobs, seen = [], set()
    skipped = duplicates = 0
    failed_here = []
    opts = tuple(sorted(options.items()))
    for b, (h, err) in zip(bags, hashes):
        if h is None:
            row = _empty_row(b, None, key)
            row.update(error=err, finished_at=time.time_ns(), _this_run=True)
            old_by_path[str(b)] = row
            failed_here.append(row)
            continue
        old_by_path.pop(str(b), None)
        if h in seen:
            duplicates += 1
            continue
        seen.add(h)
        prev = old.get(h)
        if prev is not None and prev['status'] == 'ok' and prev['run_key'] == key:
            skipped += 1
            continue
        out_bag = None
        if bags_out:
            stem = b.name[:-len(b.suffix)] if b.suffix in BAG_SUFFIXES else b.name
            out_bag = str(Path(bags_out) / f'{stem}-{h[:12]}')
        jobs.append(BagJob(str(b), h, out_bag, opts))
    say(f'{len(bags)} bags: {len(jobs)} to replay, {skipped} already done, {duplicates} '
        f'duplicate content, {len(failed_here)} unreadable')
    model_key, model_workers = '', 0
    bar = _bar(progress, len(jobs))
    last_write = time.monotonic()
    try:
        if jobs:
            plugin = ModelPlugin(FleetModel(gearset, basis, key))
            client.register_plugin(plugin, name=plugin.name)
            model_key = plugin.name
            futures = [client.submit(replay_task, job, plugin.name, key=f'gear_twin-replay-'
                                     f'{job.bag_hash[:24]}-{key}', pure=False) for job in jobs]
            by_future = dict(zip(futures, jobs))
            for fut in as_completed(futures):
                job = by_future[fut]
                try:
                    row = fut.result()
                except Exception as exc:  # noqa: B902 - KilledWorker, lost scheduler, ...
                    row = _empty_row(job.path, job.bag_hash, key)
                    row.update(error=f'{job.path}: task failed: {type(exc).__name__}: {exc}',
                               finished_at=time.time_ns())
                row['_this_run'] = True
                rows[job.bag_hash] = row
                if row['status'] != 'ok':
                    failed_here.append(row)
                if bar is not None:
                    bar.update(1)
                if time.monotonic() - last_write > checkpoint_seconds:
                    _write(out, rows, old_by_path, group_by)
                    last_write = time.monotonic()
            model_workers = sum(client.run(holds_model, plugin.name).values())
    finally:
        if bar is not None:
            bar.close()
        if model_key:
            try:
                client.unregister_worker_plugin(model_key)
            except Exception:  # noqa: B902 - the cluster may be gone: nothing to free then
                pass
        all_rows, group_rows = _write(out, rows, old_by_path, group_by)
    return FleetResult(table=str(out), groups_table=str(groups_path(out)), rows=all_rows,
                       groups=group_rows, bags=len(bags), ran=len(jobs), skipped=skipped,
                       duplicates=duplicates, failed=len(failed_here),
                       wall_seconds=time.perf_counter() - wall0, model_key=model_key,
                       model_workers=model_workers)


def _write(out, rows, by_path, group_by):
    all_rows = list(rows.values()) + list(by_path.values())
    group_rows = accumulate(all_rows, group_by)
    all_rows.sort(key=lambda r: (r['group'] is None, r['group'] or '',
                                 r['t_start'] if r['t_start'] is not None else 0, r['path']))
    write_table(out, all_rows, group_rows)
    return all_rows, group_rows


#: Dask configuration of the local clusters made here. Dask's nannies set
#: MALLOC_TRIM_THRESHOLD_=65536 for their workers, which also fixes glibc's mmap threshold: every
#: block-sized array of the replay is then mapped and faulted in afresh (measured: 1.2-1.5x the
#: CPU per task). None unsets it (the workers use glibc's adaptive default, as a plain process).
LOCAL_CLUSTER_CONFIG = {'distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_': None}


def local_cluster(n_workers, dashboard_address=None, **kwargs):
    """Return a LocalCluster of n_workers processes, one thread each (LOCAL_CLUSTER_CONFIG)."""
    import dask
    from distributed import LocalCluster
    with dask.config.set(LOCAL_CLUSTER_CONFIG):
        return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                            dashboard_address=dashboard_address, **kwargs)


def _bar(progress, total):
    if not progress or total == 0:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc='bags', unit='bag', dynamic_ncols=True, file=sys.stderr)


# --------------------------------------------------------------------------------------------
# input bags for examples, tests and the benchmark
# --------------------------------------------------------------------------------------------

def write_input_bag(directory, stamps_ns, torque, speed, namespace='', split_seconds=None,
                    receive_delay_ns=200_000, speed_stamps_ns=None):
    """
    Record torque (WrenchStamped) and speed (TwistStamped) samples as a rosbag2 MCAP bag.

    stamps_ns: header stamps (int64 ns) of the torque samples, and of the speed samples unless
    speed_stamps_ns is given; the receive time is the stamp + receive_delay_ns. split_seconds:
    split files by recording time. Vectorised (the payloads are the serialised message
    templates with stamp and value patched in).
    """
    from gear_twin import bag
    from geometry_msgs.msg import TwistStamped, WrenchStamped
    from rclpy.serialization import serialize_message
    stamps_ns = np.asarray(stamps_ns, np.int64)
    speed_stamps_ns = stamps_ns if speed_stamps_ns is None else np.asarray(speed_stamps_ns,
                                                                           np.int64)
    rec = bag.BagRecorder(directory, background=False, split_seconds=split_seconds)
    ns = '/' + namespace.strip('/') if namespace.strip('/') else ''
    qos = {'history': 'keep_last', 'depth': 100, 'reliability': 'best_effort',
           'durability': 'volatile'}
    blocks = []
    for name, cls, value, stamps in (('torque', WrenchStamped, torque, stamps_ns),
                                     ('speed', TwistStamped, speed, speed_stamps_ns)):
        m = cls()
        m.header.frame_id = 'input_shaft'
        tmpl = np.frombuffer(serialize_message(m), np.uint8)
        body = bag.cdr_header(bag.MessageBlock.from_array('', '', [0], tmpl[None, :]))[1][0]
        z = 4 + int(body) + 40          # wrench.torque.z / twist.angular.z
        topic = f'{ns}/{name}'
        rec.add_topic(topic, f'geometry_msgs/msg/{cls.__name__}', [qos])
        rows = np.tile(tmpl, (len(stamps), 1))
        rows[:, 4:8] = (stamps // 10 ** 9).astype('<i4').view(np.uint8).reshape(-1, 4)
        rows[:, 8:12] = (stamps % 10 ** 9).astype('<u4').view(np.uint8).reshape(-1, 4)
        rows[:, z:z + 8] = np.asarray(value, '<f8').view(np.uint8).reshape(-1, 8)
        blocks.append(bag.MessageBlock.from_array(topic, '', stamps + receive_delay_ns, rows))
    rec.write_blocks(blocks)
    rec.close()
    if rec.error:
        raise FleetError(f'writing the bag {directory} failed: {rec.error}')
    return rec.message_count


def example_fleet(directory, gearset, rigs=2, bags_per_rig=2, seconds=60.0, rate=1000.0,
                  t0_ns=1_765_000_000_000_000_000, split_seconds=None):
    """
    Write a small example fleet: ``<directory>/rig<k>/<day>/`` bags of the test drive cycle.

    Each rig runs the gearbox at its own load (rated x 0.8, 1.0, 1.2, ...), each bag one drive
    cycle of ``seconds`` (gear_twin.twin.drive_cycle.drive_cycle, sampled at ``rate`` Hz) an hour
    after the previous one. Returns the bag directories.
    """
    from gear_twin.twin.drive_cycle import drive_cycle
    out = []
    for r in range(rigs):
        load = 0.8 + 0.2 * r
        for k in range(bags_per_rig):
            t, torque, speed = drive_cycle(gearset, seconds, rate)
            start = t0_ns + k * 3_600_000_000_000
            path = Path(directory) / f'rig{r + 1}' / f'run{k + 1:03d}'
            write_input_bag(path, start + np.round(t * 1e9).astype(np.int64), load * torque,
                            speed, split_seconds=split_seconds)
            out.append(path)
    return out
