"""rclpy nodes: one Node subclass per file, wiring parameters/topics/QoS to a ROS-free core."""
