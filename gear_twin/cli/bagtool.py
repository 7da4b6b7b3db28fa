"""
``gear_twin_bag info | check | reindex BAG``: what ``ros2 bag info`` / ``ros2 bag reindex`` do.

- ``info``: files, size, duration, start/end, readable messages per topic (and what the bag's
  own records promise, where that differs), and the bag's state. Exit 0, 2 when unreadable.
- ``check``: the same scan, plus what the independent readers (``rosbags``, ``mcap``) see;
  prints every problem. Exit 0 complete (every reader sees every message), 1 incomplete (a
  killed recording, truncated or damaged file, stale metadata.yaml: ``reindex`` repairs a
  killed recording), 2 unreadable.
- ``reindex``: rewrites incomplete MCAP files with everything recoverable (summary, footer)
  and writes metadata.yaml from the files (a single .mcap file: repaired in place). Exit 0 when
  the bag is complete afterwards, 1 otherwise (what is still wrong is printed), 2 unreadable.

A thin layer over :mod:`gear_twin.bag.info` and :func:`gear_twin.bag.reindex`.
"""

import argparse
from pathlib import Path
import sys

EXIT = {'complete': 0, 'incomplete': 1, 'unreadable': 2}


def independent_readers(path):
    """
    Return {reader: text} of what rosbags and mcap read from the bag (messages or refusal).

    rosbags reads a rosbag2 directory (needs metadata.yaml) or a single .mcap file; mcap reads
    every .mcap file with its summary-based reader.
    """
    from gear_twin.bag import bag_files
    path = Path(path)
    out = {}
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import get_typestore, Stores
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
            n = sum(1 for _ in r.messages())
        out['rosbags'] = f'{n} messages'
    except Exception as exc:  # noqa: B902 - any refusal is the answer
        out['rosbags'] = f'refuses: {type(exc).__name__}: {exc}'
    try:
        from mcap.reader import make_reader
        total, texts = 0, []
        for f in bag_files(path):
            if f.suffix != '.mcap':
                continue
            try:
                with open(f, 'rb') as fh:
                    n = sum(1 for _ in make_reader(fh).iter_messages())
                total += n
            except Exception as exc:  # noqa: B902
                texts.append(f'{f.name} refused: {type(exc).__name__}: {exc}')
        out['mcap'] = f'{total} messages' + ''.join(f'; {t}' for t in texts)
    except Exception as exc:  # noqa: B902
        out['mcap'] = f'refuses: {type(exc).__name__}: {exc}'
    return out


def _parser():
    p = argparse.ArgumentParser(
        prog='gear_twin_bag',
        description='Inspect, check and repair rosbag2 MCAP bags (ros2 bag info / reindex).')
    sub = p.add_subparsers(dest='command', required=True)
    for name, text in (('info', 'files, duration, topics, message counts and state'),
                       ('check', 'check every file and metadata.yaml, and what rosbags and '
                                 'mcap read; exit 0 complete, 1 incomplete, 2 unreadable'),
                       ('reindex', 'repair a killed recording: rewrite incomplete files, '
                                   'write metadata.yaml')):
        s = sub.add_parser(name, help=text, description=text)
        s.add_argument('bag', help='rosbag2 directory or .mcap file')
    return p


def main(args=None):
    """Run gear_twin_bag (console script)."""
    opts = _parser().parse_args(sys.argv[1:] if args is None else args)
    from gear_twin import bag
    from gear_twin.bag.info import bag_info, info_text
    path = Path(opts.bag)
    if not path.exists():
        print(f'gear_twin_bag: no bag at {path} (give a rosbag2 directory or an .mcap file)',
              file=sys.stderr)
        return 2
    if opts.command == 'reindex':
        before = bag_info(path)
        if before.state == 'unreadable':
            print(info_text(before))
            print(f'gear_twin_bag: {path} is unreadable, nothing to reindex', file=sys.stderr)
            return 2
        try:
            if path.is_dir():
                report = bag.reindex(path)
                print(f'reindexed {path}: metadata.yaml written, {report.messages} messages '
                      f'in {len(report.files)} file(s)')
            else:
                report = bag.repair_mcap(path)
                print(f'repaired {path}: {report.messages} messages')
        except OSError as exc:
            print(f'gear_twin_bag: cannot reindex {path}: {exc.strerror or exc}',
                  file=sys.stderr)
            return 2
        for problem in report.problems:
            print(f'  recovered past: {problem}')
        after = bag_info(path)
        print(f'state: {after.state}')
        for problem in after.problems:
            print(f'  problem: {problem}')
        return EXIT[after.state]
    info = bag_info(path)
    print(info_text(info))
    if opts.command == 'info':
        return 2 if info.state == 'unreadable' else 0
    for reader, text in independent_readers(path).items():
        print(f'{reader + ":":<19}{text}')
    if info.state == 'incomplete':
        print(f'{path} is incomplete: `gear_twin_bag reindex {path}` repairs a recording that '
              'did not close')
    return EXIT[info.state]


if __name__ == '__main__':
    sys.exit(main())
