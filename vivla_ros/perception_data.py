"""Rendered data for the perception segmenter (training) and sim ground truth (``vivla bench perception``).

Labels come from MuJoCo's segmentation render, the free stand-in for SAM: class per pixel (background, effector,
solid, flat target) and the projected points the heatmaps learn (effector tip, object centres). Nothing here
runs at perception time: the network sees only the RGB.

``render_stills`` poses each embodiment kinematically (IK for the arms, the mocap body for the hand) near the
objects of procedurally sampled multi-object scenes, with camera / lighting jitter, recoloured objects (an unseen
colour must still segment), a jittered table colour and, now and then, an object held at the tool point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vivla_ros import constants as C

EMBODIMENTS: tuple[str, ...] = ("panda", "ur5", "allegro_hand")
#: most heatmap points per channel and image (tip: 1; centres: the scene's solids / targets)
MAX_POINTS = 8
#: an object's centre is a heatmap target only when at least this many of its pixels are visible
MIN_VISIBLE_PX = 4


@dataclass
class Stills:
    """Rendered training images with labels. Arrays only (saved with ``np.savez``, loaded without pickle)."""

    rgb: np.ndarray  # uint8 [N, S, S, 3]
    labels: np.ndarray  # uint8 [N, S, S] class ids (models.perception.config.CLASSES)
    points: np.ndarray  # float32 [N, 4, MAX_POINTS, 2] pixel (u, v) per heatmap channel, nan-padded
    embodiment: np.ndarray  # int8 [N] index into EMBODIMENTS
    seed: np.ndarray  # int64 [N] scene seed
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.rgb)

    def save(self, path) -> None:
        import json

        np.savez_compressed(
            path,
            rgb=self.rgb,
            labels=self.labels,
            points=self.points,
            embodiment=self.embodiment,
            seed=self.seed,
            meta=np.frombuffer(json.dumps(self.meta).encode(), np.uint8),
        )

    @classmethod
    def load(cls, path) -> "Stills":
        import json

        with np.load(path, allow_pickle=False) as z:
            return cls(
                z["rgb"], z["labels"], z["points"], z["embodiment"], z["seed"], json.loads(bytes(z["meta"]).decode())
            )

    @classmethod
    def concat(cls, parts: list["Stills"]) -> "Stills":
        return cls(
            *(
                np.concatenate([getattr(p, k) for p in parts])
                for k in ("rgb", "labels", "points", "embodiment", "seed")
            ),
            meta=parts[0].meta if parts else {},
        )


def class_map(seg: np.ndarray, names: tuple[str, ...], kinds: dict[str, str]) -> np.ndarray:
    """MuJoCo label ids [H, W] (names: id -> name) -> class ids uint8 [H, W]: robot -> effector,
    free objects -> solid, targets -> flat, the rest (background, table) -> background."""
    lut = np.zeros(len(names), np.uint8)
    for i, n in enumerate(names):
        if n == "robot":
            lut[i] = 1
        elif n in kinds:
            lut[i] = 2 if kinds[n] == "object" else 3
    return lut[seg]


class _Poser:
    """Puts one embodiment's tool point at a requested position (kinematically, no physics)."""

    def __init__(self, sim):
        import mujoco

        from vivla_ros.learning.experts import make_driver

        self.sim, self._mj = sim, mujoco
        self.driver = make_driver(sim)
        self.home_q = sim.state().q.copy()
        if sim.embodiment in ("panda", "ur5"):
            self.rot0 = self.driver.rot  # the tool orientation of home (fingers down)
        else:
            self.mocap_quat0 = sim.data.mocap_quat[0].copy()

    def pose(self, p: np.ndarray, yaw: float, rng) -> bool:
        sim, mj = self.sim, self._mj
        rz = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        if sim.embodiment == "panda":
            import pinocchio as pin

            res = self.driver.kin.ik(pin.SE3(rz @ self.rot0, p), q_seed=np.asarray(C.Q_HOME))
            if not res.success:
                return False
            w = float(rng.uniform(0.0, C.GRIPPER_WIDTH_MAX))
            sim.set_joint_positions(np.concatenate([res.q, [w / 2, w / 2]]))
        elif sim.embodiment == "ur5":
            q, ok = self.driver.ik.solve(p, rz @ self.rot0, self.home_q)
            if not ok:
                return False
            sim.set_joint_positions(q)
        else:
            d = sim.data
            qz = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
            quat = np.zeros(4)
            mj.mju_mulQuat(quat, qz, self.mocap_quat0)
            sim.set_mocap_pose(d.mocap_pos[0], quat)
            fingers = self.home_q + rng.uniform(-0.25, 0.25, size=self.home_q.shape)
            sim.set_joint_positions(fingers)  # mj_forward: the tip offset at this yaw and finger pose
            offset = d.xpos[self.driver.tip] - d.mocap_pos[0]
            sim.set_mocap_pose(p - offset)
            mj.mj_forward(sim.model, d)
        return True


