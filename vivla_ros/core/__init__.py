"""ROS-free cores of the nodes: smoothing, kinematics, safety, demo processing, the ingest's queue and demo life
cycle, the controller's stream clock, the token policy. No rclpy imports here; tests drive them without DDS."""
