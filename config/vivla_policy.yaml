# vivla_policy: its parameters and defaults (generated from the node's ParamTable; use with
#   vivla node ... --ros-args --params-file config/vivla_policy.yaml)
vivla_policy:
  ros__parameters:
    # policy checkpoint folder (safetensors + JSON); '' = the shipped token policy (models/checkpoints/token_policy)
    checkpoint: ""
    # hold the chunks of a new demo until 'go' arrives on /demo/control (the operator reads /vivla/plan first)
    require_confirm: false
    # token policy: how the action side reads the plan's object / goal pointers: hard = each step's argmax slot (as in training under teacher forcing), soft = the softmax mixture of the slots (one of hard, soft)
    pointer_decoding: "hard"
    # torch device: cpu or cuda[:i]
    device: "cpu"
    # rate of the actions inside a chunk (the training data's rate) [0.1, 1000.0]
    action_rate_hz: 10.0
    # actions per published chunk (<= the model's chunk) [1, 256]
    chunk_size: 8
    # start the next inference once this fraction of a chunk has elapsed [0.01, 1.0]
    replan_fraction: 0.5
    # inputs older than this are stale and not used [0.001, 60.0]
    max_obs_age_s: 0.5
    # publish nothing until a processed demo arrived
    require_demo: true
    # frame rate of the processed demo (the ingest node's fps) [0.1, 240.0]
    demo_fps: 10.0
    # token policy: while a node publishes /demo/semantic_flow, a processed demo waits at most this long (wall s) for its flow before the policy builds the flow from the demo's frames itself (a lost DDS sample of the flow is resent after ~0.1 s with the stack's DDS profile, ~3 s with Fast DDS's defaults) [0.0, 60.0]
    flow_wait_s: 5.0
    # torch CPU threads for inference (0 = torch's default) [0, 256]
    threads: 1
    # when a chunk is due, wait at most this long (wall s) for a camera frame newer than the newest one, unless that one arrived within 10 ms (0 = infer on the newest frame as it is) [0.0, 5.0]
    frame_wait_s: 0.15
    # how often the inference thread checks whether a chunk is due [0.001, 1.0]
    loop_period_s: 0.01
    # rate of the learned perception on the agentview camera (objects on /vivla/objects); 0 = off [0.0, 100.0]
    perception_rate_hz: 5.0
    # segmenter checkpoint folder; '' = models/checkpoints/segmenter
    segmenter: ""
