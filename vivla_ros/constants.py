"""The one place for topic names, joint names and robot limits.

Pure Python (no rclpy, no torch) so that sim_bridge, the cores and the tests can import it.
Limits: Franka documentation, "Robot and interface specifications / control parameters";
position limits are read from the URDF (see ``sim_bridge.robots``) and checked against these
numbers in the tests.
"""

from __future__ import annotations

from pathlib import Path

# ---------------------------------------------------------------- joints
ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS: tuple[str, ...] = ("panda_finger_joint1", "panda_finger_joint2")
ALL_JOINTS: tuple[str, ...] = ARM_JOINTS + FINGER_JOINTS
#: the gripper channel of an action chunk (finger position = half the gripper width)
GRIPPER_CHANNEL: str = "panda_finger_joint1"
CHUNK_JOINTS: tuple[str, ...] = ARM_JOINTS + (GRIPPER_CHANNEL,)
BASE_FRAME: str = "panda_link0"
EE_FRAME: str = "panda_hand"
TCP_FRAME: str = "panda_hand_tcp"  # may not exist in every URDF; fall back to EE_FRAME

# ---------------------------------------------------------------- limits (Franka docs)
Q_MAX: tuple[float, ...] = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973)
Q_MIN: tuple[float, ...] = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973)
DQ_MAX: tuple[float, ...] = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)
DDQ_MAX: tuple[float, ...] = (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)
DDDQ_MAX: tuple[float, ...] = (7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0)
TAU_MAX: tuple[float, ...] = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
DTAU_MAX: float = 1000.0  # Nm/s
GRIPPER_WIDTH_MAX: float = 0.08  # m (each finger 0..0.04)
GRIPPER_SPEED_MAX: float = 0.1  # m/s
#: a comfortable home configuration (the libfranka examples' "ready" pose)
Q_HOME: tuple[float, ...] = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)

CONTROL_PERIOD_S: float = 1e-3  # 1 kHz, as libfranka (kDeltaT)
SIM_TIMESTEP_S: float = 1e-3

# ---------------------------------------------------------------- workspace (in panda_link0)
TABLE_HEIGHT: float = 0.0  # table top z in the base frame; the arm base stands on the table
WORKSPACE_MIN: tuple[float, float, float] = (0.15, -0.6, 0.005)
WORKSPACE_MAX: tuple[float, float, float] = (0.85, 0.6, 0.9)

# ---------------------------------------------------------------- topics
TOPIC_JOINT_STATES = "/joint_states"
TOPIC_JOINT_COMMAND = "/franka/joint_command"
TOPIC_GRIPPER_COMMAND = "/franka/gripper_command"
TOPIC_TARGET_POSE = "/franka/target_pose"
TOPIC_ESTOP = "/franka/estop"
TOPIC_CONTROLLER_STATUS = "/franka/controller_status"
TOPIC_ARM_ERROR = "/franka/error"
TOPIC_DIAGNOSTICS = "/diagnostics"
TOPIC_CLOCK = "/clock"
TOPIC_AGENTVIEW_IMAGE = "/camera/agentview/image_raw"
TOPIC_AGENTVIEW_INFO = "/camera/agentview/camera_info"
TOPIC_AGENTVIEW_DEPTH = "/camera/agentview/depth/image_raw"  # 32FC1, metres along the optical axis
TOPIC_AGENTVIEW_DEPTH_INFO = "/camera/agentview/depth/camera_info"
TOPIC_AGENTVIEW_POSE = "/camera/agentview/pose"  # latched PoseStamped: the optical frame in panda_link0 (no tf2)
TOPIC_WRIST_IMAGE = "/camera/wrist/image_raw"
TOPIC_WRIST_INFO = "/camera/wrist/camera_info"
TOPIC_TASK_SUCCESS = "/sim/task_success"
#: std_msgs/String JSON: the sim's success predicate, step by step (ground truth for benches; never a policy input)
TOPIC_TASK_STAGE = "/sim/task_stage"
SERVICE_SIM_RESET = "/sim/reset"
SERVICE_SIM_CLEAR_ERROR = "/sim/clear_error"
TOPIC_ACTION_CHUNK = "/vivla/action_chunk"
TOPIC_LATENT_ACTIONS = "/vivla/latent_actions"
TOPIC_TASK_PROGRESS = "/vivla/task_progress"
TOPIC_POLICY_STATUS = "/vivla/policy_status"
TOPIC_EE_CHUNK = "/vivla/ee_chunk"  # nav_msgs/Path: the token policy's end-effector chunk, stamped as the joint chunk
TOPIC_PLAN = "/vivla/plan"  # std_msgs/String (latched): the plan the policy decoded from the demo, as text
TOPIC_OBJECTS = "/vivla/objects"  # visualization_msgs/MarkerArray: the objects the policy's perception sees
TOPIC_INSTRUCTION = "/instruction"
TOPIC_DEMO_VIDEO = "/demo/video"
TOPIC_DEMO_VIDEO_COMPRESSED = "/demo/video/compressed"
TOPIC_DEMO_CONTROL = "/demo/control"
TOPIC_DEMO_STATUS = "/demo/status"
TOPIC_DEMO_PROCESSED = "/demo/processed"
TOPIC_DEMO_FLOW = "/demo/semantic_flow"  # std_msgs/String JSON (models.perception.flow.SemanticFlow), latched
TOPIC_DEMO_FLOW_IMAGE = "/demo/flow_image"  # sensor_msgs/Image rgb8: what the ingest understood, latched
SERVICE_DEMO_LOAD = "/demo/load"

CAMERAS: tuple[str, ...] = ("agentview", "wrist")

# ---------------------------------------------------------------- node names
NODE_SIM = "vivla_sim"
NODE_CONTROLLER = "vivla_controller"
NODE_INGEST = "vivla_ingest"
NODE_POLICY = "vivla_policy"

# ---------------------------------------------------------------- shipped checkpoints (folders of safetensors + JSON)
#: the repository's checkpoint folder
CHECKPOINTS_DIR = Path(__file__).resolve().parents[1] / "models" / "checkpoints"
#: the shipped policy: policy v2 on semantic-flow tokens (the default of the policy node, `vivla demo` and `vivla eval`)
DEFAULT_POLICY_CHECKPOINT = CHECKPOINTS_DIR / "token_policy"
#: the legacy pixel policy (the image path's ViVLA, kept for bigger machines and as a baseline)
LEGACY_POLICY_CHECKPOINT = CHECKPOINTS_DIR / "policy_tiny"
