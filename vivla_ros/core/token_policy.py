"""Policy v2 at run time (ROS-free): perception -> the agent's own flow -> TokenViVLA -> end-effector chunk -> IK.

``TokenPolicy.predict_chunk(demo, observation, instruction)`` speaks the interface of the rollout loop and the
policy node. ``demo``: a ``SemanticFlow`` (the ingest node's), a demo video uint8 [T, H, W, 3] at 10 fps (its flow
is built here and cached by ``demo_key``) or None. ``observation``: "agentview" RGB, "depth" (m), "camera"
(``PinholeCamera``: CameraInfo + the camera pose), "joint_positions" [9], "time" (s).

Per call: the learned segmenter's tokens of the agentview frame update the ``AgentMemory`` (its first frame fixes
the scene's object slots), the network decodes plan, stage and an end-effector chunk in one pass (the chunk reads
the geometry of the slots the plan's argmax pointers name: ``pointers="hard"``), the targets are
clamped into the controller's workspace box with a margin, and the controller's own ``PandaKinematics`` IK (seeded
from the measured joints, fingers down) turns them into the joint chunk [k, 8] the controller takes. What the robot
does comes from the network; perception and IK only measure and convert.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vivla_ros import constants as C
from vivla_ros.core.chunking import ChunkingConfig
from vivla_ros.core.safety import SafetyConfig

NDOF = len(C.ARM_JOINTS)
PRIMITIVE_WORDS = ("-", "touch", "push", "lift", "place")
#: how the action side reads the plan's object / goal pointers (``TokenPolicy(pointers=...)``)
POINTER_DECODING = ("hard", "soft")
#: m kept inside the controller's workspace box (and above its table floor) by the clamp before IK
CLAMP_MARGIN = 0.008


@dataclass
class PlanStep:
    primitive: str
    object_slot: int
    goal_slot: int
    confidence: float
    text: str


@dataclass
class TokenPrediction:
    #: [k, 8] joint targets + finger position at (i + 1) / action_rate_hz after the observation
    chunk: np.ndarray
    #: [k, 4] TCP targets (x, y, z in panda_link0, m) + gripper width (m), after the clamp
    ee_chunk: np.ndarray
    latency_ms: float = 0.0
    plan: list = field(default_factory=list)
    #: the step being done (0..), len(plan) = done
    stage: int = 0
    stage_confidence: float = 0.0
    #: targets the clamp moved (m, the largest correction)
    clamped_m: float = 0.0
    ik_failures: int = 0
    #: a model with latent actions: the agent's next latent action [1] and the demo's latent-action sequence
    #: [W] (None without a demo), codes of the flow LAT the model was trained on; None otherwise
    agent_latents: np.ndarray | None = None
    demo_latents: np.ndarray | None = None

    @property
    def plan_text(self) -> str:
        return " -> ".join(s.text for s in self.plan) or "(nothing)"


@functools.lru_cache(maxsize=1)
def _palette_lab() -> tuple[tuple[str, np.ndarray], ...]:
    """The palette's colours in the perception's L*a*b* (L 0..100, a and b centred), computed once."""
    import cv2

    from sim_bridge.tasks import COLOURS

    out = []
    for cname, rgba in COLOURS.items():
        px = (np.array(rgba[:3]) * 255).astype(np.uint8)[None, None]
        ref = cv2.cvtColor(px, cv2.COLOR_RGB2LAB)[0, 0].astype(float)
        out.append((cname, np.array([ref[0] * 100 / 255, ref[1] - 128, ref[2] - 128])))
    return tuple(out)


def colour_word(lab) -> str:
    """The nearest palette colour name of an L*a*b* colour (for the operator's plan text only)."""
    lab = np.asarray(lab, float)
    return min(_palette_lab(), key=lambda c: float(np.linalg.norm(c[1] - lab)))[0]


class TokenPolicy:
    """The shipped token policy with its segmenter and the controller's kinematics."""

    image_size = 128
    needs_depth = True
    #: the wrist camera is not an input (rollouts need not render it)
    needs_wrist = False

    def __init__(
        self,
        checkpoint: str | Path = C.DEFAULT_POLICY_CHECKPOINT,
        segmenter: str | Path | None = None,
        chunking: ChunkingConfig | None = None,
        safety: SafetyConfig | None = None,
        threads: int = 1,
        pointers: str = "hard",
    ):
        """``pointers``: how the action side reads the plan's pointers (POINTER_DECODING): "hard", each step's
        argmax object / goal slot, as in training under teacher forcing (the default); "soft", the softmax
        mixture of the slots (the decoding before session 28)."""
        import torch

        from models.perception.tokens import DEFAULT_SEGMENTER, Perception
        from models.tokenpolicy.io import load_token_policy
        from vivla_ros.core.kinematics import PandaKinematics

        if pointers not in POINTER_DECODING:
            raise ValueError(f"pointers={pointers!r} is not one of {list(POINTER_DECODING)}")
        self.pointers = pointers
        torch.set_num_threads(max(1, threads))
        self.model, self.meta = load_token_policy(checkpoint)
        self.config = self.model.config
        if segmenter is None and self.meta.get("segmenter"):  # the segmenter the policy was trained with
            cand = Path(self.meta["segmenter"])
            cand = cand if cand.is_absolute() else Path(checkpoint) / cand
            segmenter = cand if (cand / "config.json").is_file() else None
        self.perception = Perception.load(segmenter or DEFAULT_SEGMENTER)
        from dataclasses import asdict

        from models.perception.config import FlowConfig
        from models.tokenpolicy.io import flow_settings_drift

        #: the flow settings that differ from those of the policy's training flows (empty: none, or not recorded);
        #: the caller reports them (the node's log, eval's stderr and JSON)
        self.flow_drift = flow_settings_drift(self.meta, asdict(FlowConfig()))
        self.chunking = chunking or ChunkingConfig()
        self.safety = safety or SafetyConfig()
        self.kin = PandaKinematics()
        self.rot = self.kin.fk(np.asarray(C.Q_HOME)).rotation.copy()
        self._flows: dict[str, object] = {}
        import threading

        self._lock = threading.RLock()  # the node calls observe / reset from callbacks, predict from its thread
        self.reset_episode()

    # ------------------------------------------------------------------ episode
    def reset_episode(self) -> None:
        from models.tokenpolicy.features import AgentMemory, MemoryConfig

        with self._lock:
            self.memory = AgentMemory(MemoryConfig(max_slots=self.config.max_slots))
            self.last: TokenPrediction | None = None
            self.last_tokens = None
            # the arm-free plan encoding depends only on (demo, first-frame scene, instruction): one per episode
            # (keyed by the episode's AgentMemory, whose first frame fixes the scene)
            self._plan_cache: tuple | None = None
            self._demo_cache: tuple | None = None

    def observe(self, joint_positions, t: float) -> None:
        """Joint states between inferences: the TCP history and contacts of the agent's own flow."""
        q = np.asarray(joint_positions, float)
        with self._lock:
            if self.memory.started:
                self.memory.observe_tcp(self.kin.position(q[:NDOF]), 2 * float(q[NDOF]), t)

    def has_demo_flow(self, demo_key: str) -> bool:
        """Whether the flow of the video cached as ``demo_key`` was built already (``demo_flow``)."""
        return demo_key in self._flows

    def demo_flow(self, demo, demo_key: str | None = None):
        """A SemanticFlow from a flow, a video (cached by key) or None."""
        from models.perception.flow import SemanticFlow, build_flow

        if demo is None or isinstance(demo, SemanticFlow):
            return demo
        if demo_key is not None and demo_key in self._flows:
            return self._flows[demo_key]
        flow = build_flow(self.perception, np.asarray(demo), 10.0)
        if demo_key is not None:
            if len(self._flows) > 64:
                self._flows.pop(next(iter(self._flows)))
            self._flows[demo_key] = flow
        return flow

    def warm_up(self) -> float:
        """One call on a blank frame (no demo), then a fresh episode: torch's first call here costs ~0.5 s (its
        allocations and kernels), which would otherwise make the first real chunk stale. Returns its ms."""
        t0 = time.perf_counter()
        blank = {
            "agentview": np.zeros((self.image_size, self.image_size, 3), np.uint8),
            "depth": None,
            "camera": None,
            "joint_positions": np.array(list(C.Q_HOME) + [0.5 * C.GRIPPER_WIDTH_MAX]),
            "time": 0.0,
        }
        self.predict_chunk(None, blank, None)
        self.reset_episode()
        return (time.perf_counter() - t0) * 1e3

    # ------------------------------------------------------------------ inference
    def _inputs(self, flow, instruction: str | None):
        import torch

        from models.tokenpolicy.features import demo_tokens, instruction_ids
        from models.tokenpolicy.model import TokenInputs

        c = self.config
        cached = self._demo_cache
        if flow is not None and cached is not None and cached[0] is flow:
            d = cached[1]
        elif flow is not None:
            d = demo_tokens(flow, c.max_tracks, c.max_keyframes)
            self._demo_cache = (flow, d)  # the flow object is held, so its identity stays its own
        else:
            from models.tokenpolicy.features import DEMO_KEYFRAME_FEATURES, DEMO_TRACK_FEATURES

            d = {
                "tracks": np.zeros((c.max_tracks, len(DEMO_TRACK_FEATURES)), np.float32),
                "track_mask": np.zeros(c.max_tracks, bool),
                "keyframes": np.zeros((c.max_keyframes, len(DEMO_KEYFRAME_FEATURES)), np.float32),
                "keyframe_mask": np.zeros(c.max_keyframes, bool),
            }
        a = self.memory.arrays()
        t = lambda v, dt=torch.float32: torch.as_tensor(np.asarray(v)[None], dtype=dt)  # noqa: E731
        return TokenInputs(
            t(d["tracks"]),
            t(d["track_mask"], torch.bool),
            t(d["keyframes"]),
            t(d["keyframe_mask"], torch.bool),
            t(a["scene"]),
            t(a["scene_mask"], torch.bool),
            t(instruction_ids(instruction), torch.long),
            t(a["slots"]),
            t(a["agent"]),
        ), a

    def predict_chunk(
        self, demo, observation: dict, instruction: str | None = None, demo_key: str | None = None
    ) -> TokenPrediction:
        import torch

        from models.tokenpolicy.model import hard_roles

        t0 = time.perf_counter()
        q = np.asarray(observation["joint_positions"], float)
        tcp, grip, now = self.kin.position(q[:NDOF]), 2 * float(q[NDOF]), float(observation.get("time", 0.0))
        tokens = self.perception.tokens(
            observation["agentview"], observation.get("depth"), observation.get("camera"), keep_masks=False
        )
        self.last_tokens = tokens  # what this call saw (the node publishes them as /vivla/objects)
        flow = self.demo_flow(demo, demo_key)
        with self._lock:
            if not self.memory.started:
                self.memory.start(tokens, tcp, grip, now)
            else:
                self.memory.update(tokens)
                self.memory.observe_tcp(tcp, grip, now)
            x, arrays = self._inputs(flow, instruction)
            memory = self.memory  # the episode these inputs belong to (reset_episode may run from a callback)
        with torch.inference_mode():  # (no autograd bookkeeping at all: ~0.5 ms of a ~4 ms decode here)
            key = self._plan_cache
            if key is not None and key[0] is flow and key[1] == instruction and key[2] is memory:
                plan = key[3]
            else:  # the plan queries never see the arm: the same all episode for the same demo and instruction
                plan = self.model.encode_plan(x)
                with self._lock:
                    if self.memory is memory:  # not an episode that was reset meanwhile
                        self._plan_cache = (flow, instruction, memory, plan)
            act = self.model.decode_action(x, plan, hard_roles(plan) if self.pointers == "hard" else None)
            out = {**{k: plan[k] for k in ("prim", "obj", "goal", "demo_latents") if k in plan}, **act}
        c = self.config
        raw = out["chunk"][0].numpy().astype(float)  # [T, 4]
        k = min(self.chunking.chunk_size, len(raw))
        ee = np.zeros((k, 4))
        ee[:, :3] = tcp[None] + raw[:k, :3] * c.position_scale
        ee[:, 3] = np.clip(raw[:k, 3] * 0.08, 0.0, C.GRIPPER_WIDTH_MAX)
        lo = np.array([self.safety.workspace_min[0], self.safety.workspace_min[1], self.safety.z_floor]) + CLAMP_MARGIN
        hi = np.asarray(self.safety.workspace_max, float) - CLAMP_MARGIN
        clamped = np.clip(ee[:, :3], lo, hi)
        moved = float(np.abs(clamped - ee[:, :3]).max()) if k else 0.0
        ee[:, :3] = clamped
        rows, fails = self._ik(ee, q)
        plan, stage, sconf = self._decode(out)
        pred = TokenPrediction(rows, ee, (time.perf_counter() - t0) * 1e3, plan, stage, sconf, moved, fails)
        if "agent_latent" in out:
            pred.agent_latents = out["agent_latent"][0].argmax(-1, keepdim=True).numpy().astype(np.int64)
            if flow is not None:
                pred.demo_latents = out["demo_latents"][0].argmax(-1).numpy().astype(np.int64)
        self.last = pred
        return pred

    def _ik(self, ee: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, int]:
        import pinocchio as pin

        rows = np.zeros((len(ee), NDOF + 1))
        seed = np.asarray(q[:NDOF], float).copy()
        fails = 0
        for i, p in enumerate(ee):
            res = self.kin.ik(pin.SE3(self.rot, p[:3]), q_seed=seed)
            fails += not getattr(res, "success", True)
            seed = res.q
            rows[i, :NDOF] = res.q
            rows[i, NDOF] = 0.5 * p[3]
        return rows, fails

    def _decode(self, out: dict) -> tuple[list[PlanStep], int, float]:
        import torch.nn.functional as F

        prim = F.softmax(out["prim"][0], -1).numpy()  # [P, 5]
        obj = F.softmax(out["obj"][0], -1).numpy()  # [P, S]
        goal = F.softmax(out["goal"][0], -1).numpy()
        stage = F.softmax(out["stage"][0], -1).numpy()
        mem = self.memory
        steps = []
        for s in range(len(prim)):
            p = int(prim[s].argmax())
            if p == 0:
                break
            o, g = int(obj[s].argmax()), int(goal[s].argmax())
            conf = float(prim[s, p] * obj[s, o] * (goal[s, g] if p in (2, 4) else 1.0))

            def name(j):
                if j >= mem.n:
                    return "?"
                kind = "object" if mem.solid[j] else "target"
                return f"{colour_word(mem.lab[j])} {kind}"

            text = f"{PRIMITIVE_WORDS[p]} {name(o)}" + (
                f" to {name(g)}" if p == 2 else f" on {name(g)}" if p == 4 else ""
            )
            steps.append(
                PlanStep(PRIMITIVE_WORDS[p], o, g if p in (2, 4) else -1, round(conf, 3), f"{text} ({conf:.2f})")
            )
        st = int(stage.argmax())
        return steps, min(st, len(steps)), float(stage.max())
