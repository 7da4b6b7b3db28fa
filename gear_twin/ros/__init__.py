"""The ROS 2 layer (rclpy): the twin node, its executor, the drive-cycle publisher and echo."""
