"""The task suite: tabletop objects, instructions, success predicates and seeded layouts.

Data-driven on purpose so that data generation and evaluation can extend it without touching the sim:

* :class:`ObjectSpec` describes one object (shape, size, colour role). ``kind="target"`` objects are flat,
  visual-only markers on the table (no collision), e.g. the green target of a push task.
* A success predicate is a *sequence* of :class:`Condition` s (``TaskSpec.steps``); a stateful
  :class:`SuccessTracker` advances through them in order (``touch red`` then ``touch blue``), and the task
  is solved once the last one holds. Conditions are small frozen dataclasses built from three primitives
  (touch, push-to, place-on) plus ``Lifted``; each evaluates against a :class:`WorldView`, a read-only
  protocol that :class:`sim_bridge.sim.FrankaSim` implements (object positions, TCP position, gripper width,
  contacts), so this module imports no MuJoCo.
* :func:`sample_layout` draws object positions on the table, in the Panda's reach, from a seed; colours of
  the *distractors* are drawn from the remaining palette by the same seed (the objects a task names keep
  their colour, so the instruction stays true).
* ``TaskSpec.split`` is ``"seen"`` (train) or ``"unseen"`` (held out for one-shot evaluation).

Add a task: append a :class:`TaskSpec` to ``_TASKS`` below (name unique, objects named ``<colour>_<shape>``
or any unique name, conditions referring to object names). Pure Python + numpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

#: colour name -> rgba (the palette that layouts draw distractor colours from)
COLOURS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.12, 0.10, 1.0),
    "green": (0.12, 0.70, 0.20, 1.0),
    "blue": (0.12, 0.25, 0.85, 1.0),
    "yellow": (0.92, 0.82, 0.10, 1.0),
    "purple": (0.55, 0.20, 0.70, 1.0),
    "orange": (0.95, 0.50, 0.08, 1.0),
}

SHAPES = ("box", "cylinder")
KINDS = ("object", "target")

#: the table region (in panda_link0, metres) where objects are placed: in the Panda's comfortable reach
PLACE_X = (0.38, 0.62)
PLACE_Y = (-0.25, 0.25)
#: minimal centre distance between two placed objects/targets
MIN_SEPARATION = 0.11


@dataclass(frozen=True)
class ObjectSpec:
    """One object in a task scene."""

    #: unique name in the scene, also the MuJoCo body name and the segmentation label (e.g. "red_cube")
    name: str
    #: "box" or "cylinder"
    shape: str
    #: box: half extents (x, y, z); cylinder: (radius, half height), metres
    size: tuple[float, ...]
    #: colour name from COLOURS; None = a distractor whose colour the layout draws by seed
    colour: str | None
    #: "object" (free body, collides) or "target" (flat visual marker on the table, no collision)
    kind: str = "object"
    #: mass in kg (objects only)
    mass: float = 0.05

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ValueError(f"ObjectSpec.name must be a non-empty identifier, got {self.name!r}")
        if self.shape not in SHAPES:
            raise ValueError(f"ObjectSpec.shape must be one of {SHAPES}, got {self.shape!r}")
        if self.kind not in KINDS:
            raise ValueError(f"ObjectSpec.kind must be one of {KINDS}, got {self.kind!r}")
        want = 3 if self.shape == "box" else 2
        if len(self.size) != want or any(s <= 0 for s in self.size):
            raise ValueError(f"ObjectSpec.size for a {self.shape} needs {want} positive numbers, got {self.size!r}")
        if self.colour is not None and self.colour not in COLOURS:
            raise ValueError(f"ObjectSpec.colour must be one of {sorted(COLOURS)} or None, got {self.colour!r}")
        if self.mass <= 0:
            raise ValueError(f"ObjectSpec.mass must be > 0, got {self.mass!r}")

    @property
    def rgba(self) -> tuple[float, float, float, float] | None:
        """The colour's rgba (None for a distractor: the layout picks its colour, see PlacedObject.rgba)."""
        return COLOURS[self.colour] if self.colour is not None else None

    @property
    def half_height(self) -> float:
        return self.size[2] if self.shape == "box" else self.size[1]

    @property
    def footprint_radius(self) -> float:
        """Radius of a circle that covers the object's footprint on the table."""
        return float(np.hypot(self.size[0], self.size[1])) if self.shape == "box" else self.size[0]


def cube(colour: str, half: float = 0.02, name: str | None = None) -> ObjectSpec:
    return ObjectSpec(name or f"{colour}_cube", "box", (half, half, half), colour)


