"""gear_twin_replay: replay a bag through the twin offline, or publish its inputs paced."""

import argparse
import sys

from gear_twin import bag
from gear_twin.bag.inputs import choose_topics, ReplayError
from gear_twin.bag.paced import paced_replay
from gear_twin.bag.replay import DEFAULT_OUTPUT_RATE, replay_bag
from gear_twin.bag.replay_report import PARTIAL_EXIT
from gear_twin.twin.factory import load_model


def _parser():
    p = argparse.ArgumentParser(
        prog='gear_twin_replay',
        description='Replay a recorded bag (MCAP file or rosbag2 directory) through the gear '
                    'twin as fast as possible, or publish its inputs at their recorded timing '
                    '(--paced) to drive a live gear_twin_node.',
        epilog=f'exit status: 0 the whole bag was replayed; 1 nothing replayed or an error '
               f'(message on stderr, or "error" lines in the summary); {PARTIAL_EXIT} replayed, '
               'but the input was partial (a truncated or damaged file, fewer messages than '
               'metadata.yaml or the MCAP summary list): the WARNING line says how much.')
    p.add_argument('bag', help='MCAP file or rosbag2 directory (MCAP or sqlite3)')
    p.add_argument('--out', help='output bag directory (inputs + outputs); must not exist')
    p.add_argument('--rerun', help='write a rerun recording (.rrd) of the replay')
    add_replay_options(p)
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.add_argument('--paced', action='store_true', help='publish the inputs at their recorded '
                   'timing instead of replaying offline')
    p.add_argument('--rate-factor', type=float, default=1.0, help='paced playback speed')
    p.add_argument('--loop', action='store_true', help='paced: loop until interrupted')
    p.add_argument('--start-offset', type=float, default=0.0,
                   help='paced: seconds of the recording to skip')
    p.add_argument('--no-restamp', action='store_true',
                   help='paced: keep the recorded header stamps')
    return p


def add_replay_options(p):
    """Add the model and input options of an offline replay (gear_twin_replay, gear_twin_fleet)."""
    p.add_argument('--config', help='gear-set YAML (default: the built-in paper gear set)')
    p.add_argument('--basis', help='modal basis .npz from gear_twin_precompute')
    p.add_argument('--torque-topic', help='torque topic (WrenchStamped or Float64)')
    p.add_argument('--speed-topic', help='speed topic (TwistStamped or Float64)')
    p.add_argument('--joint-state-topic', help='JointState input topic (effort + velocity)')
    p.add_argument('--joint-name', default='input_shaft', help='joint in JointState mode')
    p.add_argument('--output-rate', type=float, default=DEFAULT_OUTPUT_RATE,
                   help=f'output windows per second (Hz, default {DEFAULT_OUTPUT_RATE:g})')
    p.add_argument('--interpolation', choices=('linear', 'hold'), default='linear')
    p.add_argument('--allow-reverse', action='store_true', help='accept negative speed')
    p.add_argument('--namespace', help='namespace of the output topics (default: the torque '
                   "topic's)")
    p.add_argument('--compression', choices=bag.COMPRESSIONS, default='zstd')


def replay_options(opts):
    """Return the replay_bag keyword arguments of the options add_replay_options added."""
    return {'torque_topic': opts.torque_topic, 'speed_topic': opts.speed_topic,
            'joint_state_topic': opts.joint_state_topic, 'joint_name': opts.joint_name,
            'output_rate': opts.output_rate, 'interpolation': opts.interpolation,
            'allow_reverse': opts.allow_reverse, 'namespace': opts.namespace,
            'compression': opts.compression}


def main(args=None):
    """Run gear_twin_replay (console script)."""
    argv = list(sys.argv if args is None else args)
    ros_args = []
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        argv, ros_args = argv[:i], argv[i:]
    opts = _parser().parse_args(argv[1:])
    from gear_twin.model.params import ConfigError
    try:
        if opts.paced:
            return _main_paced(opts, [argv[0]] + ros_args)
        gearset, basis = load_model(opts.config, opts.basis)
        summary = replay_bag(opts.bag, gearset, basis=basis, out_dir=opts.out,
                             rerun_path=opts.rerun, progress=not opts.no_progress,
                             **replay_options(opts))
    except (ReplayError, ConfigError, FileNotFoundError) as exc:
        print(f'gear_twin_replay: {exc}', file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: B902 - e.g. BasisError: one clear line, no traceback
        print(f'gear_twin_replay: {type(exc).__name__}: {exc}', file=sys.stderr)
        return 1
    print(summary.text())
    if not summary.windows or summary.errors:
        return 1
    return PARTIAL_EXIT if summary.partial else 0


def _main_paced(opts, ros_argv):
    import signal
    import threading
    import rclpy
    from rclpy.executors import ExternalShutdownException
    infos = bag.bag_topics(opts.bag)
    choice = choose_topics({t: i.type_name for t, i in infos.items()}, opts.torque_topic,
                           opts.speed_topic, opts.joint_state_topic)
    topics = [t for t in (choice.torque, choice.speed, choice.joint_states) if t]
    rclpy.init(args=ros_argv)
    node = rclpy.create_node('gear_twin_replay')
    stop = threading.Event()
    try:
        s = paced_replay(opts.bag, node, topics, rate_factor=opts.rate_factor,
                         loops=None if opts.loop else 1, start_offset=opts.start_offset,
                         restamp=not opts.no_restamp, stop=stop)
        print(f'published {s.published} messages on {", ".join(s.topics)} in '
              f'{s.wall_seconds:.2f} s ({s.loops} loop(s), max lateness '
              f'{s.max_late_s * 1e3:.2f} ms)')
    except (KeyboardInterrupt, ExternalShutdownException):
        stop.set()
    finally:
        # Ctrl-C (SIGINT) is how a paced replay is stopped: one that lands while it tears down
        # (the bag just ended) must not turn a finished replay into a KeyboardInterrupt exit.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
