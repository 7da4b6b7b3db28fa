"""gear_twin_drive: publish the gear_twin test drive cycle in real time (thin main)."""

import argparse
import sys

from gear_twin.model.params import ConfigError, load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.ros.drive import publish
from gear_twin.twin.drive_cycle import drive_cycle


def _parser():
    p = argparse.ArgumentParser(
        prog='gear_twin_drive', description='Publish the gear_twin test drive cycle in real'
        ' time (torque + speed, or joint_states). ROS arguments go after --ros-args.')
    p.add_argument('--config', default='', help='gear-set YAML (default: the paper gear set)')
    p.add_argument('--duration', type=float, default=20.0, help='cycle duration (s)')
    p.add_argument('--rate', type=float, default=1000.0, help='samples per second (Hz)')
    p.add_argument('--speed-rate', type=float, default=0.0,
                   help='speed samples per second (Hz; 0: same as --rate)')
    p.add_argument('--namespace', default='', help='namespace of the twin (e.g. /rig1)')
    p.add_argument('--joint-state', default='', metavar='NAME',
                   help='publish sensor_msgs/JointState joint_states for joint NAME instead')
    p.add_argument('--frame-id', default='input_shaft', help='header.frame_id of the inputs')
    p.add_argument('--qos', default='sensor_data', choices=('sensor_data', 'reliable'))
    p.add_argument('--loop', action='store_true', help='repeat the cycle until interrupted')
    return p


def main(args=None):
    """Run ``gear_twin_drive``."""
    import rclpy
    from rclpy.utilities import remove_ros_args
    argv = sys.argv if args is None else args
    opts = _parser().parse_args(remove_ros_args(argv)[1:])
    try:
        gs = load_gearset(opts.config or default_gearset_path())
        t, torque, speed = drive_cycle(gs, opts.duration, opts.rate)
    except ConfigError as exc:
        print(f'gear_twin_drive: {exc}', file=sys.stderr)
        return 2
    speed_every = 1 if not opts.speed_rate else max(1, int(round(opts.rate / opts.speed_rate)))
    rclpy.init(args=argv)
    node = rclpy.create_node('gear_twin_drive', namespace=opts.namespace or None)
    try:
        publish(node, opts, t, torque, speed, speed_every)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