def cylinder(colour: str, radius: float = 0.02, half_height: float = 0.03, name: str | None = None) -> ObjectSpec:
    return ObjectSpec(name or f"{colour}_cylinder", "cylinder", (radius, half_height), colour)


def target(colour: str, radius: float = 0.05, name: str | None = None) -> ObjectSpec:
    return ObjectSpec(name or f"{colour}_target", "cylinder", (radius, 0.001), colour, kind="target")


def distractor(i: int, shape: str = "box") -> ObjectSpec:
    size = (0.018, 0.018, 0.018) if shape == "box" else (0.018, 0.025)
    return ObjectSpec(f"distractor{i}", shape, size, None)


# ------------------------------------------------------------------------------------------ world view
class WorldView(Protocol):
    """What conditions may read from the sim (positions in panda_link0 / world frame, metres)."""

    def object_position(self, name: str) -> np.ndarray: ...  # (3,)

    def tcp_position(self) -> np.ndarray: ...  # (3,) the grasp point between the fingers

    def gripper_width(self) -> float: ...  # finger opening, m (0..0.08)

    def robot_touches(self, name: str) -> bool: ...  # any robot geom in contact with the object

    def in_contact(self, a: str, b: str) -> bool: ...  # objects a and b touch

    def object_spec(self, name: str) -> ObjectSpec: ...


# ------------------------------------------------------------------------------------------ conditions
@dataclass(frozen=True)
class Condition:
    """Base class: ``holds(world)`` tells whether the condition is true in the current sim state."""

    def holds(self, world: WorldView) -> bool:  # pragma: no cover - abstract
        raise NotImplementedError

    def objects(self) -> tuple[str, ...]:
        return ()


@dataclass(frozen=True)
class Touch(Condition):
    """The robot (any of its geoms) touches the object."""

    #: object name
    obj: str

    def holds(self, world: WorldView) -> bool:
        return world.robot_touches(self.obj)

    def objects(self) -> tuple[str, ...]:
        return (self.obj,)


@dataclass(frozen=True)
class PushedTo(Condition):
    """The object's centre lies within ``radius`` (xy) of the goal object/target, resting on the table."""

    #: object pushed
    obj: str
    #: target (or object) it must reach
    goal: str
    #: xy distance that counts as arrived, m
    radius: float = 0.04

    def holds(self, world: WorldView) -> bool:
        p, g = world.object_position(self.obj), world.object_position(self.goal)
        resting = abs(p[2] - world.object_spec(self.obj).half_height) < 0.01
        return bool(np.hypot(*(p[:2] - g[:2])) < self.radius and resting)

    def objects(self) -> tuple[str, ...]:
        return (self.obj, self.goal)


@dataclass(frozen=True)
class Lifted(Condition):
    """The object's bottom is at least ``height`` above the table."""

    obj: str
    #: metres above the table
    height: float = 0.05

    def holds(self, world: WorldView) -> bool:
        p = world.object_position(self.obj)
        return bool(p[2] - world.object_spec(self.obj).half_height > self.height)

    def objects(self) -> tuple[str, ...]:
        return (self.obj,)


@dataclass(frozen=True)
class PlacedOn(Condition):
    """The object rests on the support (in contact, above it, xy-centred within tolerance), and the robot
    no longer touches it (it was released)."""

    obj: str
    support: str
    #: xy tolerance of the centres, m
    xy_tol: float = 0.035

    def holds(self, world: WorldView) -> bool:
        p, s = world.object_position(self.obj), world.object_position(self.support)
        above = p[2] > s[2] + 0.5 * world.object_spec(self.support).half_height
        centred = np.hypot(*(p[:2] - s[:2])) < self.xy_tol
        on = world.in_contact(self.obj, self.support) or world.object_spec(self.support).kind == "target"
        return bool(above and centred and on and not world.robot_touches(self.obj))

    def objects(self) -> tuple[str, ...]:
        return (self.obj, self.support)


