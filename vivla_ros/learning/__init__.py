"""Learning: the scripted experts (``experts``), closed-loop episodes without DDS (``rollout``: the core of ``vivla
eval`` and ``vivla demo``), data generation, training recipes and their commands for policy v2. It imports sim_bridge,
models and the ROS-free cores; no node imports it at run time."""
