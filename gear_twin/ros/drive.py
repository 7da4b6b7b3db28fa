"""
Publish a sampled drive cycle in real time on the twin's input topics (``gear_twin_drive``).

Stamps are the wall clock at the sample: ``torque`` (geometry_msgs/WrenchStamped,
wrench.torque.z) and ``speed`` (geometry_msgs/TwistStamped, twist.angular.z), or
``joint_states`` (sensor_msgs/JointState) with a joint name. The cycle itself is
:func:`gear_twin.twin.drive_cycle.drive_cycle`; the command line is :mod:`gear_twin.cli.drive`.
"""

import time


def publish(node, opts, t, torque, speed, speed_every):
    """
    Publish (t, torque, speed) on node at its recorded timing; opts: the gear_twin_drive options.

    opts.joint_state (joint name or ''), .frame_id, .qos ('sensor_data' / 'reliable'), .rate
    (Hz, for the log line), .loop (repeat until interrupted); speed_every: publish every n-th
    speed sample (torque at every sample).
    """
    from gear_twin.ros.parameters import _qos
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