# ------------------------------------------------------------------------------------------ tasks
@dataclass(frozen=True)
class TaskSpec:
    """One task of the suite."""

    #: unique task name (the ``task`` parameter of the sim node)
    name: str
    #: the language instruction given to the policy
    instruction: str
    #: objects and targets in the scene (the ones the steps name, plus distractors)
    objects: tuple[ObjectSpec, ...]
    #: success = these conditions become true in this order (a stateful tracker follows them)
    steps: tuple[Condition, ...]
    #: "seen" (training) or "unseen" (held out for one-shot evaluation)
    split: str = "seen"
    #: the primitive family: "touch", "push", "pick_place", "lift"
    family: str = "touch"
    #: episode length budget in seconds (evaluation stops after it)
    max_duration_s: float = 20.0

    def __post_init__(self) -> None:
        if self.split not in ("seen", "unseen"):
            raise ValueError(f"TaskSpec.split must be 'seen' or 'unseen', got {self.split!r}")
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError(f"TaskSpec {self.name!r}: duplicate object names in {names!r}")
        if not self.steps:
            raise ValueError(f"TaskSpec {self.name!r}: needs at least one step")
        for step in self.steps:
            for o in step.objects():
                if o not in names:
                    raise ValueError(f"TaskSpec {self.name!r}: step {step!r} names unknown object {o!r}")
        if self.max_duration_s <= 0:
            raise ValueError(f"TaskSpec.max_duration_s must be > 0, got {self.max_duration_s!r}")

    def object(self, name: str) -> ObjectSpec:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"task {self.name!r} has no object {name!r}")


_TASKS: tuple[TaskSpec, ...] = (
    TaskSpec("touch_red", "touch the red cube", (cube("red"), cube("blue"), distractor(0)),
             (Touch("red_cube"),), family="touch"),
    TaskSpec("touch_blue", "touch the blue cube", (cube("blue"), cube("green"), distractor(0)),
             (Touch("blue_cube"),), family="touch"),
    TaskSpec("touch_red_then_blue", "touch the red cube, then the blue cube", (cube("red"), cube("blue"), distractor(0)),
             (Touch("red_cube"), Touch("blue_cube")), family="touch"),
    TaskSpec("touch_green", "touch the green cube", (cube("green"), cube("yellow"), distractor(0)),
             (Touch("green_cube"),), family="touch"),
    TaskSpec("touch_blue_then_red", "touch the blue cube, then the red cube", (cube("blue"), cube("red"), distractor(0)),
             (Touch("blue_cube"), Touch("red_cube")), family="touch"),
    TaskSpec("touch_green_then_blue", "touch the green cube, then the blue cube",
             (cube("green"), cube("blue"), distractor(0)), (Touch("green_cube"), Touch("blue_cube")), family="touch"),
    TaskSpec("touch_yellow_cylinder", "touch the yellow cylinder", (cylinder("yellow"), cube("red"), distractor(0)),
             (Touch("yellow_cylinder"),), family="touch"),
    TaskSpec("push_red_to_green", "push the red cube to the green target", (cube("red"), target("green"), distractor(0)),
             (PushedTo("red_cube", "green_target"),), family="push"),
    TaskSpec("push_blue_to_yellow", "push the blue cube to the yellow target", (cube("blue"), target("yellow"), distractor(0)),
             (PushedTo("blue_cube", "yellow_target"),), family="push"),
    TaskSpec("lift_red", "pick up the red cube", (cube("red"), cube("green"), distractor(0)),
             (Lifted("red_cube"),), family="lift"),
    TaskSpec("pick_red_place_on_blue", "pick up the red cube and place it on the blue cube",
             (cube("red"), cube("blue", half=0.025), distractor(0)),
             (Lifted("red_cube", 0.02), PlacedOn("red_cube", "blue_cube")), family="pick_place", max_duration_s=30.0),
    TaskSpec("pick_green_place_on_target", "put the green cube on the orange target",
             (cube("green"), target("orange"), distractor(0)),
             (Lifted("green_cube", 0.02), PlacedOn("green_cube", "orange_target")), family="pick_place", max_duration_s=30.0),
    # ------------------------------------------------------------------ held out (one-shot evaluation)
    TaskSpec("touch_green_then_red", "touch the green cube, then the red cube", (cube("green"), cube("red"), distractor(0)),
             (Touch("green_cube"), Touch("red_cube")), split="unseen", family="touch"),
    TaskSpec("push_purple_cylinder_to_blue", "push the purple cylinder to the blue target",
             (cylinder("purple", half_height=0.025), target("blue"), distractor(0)),
             (PushedTo("purple_cylinder", "blue_target"),), split="unseen", family="push"),
    TaskSpec("pick_yellow_place_on_green", "pick up the yellow cube and place it on the green cube",
             (cube("yellow"), cube("green", half=0.025), distractor(0)),
             (Lifted("yellow_cube", 0.02), PlacedOn("yellow_cube", "green_cube")), split="unseen",
             family="pick_place", max_duration_s=30.0),
)

