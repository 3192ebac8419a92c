"""ROS-free cores of the nodes (smoothing, kinematics, safety, demo processing). No rclpy imports here."""
