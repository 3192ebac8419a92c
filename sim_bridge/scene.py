"""Build the MuJoCo tabletop scene: a table, the task's objects, lights, cameras, and an embodiment.

The robot comes from the ``example-robot-data`` URDF (``sim_bridge.robots.mujoco_urdf_text``: the same
file Pinocchio loads), compiled by MuJoCo's URDF importer through ``mujoco.MjSpec`` and attached into a
world spec. Embodiments:

* ``panda`` (default): fixed base at the world origin, which is ``panda_link0`` on the table top
  (``constants.TABLE_HEIGHT`` = 0). The arm has no actuators (``FrankaSim`` applies joint-impedance torques
  through ``qfrc_applied``); the two fingers get position actuators ``finger1``/``finger2`` (0..0.04 m).
  A ``wrist`` camera sits on ``panda_hand``; a ``tcp`` site marks the grasp point.
* ``ur5``: fixed base, position actuators on all 6 joints (gravity compensated), for rendering expert videos.
* ``allegro_hand``: a floating hand, its palm a child of the mocap body ``hand_mocap`` (move it through
  ``data.mocap_pos/mocap_quat``), position actuators on its 16 joints.

Cameras: ``agentview`` (in front of the table, looking at it) and, for the panda, ``wrist``.
Visual geoms render in group 1; collision geoms are moved to group 3 (hidden by default) so the robot is not
drawn twice. Shadows are off by default (headless software rendering pays dearly for them).
Pure Python + mujoco: imports neither torch nor rclpy.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim_bridge.robots import mujoco_urdf_text, robot_spec
from sim_bridge.tasks import Layout, TaskSpec, get_task, sample_layout
from vivla_ros import constants as C

EMBODIMENTS = ("panda", "ur5", "allegro_hand")
#: sliding / torsional / rolling friction of every task object (it has contact priority, so it holds against the
#: table and the fingers alike). Sliding 0.6: a push at the expert's 2.8 cm height stays below the tipping height
#: r / mu of a 2 cm radius cylinder (3.3 cm), where mu = 1 tipped cylinders over and rolled them away.
OBJECT_FRICTION = "0.6 0.02 0.001"
VISUAL_GROUP = 1
COLLISION_GROUP = 3


@dataclass(frozen=True)
class SceneConfig:
    """How the scene looks (not what is in it: that is the task)."""

    #: which robot stands at the table: one of EMBODIMENTS
    embodiment: str = "panda"
    #: agentview camera position (world frame, m)
    agentview_pos: tuple[float, float, float] = (0.92, 0.0, 0.72)
    #: point the agentview camera looks at
    agentview_target: tuple[float, float, float] = (0.46, 0.0, 0.0)
    #: agentview vertical field of view, degrees
    agentview_fovy: float = 42.0
    #: wrist camera vertical field of view, degrees
    wrist_fovy: float = 75.0
    #: shadow map size; 0 disables shadows (cheap headless rendering)
    shadow_size: int = 0
    #: largest offscreen render size (width and height), pixels
    max_render_size: int = 640
    #: finger position actuator gain (N/m)
    finger_kp: float = 300.0
    #: finger actuator force limit (N, each finger; Franka Hand grasps with up to 70 N)
    finger_force: float = 70.0

    def __post_init__(self) -> None:
        if self.embodiment not in EMBODIMENTS:
            raise ValueError(f"SceneConfig.embodiment must be one of {EMBODIMENTS}, got {self.embodiment!r}")
        for f in ("agentview_fovy", "wrist_fovy"):
            if not 1.0 <= getattr(self, f) <= 170.0:
                raise ValueError(f"SceneConfig.{f} must be in [1, 170] degrees, got {getattr(self, f)!r}")
        if self.shadow_size < 0:
            raise ValueError(f"SceneConfig.shadow_size must be >= 0, got {self.shadow_size!r}")
        if not 16 <= self.max_render_size <= 4096:
            raise ValueError(f"SceneConfig.max_render_size must be in [16, 4096], got {self.max_render_size!r}")
        if self.finger_kp <= 0 or self.finger_force <= 0:
            raise ValueError(
                f"SceneConfig finger gains must be > 0, got kp={self.finger_kp!r} force={self.finger_force!r}"
            )


@dataclass
class Scene:
    """A compiled scene and what the sim needs to know about it."""

    model: mujoco.MjModel
    spec: mujoco.MjSpec
    task: TaskSpec
    layout: Layout
    config: SceneConfig
    #: names of the embodiment's joints, in qpos order
    joint_names: tuple[str, ...]
    #: body ids that belong to the robot
    robot_body_ids: frozenset[int]
    #: segmentation labels: index = label id (0 background, 1 table, 2 robot, then the task objects)
    labels: tuple[str, ...] = field(default_factory=tuple)

    @property
    def embodiment(self) -> str:
        return self.config.embodiment

    def xml(self) -> str:
        """The composed scene as MJCF text (for inspection)."""
        return self.spec.to_xml()


def _look_at(pos, target) -> str:
    """MJCF ``xyaxes`` for a camera at ``pos`` looking at ``target`` with world z up."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    f = target - pos
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return " ".join(f"{v:.6f}" for v in (*x, *y))


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _world_bodies_xml(layout: Layout, config: SceneConfig) -> str:
    """The table, floor, light, agentview camera and task objects, as MJCF children of <worldbody>."""
    bodies = []
    for o in layout.objects:
        s = o.spec
        gtype = "box" if s.shape == "box" else "cylinder"
        quat = (np.cos(o.yaw / 2), 0.0, 0.0, np.sin(o.yaw / 2))
        if s.kind == "object":
            bodies.append(
                f'<body name="{s.name}" pos="{_fmt(o.position)}" quat="{_fmt(quat)}">'
                f'<freejoint name="{s.name}_joint"/>'
                f'<geom name="{s.name}_geom" type="{gtype}" size="{_fmt(s.size)}" rgba="{_fmt(o.rgba)}" '
                f'mass="{s.mass}" '
                f'friction="{OBJECT_FRICTION}" condim="4" priority="1" conaffinity="3" group="{VISUAL_GROUP}"/></body>'
            )
        else:
            bodies.append(
                f'<body name="{s.name}" pos="{_fmt(o.position)}">'
                f'<geom name="{s.name}_geom" type="{gtype}" size="{_fmt(s.size)}" rgba="{_fmt(o.rgba)}" '
                f'contype="0" conaffinity="0" group="{VISUAL_GROUP}"/></body>'
            )
    shadow = "true" if config.shadow_size else "false"
    return f"""
    <light name="top" pos="0.45 0 1.6" dir="0 0 -1" directional="true" castshadow="{shadow}" diffuse="0.5 0.5 0.5"/>
    <geom name="table" type="box" pos="0.35 0 {C.TABLE_HEIGHT - 0.02}" size="0.65 0.8 0.02" rgba="0.62 0.52 0.40 1"
          group="{VISUAL_GROUP}" friction="0.8 0.02 0.001" conaffinity="3"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="4 4 0.1" rgba="0.25 0.26 0.28 1" group="{VISUAL_GROUP}"/>
    <camera name="agentview" pos="{_fmt(config.agentview_pos)}" xyaxes="{
        _look_at(config.agentview_pos, config.agentview_target)
    }"
            fovy="{config.agentview_fovy}"/>
    {"".join(bodies)}
"""


