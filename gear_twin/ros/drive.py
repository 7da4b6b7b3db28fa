"""
Test drive cycle for the twin: a pure generator and the ``gear_twin_drive`` publisher.

:func:`drive_cycle` returns sampled input-shaft torque (N m) and speed (rad/s) of a cycle in four
phases (fractions of the duration): run-up from standstill to rated speed and torque, a hold at
rated power with torque ripple at a shaft order, a load step, and a slow linear speed sweep at
rated torque (through the mesh resonance when the rating allows the speed). The demo reuses it.

``gear_twin_drive`` publishes it in real time (stamps = wall clock at the sample) as
``torque`` (geometry_msgs/WrenchStamped, wrench.torque.z) and ``speed`` (geometry_msgs/
TwistStamped, twist.angular.z), or as ``joint_states`` (sensor_msgs/JointState) with
``--joint-state NAME``, in the node's namespace (``--namespace`` or ``--ros-args -r __ns:=``).
"""

import argparse
from dataclasses import dataclass
import math
import sys
import time

from gear_twin.model.params import ConfigError, load_gearset
from gear_twin.model.resources import default_gearset_path
import numpy as np


@dataclass(frozen=True)
class CyclePhases:
    """Fractions of the cycle duration and the shape of each phase (SI, fractions)."""

    run_up: float = 0.2            # fraction: standstill -> rated speed and torque
    hold: float = 0.25             # fraction: rated power with torque ripple
    step: float = 0.15             # fraction: torque stepped to step_factor x rated
    # the rest: speed sweep at rated torque
    ripple: float = 0.05           # torque ripple amplitude / rated torque
    ripple_order: float = 2.0      # ripple frequency in multiples of the shaft speed
    step_factor: float = 1.5       # torque during the load step / rated torque
    sweep_start: float = 0.25      # sweep start speed / rated speed
    sweep_end: float = 0.0         # sweep end speed / rated speed; 0: 0.9 x max_speed_factor

    def __post_init__(self):
        for name in ('run_up', 'hold', 'step'):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f'drive cycle {name} = {v!r}: allowed range [0, 1]')
        if self.run_up + self.hold + self.step > 1.0 + 1e-12:
            raise ConfigError('drive cycle: run_up + hold + step must not exceed 1')
        if not 0.0 <= self.ripple < 1.0:
            raise ConfigError(f'drive cycle ripple = {self.ripple!r}: allowed range [0, 1)')
        if not self.sweep_start > 0.0 or self.sweep_end < 0.0:
            raise ConfigError('drive cycle: sweep_start must be > 0 and sweep_end >= 0')


def drive_cycle(gearset, duration, rate, phases=CyclePhases(), t0=0.0):
    """
    Sample the drive cycle: return (t (s), torque (N m), speed (rad/s)) arrays.

    gearset: GearSet (its rating sets rated torque, speed and the speed limit); duration (s);
    rate: samples per second (Hz); t0: time of the first sample (s). The speed integral gives
    the shaft angle for the ripple, so the ripple follows the shaft order at any speed.
    Torque and speed stay within the rating's input limits (|T| <= max_torque_factor x rated,
    speed in (0, max_speed_factor x rated]).
    """
    if not (duration > 0.0 and math.isfinite(duration)):
        raise ConfigError(f'drive cycle duration = {duration!r}: must be > 0 s')
    if not (rate > 0.0 and math.isfinite(rate)):
        raise ConfigError(f'drive cycle rate = {rate!r}: must be > 0 Hz')
    r = gearset.rating
    w_rated, t_rated = r.speed, r.torque
    n = max(2, int(round(duration * rate)) + 1)
    t = np.arange(n) / rate
    u = t / duration
    a, b, c = phases.run_up, phases.run_up + phases.hold, \
        phases.run_up + phases.hold + phases.step
    end = phases.sweep_end if phases.sweep_end > 0.0 else 0.9 * r.max_speed_factor
    w_start = phases.sweep_start * w_rated
    speed = np.empty(n)
    torque = np.empty(n)
    # Run-up: smooth (half-cosine) ramp of speed and torque from standstill.
    up = u < a
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.clip(u / a if a > 0 else 1.0, 0.0, 1.0))
    speed[up] = w_rated * ramp[up]
    torque[up] = t_rated * ramp[up]
    mid = (u >= a) & (u < c)
    speed[mid] = w_rated
    torque[mid] = t_rated
    torque[(u >= b) & (u < c)] = phases.step_factor * t_rated
    # Sweep: rated speed -> sweep start (half-cosine, 5 % of the sweep), then linear to the end.
    sw = u >= c
    if np.any(sw):
        span = max(1.0 - c, 1e-12)
        v = (u[sw] - c) / span
        settle = 0.05
        lo = w_rated + (w_start - w_rated) * (0.5 - 0.5 * np.cos(np.pi * np.clip(
            v / settle, 0.0, 1.0)))
        lin = w_start + (end * w_rated - w_start) * np.clip((v - settle) / (1 - settle), 0, 1)
        speed[sw] = np.where(v < settle, lo, lin)
        torque[sw] = t_rated
    # Ripple at ripple_order x shaft frequency during hold, step and sweep.
    angle = np.concatenate(([0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) / rate)))
    on = u >= a
    torque[on] += phases.ripple * t_rated * np.sin(phases.ripple_order * angle[on])
    limit = r.max_speed_factor * w_rated
    speed = np.clip(speed, 0.0, limit)
    torque = np.clip(torque, -r.max_torque_factor * t_rated, r.max_torque_factor * t_rated)
    return t + t0, torque, speed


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
        _publish(node, opts, t, torque, speed, speed_every)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _publish(node, opts, t, torque, speed, speed_every):
    from gear_twin.ros.node import _qos
    from geometry_msgs.msg import TwistStamped, WrenchStamped
    from sensor_msgs.msg import JointState
    qos = _qos(opts.qos, 100)
    if opts.joint_state:
        pub_j = node.create_publisher(JointState, 'joint_states', qos)
        js = JointState(name=[opts.joint_state])
        js.header.frame_id = opts.frame_id
    else:
        pub_t = node.create_publisher(WrenchStamped, 'torque', qos)
        pub_s = node.create_publisher(TwistStamped, 'speed', qos)
        wm, tm = WrenchStamped(), TwistStamped()
        wm.header.frame_id = tm.header.frame_id = opts.frame_id
    node.get_logger().info(f'publishing {t[-1]:g} s drive cycle at {opts.rate:g} Hz'
                           f'{" in a loop" if opts.loop else ""}')
    while True:
        start = time.time_ns()
        start_mono = time.monotonic()
        for k in range(t.size):
            due = start_mono + t[k]
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            sec, nsec = divmod(start + int(round(t[k] * 1e9)), 1000000000)
            if opts.joint_state:
                js.header.stamp.sec, js.header.stamp.nanosec = sec, nsec
                js.velocity = [float(speed[k])]
                js.effort = [float(torque[k])]
                js.position = []
                pub_j.publish(js)
                continue
            wm.header.stamp.sec, wm.header.stamp.nanosec = sec, nsec
            wm.wrench.torque.z = float(torque[k])
            pub_t.publish(wm)
            if k % speed_every == 0:
                tm.header.stamp.sec, tm.header.stamp.nanosec = sec, nsec
                tm.twist.angular.z = float(speed[k])
                pub_s.publish(tm)
        if not opts.loop:
            break


if __name__ == '__main__':
    sys.exit(main())