def _tip_visible(uv, effector_mask: np.ndarray, radius: int = 4) -> bool:
    H, W = effector_mask.shape
    if not np.all(np.isfinite(uv)):
        return False
    u, v = int(round(uv[0])), int(round(uv[1]))
    if not (0 <= u < W and 0 <= v < H):
        return False
    return bool(effector_mask[max(0, v - radius) : v + radius + 1, max(0, u - radius) : u + radius + 1].any())


def frame_truth(sim, driver, size: int, camera: str = "agentview", depth: bool = False) -> dict:
    """Render one frame and its ground truth: rgb, class labels, heatmap points, object centres (3D + pixel +
    visible px), the tool point (3D + pixel + visible), the camera (K, pose), optionally depth."""
    from models.perception.camera import PinholeCamera

    rgb = sim.render(camera, size, size)
    seg, names = sim.render_segmentation(camera, size, size)
    kinds = {o.spec.name: o.spec.kind for o in sim.layout.objects}
    labels = class_map(seg, names, kinds)
    cam = PinholeCamera.from_fovy(sim.camera_fovy(camera), size, size, sim.camera_pose(camera))
    objs = []
    pts = np.full((4, MAX_POINTS, 2), np.nan, np.float32)
    n_pts = [0, 0, 0, 0]
    for o in sim.layout.objects:
        name = o.spec.name
        p3 = np.asarray(sim.object_position(name), float)
        uv = cam.project(p3)
        vis = int((seg == names.index(name)).sum())
        touch = bool(sim.robot_touches(name))
        objs.append(
            {
                "name": name,
                "kind": o.spec.kind,
                "colour": o.colour,
                "p": p3,
                "uv": uv,
                "visible_px": vis,
                "touch": touch,
            }
        )
        for ch, on in ((1 if o.spec.kind == "object" else 2, True), (3, touch)):
            if on and vis >= MIN_VISIBLE_PX and n_pts[ch] < MAX_POINTS:
                pts[ch, n_pts[ch]] = uv
                n_pts[ch] += 1
    tip3 = np.asarray(driver.tool_point(), float)
    tip_uv = cam.project(tip3)
    tip_vis = _tip_visible(tip_uv, labels == 1)
    if tip_vis:
        pts[0, 0] = tip_uv
    out = {
        "rgb": rgb,
        "labels": labels,
        "points": pts,
        "objects": objs,
        "tip": tip3,
        "tip_uv": tip_uv,
        "tip_visible": tip_vis,
        "camera": cam,
        "seg": seg,
        "seg_names": names,
    }
    if depth:
        out["depth"] = sim.render_depth(camera, size, size)
    return out


def _random_rgba(rng) -> np.ndarray:
    import colorsys

    h, s, v = rng.uniform(0, 1), rng.uniform(0.35, 1.0), rng.uniform(0.3, 1.0)
    return np.array([*colorsys.hsv_to_rgb(h, s, v), 1.0])


