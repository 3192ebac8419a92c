# vivla_sim: its parameters and defaults (generated from the node's ParamTable; use with
#   vivla node ... --ros-args --params-file config/vivla_sim.yaml)
vivla_sim:
  ros__parameters:
    # task of the suite (sim_bridge.tasks, 372 tasks; `vivla tasks` lists them); applied by /sim/reset
    task: "touch_red"
    # layout seed; applied by /sim/reset
    seed: 0
    # robot at the table (one of panda, ur5, allegro_hand) (read at start only)
    embodiment: "panda"
    # Hz of sim time for /joint_states (>= 100 for the controller) [1.0, 1000.0]
    joint_state_rate: 250.0
    # Hz of sim time for the camera images; 0 disables the cameras [0.0, 200.0]
    camera_rate: 30.0
    # camera image width, px [16, 640]
    image_width: 128
    # camera image height, px [16, 640]
    image_height: 128
    # publish the agentview depth image (32FC1, m) and its camera_info with the RGB (read at start only)
    depth: true
    # sim speed vs wall clock: 1 real time, >1 faster, 0 as fast as possible [0.0, 1000.0]
    real_time_factor: 1.0
    # advance one 1 ms step per received joint command (ignores real_time_factor) (read at start only)
    lockstep: false
    # publish /clock every this many physics steps; 0 disables /clock [0, 1000]
    clock_period_steps: 1
    # Hz of sim time for /sim/task_success [0.1, 1000.0]
    success_rate: 10.0
    # libfranka-style limit checks on every command (off only for debugging)
    check_limits: true
