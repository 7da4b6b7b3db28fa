"""gear_twin_echo: print the messages of a topic, like ros2 topic echo (thin main)."""

import argparse
import sys

from gear_twin.ros.echo import (_scalar, adapted_qos, discover, flatten, get_field, message_class,
                                to_lines)


def _parser():
    p = argparse.ArgumentParser(prog='gear_twin_echo',
                                description='Print the messages of a ROS 2 topic.')
    p.add_argument('topic', help='topic name (relative names resolve in --namespace)')
    p.add_argument('type', nargs='?', default='',
                   help='message type (default: discovered from the graph)')
    p.add_argument('--namespace', default='', help='namespace to resolve relative names in')
    p.add_argument('--field', default='', help='print only this dotted field')
    p.add_argument('--count', type=int, default=0, help='stop after N messages (0: never)')
    p.add_argument('--once', action='store_true', help='stop after one message')
    p.add_argument('--csv', action='store_true', help='one line of numeric fields per message')
    p.add_argument('--timeout', type=float, default=10.0,
                   help='seconds to wait for a publisher when the type is not given')
    return p


def main(args=None):
    """Run ``gear_twin_echo``."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.utilities import remove_ros_args
    argv = sys.argv if args is None else args
    opts = _parser().parse_args(remove_ros_args(argv)[1:])
    limit = 1 if opts.once else opts.count
    rclpy.init(args=argv)
    node = rclpy.create_node('gear_twin_echo', namespace=opts.namespace or None,
                             start_parameter_services=False)
    status = 0
    try:
        topic = node.resolve_topic_name(opts.topic)
        type_name, profiles = (opts.type, node.get_publishers_info_by_topic(topic)) \
            if opts.type else discover(node, topic, opts.timeout)
        if not type_name:
            print(f'gear_twin_echo: no publisher of {topic} within {opts.timeout:g} s; give'
                  ' the type to wait longer', file=sys.stderr)
            return 1
        if not isinstance(profiles, list):
            profiles = []
        profiles = [getattr(p, 'qos_profile', p) for p in profiles]
        cls = message_class(type_name)
        seen = [0]

        def on_msg(msg):
            if opts.field:
                print(_scalar(get_field(msg, opts.field)), flush=True)
            elif opts.csv:
                flat = flatten(msg)
                if seen[0] == 0:
                    print(','.join(k for k, _ in flat))
                print(','.join(repr(v) for _, v in flat), flush=True)
            else:
                print('\n'.join(to_lines(msg)) + '\n---', flush=True)
            seen[0] += 1

        node.create_subscription(cls, topic, on_msg, adapted_qos(profiles))
        while rclpy.ok() and (not limit or seen[0] < limit):
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, ImportError, AttributeError) as exc:
        print(f'gear_twin_echo: {exc}', file=sys.stderr)
        status = 2
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    sys.exit(main())