TASKS: dict[str, TaskSpec] = {t.name: t for t in _TASKS}
if len(TASKS) != len(_TASKS):  # pragma: no cover - guards edits of the table above
    raise RuntimeError("duplicate task names in sim_bridge.tasks._TASKS")
DEFAULT_TASK = "touch_red"


def get_task(name: str) -> TaskSpec:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known: {sorted(TASKS)}") from None


def task_names(split: str | None = None) -> list[str]:
    """Task names, optionally only one split ("seen"/"unseen")."""
    return [t.name for t in _TASKS if split is None or t.split == split]


# ------------------------------------------------------------------------------------------ layouts
@dataclass(frozen=True)
class PlacedObject:
    """An object of a layout: its spec with the colour resolved and its pose on the table."""

    spec: ObjectSpec
    #: resolved colour name
    colour: str
    #: centre position (x, y, z) in panda_link0, z = resting height
    position: tuple[float, float, float]
    #: rotation about z, radians
    yaw: float

    @property
    def rgba(self) -> tuple[float, float, float, float]:
        return COLOURS[self.colour]


@dataclass(frozen=True)
class Layout:
    """A task's objects placed for one seed."""

    task: str
    seed: int
    objects: tuple[PlacedObject, ...] = field(default_factory=tuple)

    def get(self, name: str) -> PlacedObject:
        for o in self.objects:
            if o.spec.name == name:
                return o
        raise KeyError(f"layout of {self.task!r} has no object {name!r}")


def sample_layout(task: TaskSpec | str, seed: int, max_tries: int = 2000) -> Layout:
    """Place the task's objects on the table for ``seed`` (deterministic: same seed, same layout)."""
    spec = get_task(task) if isinstance(task, str) else task
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, _stable_hash(spec.name)]))
    used = {o.colour for o in spec.objects if o.colour is not None}
    free_colours = [c for c in COLOURS if c not in used]
    rng.shuffle(free_colours)
    placed: list[PlacedObject] = []
    centres: list[tuple[np.ndarray, float]] = []
    for obj in spec.objects:
        colour = obj.colour
        if colour is None:
            if not free_colours:
                raise ValueError(f"task {spec.name!r}: not enough colours for its distractors")
            colour = free_colours.pop()
        r = obj.footprint_radius
        for _ in range(max_tries):
            xy = np.array([rng.uniform(*PLACE_X), rng.uniform(*PLACE_Y)])
            if all(np.linalg.norm(xy - c) >= max(MIN_SEPARATION, r + rc + 0.03) for c, rc in centres):
                break
        else:
            raise RuntimeError(f"task {spec.name!r} seed {seed}: could not place {obj.name!r} after {max_tries} tries")
        centres.append((xy, r))
        z = obj.half_height if obj.kind == "object" else obj.half_height + 0.0005
        yaw = float(rng.uniform(-np.pi, np.pi)) if obj.kind == "object" else 0.0
        placed.append(PlacedObject(obj, colour, (float(xy[0]), float(xy[1]), float(z)), yaw))
    return Layout(spec.name, int(seed), tuple(placed))


def _stable_hash(text: str) -> int:
    h = 2166136261
    for ch in text.encode():
        h = ((h ^ ch) * 16777619) & 0xFFFFFFFF
    return h


# ------------------------------------------------------------------------------------------ tracker
class SuccessTracker:
    """Follows ``TaskSpec.steps`` in order; ``update(world)`` once per check, ``success`` once all held."""

    def __init__(self, task: TaskSpec):
        self.task = task
        self.reset()

    def reset(self) -> None:
        #: index of the next step to satisfy
        self.stage = 0

    @property
    def success(self) -> bool:
        return self.stage >= len(self.task.steps)

    def update(self, world: WorldView) -> bool:
        """Advance through every step that holds now (at most one per call, so sequences need order)."""
        if not self.success and self.task.steps[self.stage].holds(world):
            self.stage += 1
        return self.success

    def progress(self) -> float:
        """Fraction of the steps done, 0..1."""
        return self.stage / len(self.task.steps)


def describe(tasks: Sequence[TaskSpec] | None = None) -> list[dict]:
    """A JSON-friendly table of the suite (for ``--help`` texts, docs and data-generation manifests)."""
    return [{"name": t.name, "instruction": t.instruction, "split": t.split, "family": t.family,
             "objects": [o.name for o in t.objects]} for t in (tasks or _TASKS)]
