"""Learning: data generation, training recipes and their commands for policy v2 (imports sim_bridge, models and
the ROS-free cores; nothing here is imported by a node at run time)."""