def _robot_spec(name: str) -> mujoco.MjSpec:
    text = mujoco_urdf_text(name)
    compiler = (
        '<mujoco><compiler fusestatic="false" discardvisual="false" balanceinertia="true" strippath="false"/></mujoco>'
    )
    text, n = re.subn(r"(<robot\b[^>]*>)", lambda m: m.group(1) + compiler, text, count=1)
    if n != 1:
        raise ValueError(f"URDF of {name!r} has no <robot> element")
    spec = mujoco.MjSpec.from_string(text)
    for g in spec.geoms:
        if g.contype == 0 and g.conaffinity == 0:  # visual geom from the URDF
            g.group = VISUAL_GROUP
            g.rgba = [0.92, 0.92, 0.94, 1.0] if name == "panda" else [0.7, 0.72, 0.75, 1.0]
        else:
            g.group = COLLISION_GROUP
            g.rgba = [0.5, 0.5, 0.5, 1.0]
    return spec


def build_scene(
    task: TaskSpec | str | None = None, seed: int = 0, config: SceneConfig | None = None, layout: Layout | None = None
) -> Scene:
    """Compose and compile the scene for ``task`` and ``seed`` (or an explicit ``layout``)."""
    config = config or SceneConfig()
    spec_task = get_task(task) if isinstance(task, str) else (task or get_task("touch_red"))
    layout = layout or sample_layout(spec_task, seed)
    robot = _robot_spec(config.embodiment)
    root = robot.worldbody.first_body()
    kind = robot_spec(config.embodiment).kind

    if config.embodiment == "panda":
        for j in robot.joints:
            if j.name in C.ARM_JOINTS:
                j.armature = 0.1  # rotor inertia, as the Franka model in mujoco_menagerie; keeps 1 ms PD stable
                j.damping = [0.0, 0.0, 0.0]
            elif j.name in C.FINGER_JOINTS:
                j.armature = 0.01
                j.damping = [2.0, 0.0, 0.0]
        hand = robot.body("panda_hand")
        if hand is None:
            raise ValueError("panda URDF has no panda_hand body")
        # camera looks along the hand's +z (the approach axis), beside the fingers
        hand.add_camera(name="wrist", pos=[0.06, 0.0, 0.02], quat=_wrist_quat(), fovy=config.wrist_fovy)
        tcp = robot.body("panda_hand_tcp")
        (tcp or hand).add_site(
            name="tcp", pos=[0, 0, 0] if tcp else [0, 0, 0.1034], size=[0.005, 0, 0], rgba=[1, 0, 0, 0], group=4
        )
        for g in robot.geoms:
            if g.contype or g.conaffinity:
                g.friction = [1.2, 0.02, 0.001]
                g.condim = 4
        root.pos = [0.0, 0.0, C.TABLE_HEIGHT]
    elif kind == "arm":
        for b in robot.bodies:
            b.gravcomp = 1.0
        root.pos = [0.0, 0.0, C.TABLE_HEIGHT]
    else:  # floating hand: its root (fixed in the URDF) becomes a mocap body over the table, palm down
        root.mocap = True
        root.pos = [0.45, 0.0, 0.25]
        root.quat = [0.0, 1.0, 0.0, 0.0]
        for b in robot.bodies:
            b.gravcomp = 1.0
        for j in robot.joints:  # the URDF's damping 3-10 and friction 5-12 freeze these 10-60 g links
            j.damping = [0.05, 0.0, 0.0]
            j.frictionloss = 0.0
            j.armature = 0.001
        for g in robot.geoms:  # no self-collision between the fingers (contype 2 & conaffinity 1 = 0);
            if g.contype or g.conaffinity:  # objects and table (conaffinity 3 below) still collide with it
                g.contype, g.conaffinity = 2, 1

    # compose: the robot's MJCF (meshes by absolute path) + the world's bodies, then options by API
    xml = robot.to_xml()
    cut = xml.rindex("</worldbody>")
    xml = xml[:cut] + _world_bodies_xml(layout, config) + xml[cut:]
    world = mujoco.MjSpec.from_string(xml)
    world.compiler.balanceinertia = True  # the Allegro URDF's inertias need it
    world.modelname = f"vivla_{config.embodiment}_{spec_task.name}"
    world.option.timestep = C.SIM_TIMESTEP_S
    world.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    world.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    world.option.impratio = 10.0
    world.visual.global_.offwidth = config.max_render_size
    world.visual.global_.offheight = config.max_render_size
    world.visual.quality.shadowsize = config.shadow_size
    world.visual.headlight.ambient = [0.45, 0.45, 0.45]
    world.visual.headlight.diffuse = [0.45, 0.45, 0.45]
    world.visual.headlight.specular = [0.05, 0.05, 0.05]

    object_joints = {f"{o.spec.name}_joint" for o in layout.objects}
    joint_names = tuple(j.name for j in world.joints if j.name not in object_joints)
    if config.embodiment == "panda":
        for i, jn in enumerate(C.FINGER_JOINTS, start=1):
            a = world.add_actuator(name=f"finger{i}", target=jn, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            a.set_to_position(kp=config.finger_kp, kv=2.0 * np.sqrt(config.finger_kp * 0.03))
            a.ctrlrange = [0.0, 0.04]
            a.ctrllimited = True
            a.forcerange = [-config.finger_force, config.finger_force]
            a.forcelimited = True
    else:
        for jn in joint_names:
            a = world.add_actuator(name=f"act_{jn}", target=jn, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            if kind == "arm":
                a.set_to_position(kp=2000.0, kv=2.0 * np.sqrt(2000.0 * 0.5))
            else:
                a.set_to_position(kp=10.0, kv=0.0)  # joint damping above damps it
    model = world.compile()
    robot_bodies = _robot_body_ids(model, layout)
    labels = ("background", "table", "robot") + tuple(o.spec.name for o in layout.objects)
    return Scene(
        model=model,
        spec=world,
        task=spec_task,
        layout=layout,
        config=config,
        joint_names=joint_names,
        robot_body_ids=frozenset(robot_bodies),
        labels=labels,
    )


def _wrist_quat(tilt_deg: float = 20.0) -> list[float]:
    """Wrist camera orientation in the hand frame: looks along hand +z (the approach axis), tilted
    ``tilt_deg`` toward the fingers (hand -x, the camera sits at +x); image up = hand +x."""
    t = np.deg2rad(tilt_deg)
    look = np.array([-np.sin(t), 0.0, np.cos(t)])
    z_cam = -look  # MuJoCo cameras look along their -z
    y_cam = np.array([1.0, 0.0, 0.0]) - z_cam * z_cam[0]
    y_cam /= np.linalg.norm(y_cam)
    x_cam = np.cross(y_cam, z_cam)
    mat = np.stack([x_cam, y_cam, z_cam], axis=1)  # columns = camera axes in the hand frame
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.reshape(-1))
    return quat.tolist()


def _robot_body_ids(model: mujoco.MjModel, layout: Layout) -> set[int]:
    objects = {o.spec.name for o in layout.objects}
    ids = set()
    for b in range(1, model.nbody):
        name = model.body(b).name
        if name in objects:
            continue
        ids.add(b)
    return ids


def segmentation_label_map(scene: Scene) -> np.ndarray:
    """geom id -> segmentation label id (see ``Scene.labels``)."""
    m = scene.model
    out = np.zeros(m.ngeom, dtype=np.int32)
    index = {name: i for i, name in enumerate(scene.labels)}
    for g in range(m.ngeom):
        body = int(m.geom_bodyid[g])
        name = m.geom(g).name
        if name == "table":
            out[g] = index["table"]
        elif body in scene.robot_body_ids:
            out[g] = index["robot"]
        elif m.body(body).name in index:
            out[g] = index[m.body(body).name]
    return out