def render_stills(
    embodiment: str,
    seeds: list[int],
    per_scene: int = 8,
    size: int = 128,
    *,
    camera_jitter: float = 1.0,
    lighting_jitter: float = 1.0,
    p_recolour: float = 0.4,
    p_held: float = 0.15,
    progress=None,
) -> Stills:
    """``per_scene`` posed renders of each scene seed, for one embodiment (see the module doc)."""
    import mujoco

    from sim_bridge.experts import ViewJitter
    from sim_bridge.scene import SceneConfig
    from sim_bridge.sim import FrankaSim, SimConfig
    from sim_bridge.tasks import sample_scene, tasks_in

    if embodiment not in EMBODIMENTS:
        raise ValueError(f"embodiment must be one of {EMBODIMENTS}, got {embodiment!r}")
    sim = None
    rgbs, labs, pts, seeds_out = [], [], [], []
    try:
        for seed in seeds:
            rng = np.random.default_rng([int(seed), EMBODIMENTS.index(embodiment), 17])
            layout = sample_scene(int(seed))
            tasks = tasks_in(layout)
            if not tasks:
                continue
            if sim is None:
                sim = FrankaSim(tasks[0], int(seed), SimConfig(scene=SceneConfig(embodiment=embodiment)))
            sim.reset(tasks[0], int(seed), layout=layout)
            poser = _Poser(sim)
            m = sim.model
            table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
            table_rgba = m.geom_rgba[table].copy()
            solids = [o for o in layout.objects if o.spec.kind == "object"]
            for k in range(per_scene):
                sim.reset(tasks[0], int(seed), layout=layout)  # objects back at the layout, colours restored
                if rng.uniform() < p_recolour:
                    for o in layout.objects:
                        sim.set_object_rgba(o.spec.name, _random_rgba(rng))
                m.geom_rgba[table] = np.clip(table_rgba + np.r_[rng.uniform(-0.12, 0.12, 3), 0.0], 0, 1)
                near = layout.objects[int(rng.integers(len(layout.objects)))]
                if rng.uniform() < 0.7:
                    top = near.position[2] + (near.spec.size[-1] if near.spec.kind == "object" else 0.0)
                    touching = rng.uniform() < 0.35  # at touching height (labels: the sim's contacts), else above
                    p = np.asarray(near.position, float) + np.r_[rng.normal(0, 0.012 if touching else 0.03, 2), 0.0]
                    p[2] = top + (rng.uniform(-0.008, 0.004) if touching else rng.uniform(0.004, 0.14))
                else:
                    p = np.array([rng.uniform(0.3, 0.7), rng.uniform(-0.35, 0.35), rng.uniform(0.03, 0.35)])
                if not poser.pose(p, float(rng.uniform(-0.8, 0.8)), rng):
                    continue
                if solids and rng.uniform() < p_held:
                    o = solids[int(rng.integers(len(solids)))]
                    sim.place_object(o.spec.name, poser.driver.tool_point() - np.array([0.0, 0.0, 0.005]))
                with ViewJitter(
                    sim,
                    camera=camera_jitter * float(rng.uniform()),
                    lighting=lighting_jitter * float(rng.uniform()),
                    seed=int(rng.integers(1 << 30)),
                ):
                    mujoco.mj_forward(m, sim.data)
                    fr = frame_truth(sim, poser.driver, size)
                rgbs.append(fr["rgb"])
                labs.append(fr["labels"])
                pts.append(fr["points"])
                seeds_out.append(int(seed))
                if progress is not None:
                    progress(1)
            m.geom_rgba[table] = table_rgba
    finally:
        if sim is not None:
            sim.close()
    n = len(rgbs)
    return Stills(
        np.asarray(rgbs, np.uint8).reshape(n, size, size, 3),
        np.asarray(labs, np.uint8).reshape(n, size, size),
        np.asarray(pts, np.float32).reshape(n, 4, MAX_POINTS, 2),
        np.full(n, EMBODIMENTS.index(embodiment), np.int8),
        np.asarray(seeds_out, np.int64),
        meta={
            "size": size,
            "per_scene": per_scene,
            "camera_jitter": camera_jitter,
            "lighting_jitter": lighting_jitter,
            "p_recolour": p_recolour,
            "p_held": p_held,
        },
    )


def render_episodes(
    embodiment: str,
    seeds: list[int],
    size: int = 128,
    *,
    camera_jitter: float = 1.0,
    lighting_jitter: float = 1.0,
    record_hz: float = 10.0,
    progress=None,
) -> Stills:
    """Frames of scripted-expert episodes (one per seed: a template, then a seen task of it that the expert
    supports), with the
    physics' real contacts (touch, push, grasp) as labels; camera / lighting jitter per episode."""
    import mujoco

    from sim_bridge.experts import ViewJitter, supported
    from sim_bridge.scene import SceneConfig
    from sim_bridge.sim import FrankaSim, SimConfig
    from sim_bridge.tasks import TASKS
    from vivla_ros.learning.experts import ExpertFailure, run_expert

    by_template: dict[str, list[str]] = {}
    for t in TASKS.values():
        if t.split == "seen" and supported(t, embodiment):
            by_template.setdefault(t.template, []).append(t.name)
    templates = sorted(by_template)
    rgbs, labs, pts, seeds_out = [], [], [], []
    for seed in seeds:
        rng = np.random.default_rng([int(seed), EMBODIMENTS.index(embodiment), 29])
        names = by_template[templates[int(rng.integers(len(templates)))]]  # template first: pushes and picks
        task = names[int(rng.integers(len(names)))]  # are as common as touches
        sim = FrankaSim(task, int(seed), SimConfig(scene=SceneConfig(embodiment=embodiment)))

        def on_record(s, driver):
            fr = frame_truth(s, driver, size)
            rgbs.append(fr["rgb"])
            labs.append(fr["labels"])
            pts.append(fr["points"])
            seeds_out.append(int(seed))

        try:
            with ViewJitter(
                sim,
                camera=camera_jitter * float(rng.uniform()),
                lighting=lighting_jitter * float(rng.uniform()),
                seed=int(rng.integers(1 << 30)),
            ):
                mujoco.mj_forward(sim.model, sim.data)
                run_expert(
                    sim,
                    record_hz=record_hz,
                    image_size=16,
                    cameras=("agentview",),
                    on_record=on_record,
                    start_noise=0.1,
                    noise_seed=int(seed),
                )
        except ExpertFailure:
            pass
        finally:
            sim.close()
        if progress is not None:
            progress(1)
    n = len(rgbs)
    return Stills(
        np.asarray(rgbs, np.uint8).reshape(n, size, size, 3),
        np.asarray(labs, np.uint8).reshape(n, size, size),
        np.asarray(pts, np.float32).reshape(n, 4, MAX_POINTS, 2),
        np.full(n, EMBODIMENTS.index(embodiment), np.int8),
        np.asarray(seeds_out, np.int64),
        meta={"size": size, "camera_jitter": camera_jitter, "lighting_jitter": lighting_jitter},
    )
