# vivla_controller: its parameters and defaults (generated from the node's ParamTable; use with
#   vivla node ... --ros-args --params-file config/vivla_controller.yaml)
vivla_controller:
  ros__parameters:
    # configure + activate on the first joint state (false: wait for a lifecycle manager)
    autostart: true
    # fraction of the Franka velocity/acceleration/jerk limits used for motion [0.01, 1.0]
    safety_factor: 0.5
    # fraction of the Franka acceleration/jerk limits used to brake on e-stop [0.1, 1.0]
    estop_factor: 1.0
    # s without a valid chunk/target before a moving arm is stopped (0 = off) [0.0, 60.0]
    watchdog_timeout: 1.0
    # rad between measured and commanded joints that forces a resync [0.01, 3.0]
    resync_tolerance: 0.25
    # most points a chunk may hold [1, 100000]
    max_points: 256
    # positions outside the joint limits: 'clamp' them or 'reject' the chunk (one of clamp, reject)
    out_of_limits: "reject"
    # a chunk waypoint outside the box / below the table: 'reject' the chunk or 'truncate' it before that waypoint (one of reject, truncate)
    outside_workspace: "reject"
    # check end-effector waypoints and the streamed command against the box
    check_workspace: true
    # m, workspace box lower corner (x, y, z) in panda_link0
    workspace_min: [0.15, -0.6, 0.005]
    # m, workspace box upper corner (x, y, z) in panda_link0
    workspace_max: [0.85, 0.6, 0.9]
    # m, table top z in panda_link0 [-2.0, 2.0]
    table_height: 0.0
    # m, clearance the end effector keeps above the table [0.0, 0.5]
    table_margin: 0.01
    # s; with use_sim_time, stream at most this far ahead of /clock (flow control: a lockstep sim advances one step per command) [0.001, 0.5]
    sim_lead_time: 0.02
    # s; 0 = off: after a stall the stream resumes where it left off (positions continuous). > 0: a gap this long restarts the motion from rest at the measured pose, for a robot driver that starts a new motion after a gap [0.0, 10.0]
    stall_restart_time: 0.0
    # s without a joint state: the robot is gone (driver/sim down), the stream pauses; the next joint state restarts it at rest (from the measured pose when that is more than 0.02 rad from the last command: a restarted robot) (0 = off) [0.0, 10.0]
    state_timeout: 1.0
    # Hz, status topic rate (diagnostics at 1 Hz) [0.1, 100.0]
    status_rate: 10.0
