"""Configs of policy v2 (validated dataclasses; named presets hold the recipes)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from models.tokenpolicy.features import (
    AGENT_FEATURES,
    AGENT_SLOT_FEATURES,
    DEMO_KEYFRAME_FEATURES,
    DEMO_TRACK_FEATURES,
    SCENE_FEATURES,
    VOCAB,
)


@dataclass
class TokenPolicyConfig:
    """Shapes and sizes of ``TokenViVLA``."""

    #: width of every token
    d_model: int = 64
    #: attention heads
    n_heads: int = 4
    #: encoder layers over the arm-free tokens (demo, scene, instruction, plan queries)
    n_plan_layers: int = 2
    #: decoder layers of the arm-side queries (agent slots, arm, stage, action), cross-attending to the above
    n_act_layers: int = 2
    #: feed-forward width
    d_ff: int = 128
    #: demo tracks / keyframes kept (DEMO_TRACK_FEATURES / DEMO_KEYFRAME_FEATURES each)
    max_tracks: int = 8
    max_keyframes: int = 16
    #: scene object slots (the agent memory's)
    max_slots: int = 8
    #: instruction words (the suite's longest instruction has 12)
    max_words: int = 12
    #: also give the plan encoder one token per demo keyframe (effector + event kinds); off: the track tokens only
    keyframe_tokens: bool = False
    #: task steps the plan head decodes (primitive, object, goal each)
    max_steps: int = 3
    #: primitive classes ("none", "touch", "push", "lift", "place")
    n_primitives: int = 5
    #: chunk points (at the action rate) and their channels (dx, dy, dz relative to the TCP, gripper width)
    chunk_size: int = 8
    action_dim: int = 4
    #: hidden width of the chunk MLP
    d_action: int = 256
    #: chunk positions are regressed in these units (m per unit)
    position_scale: float = 0.05
    #: also give the chunk head the push frame of the pointed-at object and goal: the unit vector from the object
    #: to the goal (xy), their distance, and the TCP's offset from the object along and across that line
    #: (checkpoints from before this field have none: ``from_dict`` reads a missing field as False)
    push_frame: bool = True
    #: ViVLA's latent-action queries, decoded in the same pass: the demo's latent-action sequence (one query per
    #: demo window, on the arm-free side) and the agent's next latent action (one query on the arm side), as codes
    #: of the flow LAT (``vivla_ros.learning.token_lat``); off in checkpoints from before this field
    latent_actions: bool = False
    #: the LAT's codebook size K and the demo windows decoded (``token_data.LAT_DEMO_WINDOWS``)
    latent_codebook: int = 16
    demo_latent_windows: int = 12

    def __post_init__(self) -> None:
        for f in (
            "latent_codebook",
            "demo_latent_windows",
            "d_model",
            "n_heads",
            "n_plan_layers",
            "n_act_layers",
            "d_ff",
            "max_tracks",
            "max_keyframes",
            "max_slots",
            "max_words",
            "max_steps",
            "chunk_size",
            "action_dim",
            "d_action",
        ):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"TokenPolicyConfig.{f} must be an int >= 1, got {v!r}")
        if self.d_model % self.n_heads:
            raise ValueError(
                f"TokenPolicyConfig.d_model ({self.d_model!r}) must be divisible by n_heads ({self.n_heads!r})"
            )
        if self.n_primitives != 5:
            raise ValueError(
                f"TokenPolicyConfig.n_primitives must be 5 (none/touch/push/lift/place), got {self.n_primitives!r}"
            )
        if self.action_dim != 4:
            raise ValueError(f"TokenPolicyConfig.action_dim must be 4 (dx, dy, dz, gripper), got {self.action_dim!r}")
        if not self.position_scale > 0:
            raise ValueError(f"TokenPolicyConfig.position_scale must be > 0, got {self.position_scale!r}")

    # the feature widths the data carries (not free parameters)
    n_track_features = len(DEMO_TRACK_FEATURES)
    n_keyframe_features = len(DEMO_KEYFRAME_FEATURES)
    n_scene_features = len(SCENE_FEATURES)
    n_slot_features = len(AGENT_SLOT_FEATURES)
    n_agent_features = len(AGENT_FEATURES)
    vocab_size = len(VOCAB)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TokenPolicyConfig":
        names = {f.name for f in fields(cls)}
        bad = sorted(set(d) - names)
        if bad:
            raise ValueError(f"TokenPolicyConfig: unknown fields {bad}")
        return cls(**{"push_frame": False, **d})


@dataclass
class TokenTrainConfig:
    """How ``train_token_policy`` trains (one preset per named recipe in ``TRAIN_PRESETS``)."""

    #: optimiser steps (the budget: steps, not wall time, so a rerun is deterministic)
    steps: int = 6000
    #: agent samples per batch (each with its episode's demo)
    batch_size: int = 128
    #: extra (demo, scene) pairs per batch for the plan head only
    plan_batch_size: int = 64
    #: AdamW learning rate (cosine decay after a linear warm-up) and weight decay
    lr: float = 2e-3
    warmup_steps: int = 200
    weight_decay: float = 1e-4
    #: probability that a sample's instruction is dropped (the primary eval cell has none)
    p_drop_instruction: float = 0.6
    #: probability that a sample's demo is dropped (the instruction then stays: the no_demo cell)
    p_drop_demo: float = 0.15
    #: probability that a sample's demo and scene are recoloured by a palette permutation that keeps its task a
    #: seen combination (never an unseen one)
    p_recolour: float = 0.8
    #: probability that the action side sees the true plan and stage instead of the predicted (detached) ones
    p_teacher: float = 0.5
    #: loss weights (``w_latent``: the latent-action cross-entropies, demo and agent, of a model with
    #: ``latent_actions``; at 0.5 they outweighed the chunk loss about 10x and the recipe placed 208/300 in closed
    #: loop, at 0.05 240/300: docs/policy_v2.md, "Latent actions in policy v2" and "Round 6")
    w_plan: float = 1.0
    w_stage: float = 1.0
    w_chunk: float = 1.0
    w_latent: float = 0.05
    #: train the plan side (``TokenViVLA.PLAN_SIDE``); False freezes it: a round that teaches the arm side from new
    #: (DAgger) states and keeps the plan it started from (``--init``), which a few hundred demos would over-fit
    train_plan: bool = True
    #: fraction of the episodes held out for validation (offline only; closed-loop eval decides)
    val_fraction: float = 0.05
    #: random seed (data order, dropout of inputs, initialisation)
    seed: int = 0
    #: torch CPU threads
    threads: int = 2

    def __post_init__(self) -> None:
        for f in ("steps", "batch_size", "plan_batch_size", "threads"):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"TokenTrainConfig.{f} must be an int >= 1, got {v!r}")
        for f in ("p_drop_instruction", "p_drop_demo", "p_recolour", "p_teacher", "val_fraction"):
            v = getattr(self, f)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"TokenTrainConfig.{f} must lie in [0, 1], got {v!r}")
        if not self.lr > 0:
            raise ValueError(f"TokenTrainConfig.lr must be > 0, got {self.lr!r}")
        for f in ("w_plan", "w_stage", "w_chunk", "w_latent", "weight_decay"):
            if getattr(self, f) < 0:
                raise ValueError(f"TokenTrainConfig.{f} must be >= 0, got {getattr(self, f)!r}")


#: named recipes: "shipped" (the checkpoint in models/checkpoints/token_policy: 4000 x 128, about 12-15 min on the
#: 2 cores), "warmup" (the policy whose own states the DAgger round relabels), "finetune" (a round started from a
#: checkpoint, ``vivla train token-policy --init``: fewer steps, a lower peak rate; "finetune_arm": the same with the
#: plan side frozen), "smoke" (a minute, for tests)
TRAIN_PRESETS: dict[str, TokenTrainConfig] = {
    "shipped": TokenTrainConfig(steps=4000, batch_size=128, plan_batch_size=64),
    "finetune": TokenTrainConfig(steps=1500, batch_size=128, plan_batch_size=64, lr=5e-4, warmup_steps=50),
    "finetune_arm": TokenTrainConfig(
        steps=1500, batch_size=128, plan_batch_size=64, lr=5e-4, warmup_steps=50, train_plan=False
    ),
    "warmup": TokenTrainConfig(steps=1500, batch_size=64, plan_batch_size=64),
    "smoke": TokenTrainConfig(steps=40, batch_size=16, plan_batch_size=16, warmup_steps=5),
}
#: the data recipes' other names (``token_cli.DATA_PRESETS``) train as the ones they stand for: "round5" (the recipe
#: without latent actions) as "shipped", "latent" (session 19's name of the shipped recipe) as "shipped"
TRAIN_PRESETS["round5"] = TRAIN_PRESETS["latent"] = TRAIN_PRESETS["shipped"]
TRAIN_PRESETS["smoke_round5"] = TRAIN_PRESETS["smoke_latent"] = TRAIN_PRESETS["smoke"]
