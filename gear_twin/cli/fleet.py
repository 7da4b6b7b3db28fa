"""
gear_twin_fleet: replay many bags on a Dask cluster into one Parquet table (gear_twin.bag.fleet).

On one machine it starts a LocalCluster (``--workers N`` processes, one thread each); with
``--scheduler tcp://host:8786`` it uses a running cluster (``dask scheduler`` and ``dask worker
tcp://host:8786`` on each machine, gear_twin installed there too).
"""

import argparse
import os
import sys

from gear_twin.bag.fleet import example_fleet, FleetError, run_fleet
from gear_twin.bag.inputs import ReplayError
from gear_twin.cli.replay import add_replay_options, replay_options
from gear_twin.twin.factory import load_model


def _parser():
    p = argparse.ArgumentParser(
        prog='gear_twin_fleet',
        description='Replay many bags (files, rosbag2 directories, folders of them) through the '
                    'gear twin on a Dask cluster: one task per bag, one Parquet row per bag, '
                    'damage accumulated per gearbox. Re-running with the same --out replays '
                    'only the bags that are missing or failed.')
    p.add_argument('bags', nargs='*', metavar='BAG_OR_DIR',
                   help='bag file, rosbag2 directory or a folder searched for bags')
    p.add_argument('--out', help='Parquet table of the results (created or updated); the '
                   'per-gearbox table goes beside it as <name>_groups.parquet')
    add_replay_options(p)
    where = p.add_mutually_exclusive_group()
    where.add_argument('--scheduler', metavar='ADDR',
                       help='address of a running Dask scheduler, e.g. tcp://host:8786')
    where.add_argument('--workers', type=int, metavar='N',
                       help='local worker processes (default: the CPU count)')
    p.add_argument('--bags-out', metavar='DIR',
                   help="write each bag's output bag (inputs + outputs) to DIR/<name>-<hash>")
    p.add_argument('--group-by', default='parent', metavar='PATTERN',
                   help="gearbox of a bag: 'parent' (its folder, default), 'none', or a "
                        "regular expression on the path (first group), e.g. 'rig(\\d+)'")
    p.add_argument('--dashboard', default=':8787', metavar='ADDR',
                   help="local cluster's dashboard address (default :8787; '' for none)")
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.add_argument('--make-example', metavar='DIR',
                   help='write a small example fleet (2 rigs x 2 one-minute drive cycles) to '
                        'DIR and exit')
    return p


def main(args=None):
    """Run gear_twin_fleet (console script)."""
    argv = list(sys.argv if args is None else args)
    parser = _parser()
    opts = parser.parse_args(argv[1:])
    try:
        gearset, basis = load_model(opts.config, opts.basis)
        if opts.make_example:
            bags = example_fleet(opts.make_example, gearset)
            print(f'wrote {len(bags)} example bags under {opts.make_example}')
            return 0
        if not opts.bags or not opts.out:
            parser.error('give BAG_OR_DIR... and --out (or --make-example DIR)')
        if opts.workers is not None and opts.workers < 1:
            parser.error(f'--workers {opts.workers}: must be >= 1')
        options = replay_options(opts)
        from gear_twin.bag.replay import window_steps
        window_steps(gearset.model.internal_rate, opts.output_rate)   # fail before a cluster
        with _client(opts) as client:
            link = _dashboard(client)
            if link:
                print(f'dashboard      {link}', flush=True)
            result = run_fleet(client, opts.bags, opts.out, gearset, basis, options,
                               group_by=opts.group_by, bags_out=opts.bags_out,
                               progress=not opts.no_progress,
                               log=lambda text: print(text, flush=True))
    except (FleetError, ReplayError, FileNotFoundError, OSError) as exc:
        print(f'gear_twin_fleet: {exc}', file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: B902 - e.g. ConfigError, BasisError: one clear line
        print(f'gear_twin_fleet: {type(exc).__name__}: {exc}', file=sys.stderr)
        return 1
    print(result.text())
    return 0 if result.failed == 0 else 1


class _client:
    """Client to --scheduler, or a LocalCluster of --workers processes (closed on exit)."""

    def __init__(self, opts):
        self.opts = opts
        self.cluster = self.client = None

    def __enter__(self):
        from distributed import Client
        from gear_twin.bag.fleet import local_cluster
        o = self.opts
        if o.scheduler:
            try:
                self.client = Client(o.scheduler, timeout='10s')
            except OSError as exc:
                raise FleetError(
                    f'cannot reach the Dask scheduler at {o.scheduler} ({exc}): start it with '
                    f'`dask scheduler` and the workers with `dask worker {o.scheduler}`'
                ) from None
            if not self.client.scheduler_info(n_workers=1).get('workers'):
                print(f'waiting for a worker at {o.scheduler} ...', flush=True)
                self.client.wait_for_workers(1)
            return self.client
        n = o.workers or os.cpu_count() or 1
        self.cluster = local_cluster(n, dashboard_address=o.dashboard or None)
        self.client = Client(self.cluster)
        return self.client

    def __exit__(self, *exc):
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _dashboard(client):
    try:
        if 'dashboard' not in client.scheduler_info(n_workers=0).get('services', {}):
            return None
        return client.dashboard_link
    except Exception:  # noqa: B902 - no dashboard is not an error
        return None


if __name__ == '__main__':
    sys.exit(main())
