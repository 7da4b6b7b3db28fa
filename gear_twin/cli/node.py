"""gear_twin_node: run the twin node, or compile its kernels once (thin main)."""

import argparse
import sys

from gear_twin.model.params import ConfigError, load_gearset
from gear_twin.ros.executor import TwinExecutor
from gear_twin.ros.node import TwinNode
from gear_twin.ros.parameters import StartupError
from gear_twin.twin.kernels import cache_dir, cache_state, TYPICAL_COLD_S
import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor


def _main_parser():
    p = argparse.ArgumentParser(
        prog='gear_twin_node', description='Run gear_twin twin node(s): torque and speed in, mesh'
        ' force and stress out. ROS arguments follow --ros-args (-p NAME:=VALUE, --params-file'
        ' FILE, -r __ns:=/NS); parameters, topics and services: config/twin_node.yaml and the'
        ' README.')
    p.add_argument('--executor', choices=('twin', 'single', 'events'), default='twin',
                   help='twin (default): TwinExecutor, polling the inputs on a 0.5 ms tick;'
                   " single: rclpy's SingleThreadedExecutor with batched input callbacks;"
                   ' events: rclpy.experimental.EventsExecutor (in rclpy 7.1.6 it can stop'
                   ' dispatching a subscription that received messages before it was attached)')
    p.add_argument('--namespaces', default='',
                   help='comma-separated namespaces: one twin per namespace in this process'
                   ' (e.g. /rig1,/rig2; parameters from --ros-args apply to all, a params file'
                   ' can address each as /rig1/gear_twin); default: one twin, namespace from'
                   ' -r __ns:=')
    p.add_argument('--threads', type=int, default=1,
                   help='TwinExecutor threads polling the twins (several twins: up to the'
                   ' number of cores)')
    p.add_argument('--compile-only', action='store_true',
                   help='compile (or load) the twin kernels into the numba cache and exit: run'
                   ' it once after install or colcon build, so the node starts in seconds')
    return p


def compile_only(gearset_config=''):
    """Compile the kernels for a gear set (empty: built-in); print what it did; exit code."""
    from gear_twin.twin.kernels import compile_all
    cached, total = cache_state()
    where = cache_dir()
    if total and cached == total:
        print(f'gear_twin_node: twin kernels already in the numba cache ({where}); checking',
              flush=True)
    else:
        print(f'gear_twin_node: compiling the twin kernels into the numba cache ({where}):'
              f' {total - cached} of {total} to compile, usually ~{TYPICAL_COLD_S:.0f} s on a'
              ' 2-core machine, once', flush=True)
    try:
        gs = load_gearset(gearset_config) if gearset_config else None
        seconds = compile_all(gs)
    except (ConfigError, ValueError, RuntimeError, OSError) as exc:
        print(f'gear_twin_node: compiling the kernels failed: {exc}', file=sys.stderr)
        return 1
    cached, total = cache_state()
    if total and cached < total:
        print(f'gear_twin_node: {total - cached} of {total} kernels are still not cached in'
              f' {where} (read-only? set NUMBA_CACHE_DIR to a writable folder)', file=sys.stderr)
        return 1
    print(f'gear_twin_node: twin kernels ready in {seconds:.1f} s ({cached}/{total} cached)',
          flush=True)
    return 0


def main(args=None):
    """
    Run TwinNode(s): ``gear_twin_node [--executor ...] [--namespaces ...] [--ros-args ...]``.

    One twin by default; ``--namespaces /a,/b`` runs one twin per namespace on one executor
    (``--threads`` for TwinExecutor). Exit status 2 with one line on a startup error.
    """
    argv = sys.argv if args is None else args
    plain = rclpy.utilities.remove_ros_args(argv)[1:]
    opts = _main_parser().parse_args(plain)      # --help / bad options exit here
    if opts.compile_only:
        sys.exit(compile_only())
    kind = opts.executor
    names = [n.strip() for n in opts.namespaces.split(',') if n.strip()]
    if not 1 <= opts.threads <= 64:
        print('gear_twin_node: --threads must be 1 .. 64', file=sys.stderr)
        sys.exit(2)
    rclpy.init(args=argv)
    nodes = []
    status = 0
    try:
        for ns in names or [None]:
            kw = {} if ns is None else {'namespace': ns}
            nodes.append(TwinNode(drain=kind != 'events', background_start=True, **kw))
    except StartupError as exc:
        print(f'gear_twin_node: {exc}', file=sys.stderr)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
        sys.exit(2)
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor()
    elif kind == 'single':
        executor = SingleThreadedExecutor()
    else:
        executor = TwinExecutor(threads=opts.threads)
    for node in nodes:
        executor.add_node(node)
    try:
        # spin() of the experimental EventsExecutor does not return on SIGTERM (rclpy 7.1.6):
        # spin in slices and stop when the signal handler has shut the context down.
        while rclpy.ok():
            try:
                executor.spin_once(timeout_sec=0.25)
            except RCLError:
                if rclpy.ok():
                    raise
                break   # a callback raced the signal handler's shutdown: nothing to report
            failed = [n for n in nodes if n.start_error]
            if failed:
                print(f'gear_twin_node: {failed[0].start_error}', file=sys.stderr)
                status = 2
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in nodes:
            node.drain()     # what DDS still holds: recorded and computed, not dropped
        if isinstance(executor, TwinExecutor):
            executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    if status:
        sys.exit(status)


if __name__ == '__main__':
    main()
