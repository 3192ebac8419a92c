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
* The suite is procedural (``_build_suite``): templates ``touch1`` (touch A), ``touch2`` / ``touch3`` (touch A then
  B [then C]), ``push`` (push A to the flat target T) and ``pick_place`` (pick A, place it on the cube B) over the
  palette (6 colours, cubes and cylinders). Held out (``split="unseen"``) by combination: ordered colour pairs
  ``HELD_OUT_PAIRS`` (and every triple holding one as consecutive steps), and one (object, goal) pair per object in
  push and pick-place (``HELD_OUT_PUSH_SHIFT``, ``HELD_OUT_PLACE_SHIFT``); every colour and shape fills every role
  in the seen set.
* Scenes are task-independent: :func:`sample_scene` draws 4-5 solid objects of distinct colours and 1-2 flat targets
  from a seed; :func:`sample_layout` forces a task's parts into the seed's scene (leaving a scene that holds them as
  it is) and re-places until the task is :func:`feasible`. So one layout admits many tasks (:func:`tasks_in`).
* Seeds: training layouts below ``EVAL_SEED_MIN``, evaluation layouts at or above it (:func:`check_seeds`).

Add a template: extend ``_build_suite`` (names unique, parts from :func:`solid` / :func:`target`, conditions naming
them, ``roles`` for the split tests). Pure Python + numpy.
"""

from __future__ import annotations

import math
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


#: half size of every cube, m (4 cm cubes)
CUBE_HALF = 0.02
#: radius and half height of every cylinder, m
CYLINDER_SIZE = (0.02, 0.025)
#: radius of every flat target, m
TARGET_RADIUS = 0.045
#: the word an instruction / task name uses for each shape
SHAPE_WORD = {"box": "cube", "cylinder": "cylinder"}


def cube(colour: str, half: float = CUBE_HALF, name: str | None = None) -> ObjectSpec:
    return ObjectSpec(name or f"{colour}_cube", "box", (half, half, half), colour)


def cylinder(
    colour: str, radius: float = CYLINDER_SIZE[0], half_height: float = CYLINDER_SIZE[1], name: str | None = None
) -> ObjectSpec:
    return ObjectSpec(name or f"{colour}_cylinder", "cylinder", (radius, half_height), colour)


def target(colour: str, radius: float = TARGET_RADIUS, name: str | None = None) -> ObjectSpec:
    return ObjectSpec(name or f"{colour}_target", "cylinder", (radius, 0.001), colour, kind="target")


def solid(colour: str, shape: str) -> ObjectSpec:
    """The suite's solid object of ``colour`` and ``shape`` ("box" or "cylinder"),
    named ``<colour>_<cube|cylinder>``."""
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    return cube(colour) if shape == "box" else cylinder(colour)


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
    """One task instance of the suite."""

    #: unique task name (the ``task`` parameter of the sim node)
    name: str
    #: the language instruction given to the policy
    instruction: str
    #: the objects and targets the steps name (a layout adds the rest of its scene around them)
    objects: tuple[ObjectSpec, ...]
    #: success = these conditions become true in this order (a stateful tracker follows them)
    steps: tuple[Condition, ...]
    #: "seen" (training) or "unseen" (held out for one-shot evaluation)
    split: str = "seen"
    #: the primitive family: "touch", "push", "pick_place"
    family: str = "touch"
    #: the template that made it: "touch1", "touch2", "touch3", "push", "pick_place"
    template: str = "touch1"
    #: episode length budget in seconds (evaluation stops after it)
    max_duration_s: float = 20.0

    def __post_init__(self) -> None:
        if self.split not in ("seen", "unseen"):
            raise ValueError(f"TaskSpec.split must be 'seen' or 'unseen', got {self.split!r}")
        if self.family not in FAMILIES:
            raise ValueError(f"TaskSpec.family must be one of {FAMILIES}, got {self.family!r}")
        if self.template not in TEMPLATES:
            raise ValueError(f"TaskSpec.template must be one of {tuple(TEMPLATES)}, got {self.template!r}")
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

    @property
    def solids(self) -> tuple[ObjectSpec, ...]:
        return tuple(o for o in self.objects if o.kind == "object")

    @property
    def targets(self) -> tuple[ObjectSpec, ...]:
        return tuple(o for o in self.objects if o.kind == "target")

    @property
    def roles(self) -> dict[str, tuple[str, str]]:
        """role -> (colour, shape) of the part that fills it, e.g. {"first": ("red", "box"), "second": ...}."""
        return dict(_ROLES.get(self.name, {}))


# ------------------------------------------------------------------------------------------ the suite
#: families and, per family, the templates that build its instances
FAMILIES = ("touch", "push", "pick_place")
TEMPLATES = {"touch1": "touch", "touch2": "touch", "touch3": "touch", "push": "push", "pick_place": "pick_place"}
#: held out: these ordered colour pairs in "touch A then B" (a cycle: every colour is first once and second once),
#: and every "touch A then B then C" that contains one of them as consecutive steps
HELD_OUT_PAIRS = (
    ("green", "red"),
    ("red", "blue"),
    ("blue", "yellow"),
    ("yellow", "purple"),
    ("purple", "orange"),
    ("orange", "green"),
)
#: held out: "push A to T" where T is the colour this many palette places after A's (per A's shape)
HELD_OUT_PUSH_SHIFT = {"box": 1, "cylinder": 4}
#: held out: "pick A, place on B" where B's colour is this many palette places after A's (per A's shape)
HELD_OUT_PLACE_SHIFT = {"box": 4, "cylinder": 2}
_ROLES: dict[str, dict[str, tuple[str, str]]] = {}


def _word(colour: str, shape: str) -> str:
    """Task-name token of a part: the colour for a cube, ``<colour>_cylinder`` for a cylinder."""
    return colour if shape == "box" else f"{colour}_cylinder"


def _phrase(colour: str, shape: str) -> str:
    return f"the {colour} {SHAPE_WORD[shape]}"


def _build_suite() -> tuple[TaskSpec, ...]:
    palette = list(COLOURS)
    parts = [(c, s) for c in palette for s in SHAPES]
    out: list[TaskSpec] = []

    def add(spec: TaskSpec, roles: dict[str, tuple[str, str]]) -> None:
        _ROLES[spec.name] = roles
        out.append(spec)

    for c, s in parts:  # touch A: every part, all seen
        o = solid(c, s)
        add(
            TaskSpec(
                f"touch_{_word(c, s)}",
                f"touch {_phrase(c, s)}",
                (o,),
                (Touch(o.name),),
                family="touch",
                template="touch1",
                max_duration_s=15.0,
            ),
            {"touch": (c, s)},
        )
    for (ca, sa), (cb, sb) in ((a, b) for a in parts for b in parts if a[0] != b[0]):  # touch A then B
        oa, ob = solid(ca, sa), solid(cb, sb)
        split = "unseen" if (ca, cb) in HELD_OUT_PAIRS else "seen"
        add(
            TaskSpec(
                f"touch_{_word(ca, sa)}_then_{_word(cb, sb)}",
                f"touch {_phrase(ca, sa)}, then {_phrase(cb, sb)}",
                (oa, ob),
                (Touch(oa.name), Touch(ob.name)),
                split=split,
                family="touch",
                template="touch2",
                max_duration_s=25.0,
            ),
            {"first": (ca, sa), "second": (cb, sb)},
        )
    for ca in palette:  # touch A then B then C: ordered colour triples, shapes alternate with the position
        for cb in palette:
            for cc in palette:
                if len({ca, cb, cc}) < 3:
                    continue
                trip = [(c, SHAPES[(palette.index(c) + r) % 2]) for r, c in enumerate((ca, cb, cc))]
                objs = tuple(solid(c, s) for c, s in trip)
                split = "unseen" if (ca, cb) in HELD_OUT_PAIRS or (cb, cc) in HELD_OUT_PAIRS else "seen"
                add(
                    TaskSpec(
                        "touch_" + "_then_".join(_word(c, s) for c, s in trip),
                        "touch " + ", then ".join(_phrase(c, s) for c, s in trip),
                        objs,
                        tuple(Touch(o.name) for o in objs),
                        split=split,
                        family="touch",
                        template="touch3",
                        max_duration_s=35.0,
                    ),
                    dict(zip(("first", "second", "third"), trip)),
                )
    for c, s in parts:  # push A to target T
        for t in palette:
            if t == c:
                continue
            o, g = solid(c, s), target(t)
            held = palette[(palette.index(c) + HELD_OUT_PUSH_SHIFT[s]) % len(palette)] == t
            add(
                TaskSpec(
                    f"push_{_word(c, s)}_to_{t}",
                    f"push {_phrase(c, s)} to the {t} target",
                    (o, g),
                    (PushedTo(o.name, g.name),),
                    split="unseen" if held else "seen",
                    family="push",
                    template="push",
                    max_duration_s=30.0,
                ),
                {"pushed": (c, s), "goal": (t, "target")},
            )
    for c, s in parts:  # pick A and place it on the cube B
        for b in palette:
            if b == c:
                continue
            o, sup = solid(c, s), cube(b)
            held = palette[(palette.index(c) + HELD_OUT_PLACE_SHIFT[s]) % len(palette)] == b
            add(
                TaskSpec(
                    f"pick_{_word(c, s)}_place_on_{b}",
                    f"pick up {_phrase(c, s)} and place it on the {b} cube",
                    (o, sup),
                    (Lifted(o.name, 0.02), PlacedOn(o.name, sup.name)),
                    split="unseen" if held else "seen",
                    family="pick_place",
                    template="pick_place",
                    max_duration_s=30.0,
                ),
                {"picked": (c, s), "support": (b, "box")},
            )
    return tuple(out)


_TASKS: tuple[TaskSpec, ...] = _build_suite()
TASKS: dict[str, TaskSpec] = {t.name: t for t in _TASKS}
if len(TASKS) != len(_TASKS):  # pragma: no cover - guards edits of the templates above
    raise RuntimeError("duplicate task names in sim_bridge.tasks._TASKS")
DEFAULT_TASK = "touch_red"
#: the three named held-out tasks (each a new combination of parts seen in other roles)
NAMED_UNSEEN = ("touch_green_then_red", "push_purple_cylinder_to_blue", "pick_yellow_place_on_green")


def get_task(name: str) -> TaskSpec:
    try:
        return TASKS[name]
    except KeyError:
        close = [n for n in TASKS if n.startswith(str(name).split("_then_")[0])][:8]
        raise ValueError(
            f"unknown task {name!r} ({len(TASKS)} tasks; e.g. {close or list(TASKS)[:8]}; `vivla tasks` lists them)"
        ) from None


def task_names(split: str | None = None, family: str | None = None, template: str | None = None) -> list[str]:
    """Task names, optionally only one split ("seen"/"unseen"), family or template."""
    return [
        t.name
        for t in _TASKS
        if (split is None or t.split == split)
        and (family is None or t.family == family)
        and (template is None or t.template == template)
    ]


# ------------------------------------------------------------------------------------------ seeds
#: layout seeds below this are training seeds (``vivla datagen``); evaluation seeds are at or above it
EVAL_SEED_MIN = 1_000_000_000


def check_seeds(seeds, split: str) -> None:
    """Raise ValueError if a seed lies outside its range: ``split="train"`` -> [0, EVAL_SEED_MIN),
    ``"eval"`` -> [EVAL_SEED_MIN, 2**31). The rule keeps evaluation layouts disjoint from training ones."""
    seeds = [int(s) for s in seeds]
    if split == "train":
        bad = [s for s in seeds if not 0 <= s < EVAL_SEED_MIN]
        where = f"[0, {EVAL_SEED_MIN})"
    elif split == "eval":
        bad = [s for s in seeds if not EVAL_SEED_MIN <= s < 2**31]
        where = f"[{EVAL_SEED_MIN}, {2**31})"
    else:
        raise ValueError(f"split must be 'train' or 'eval', got {split!r}")
    if bad:
        raise ValueError(
            f"{split} seeds must lie in {where} (training and evaluation layouts never overlap); "
            f"got {bad[:5]}{' ...' if len(bad) > 5 else ''}"
        )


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
    """A scene placed for one seed: 4-5 solid objects of distinct colours and 1-2 flat targets."""

    task: str
    seed: int
    objects: tuple[PlacedObject, ...] = field(default_factory=tuple)

    def get(self, name: str) -> PlacedObject:
        for o in self.objects:
            if o.spec.name == name:
                return o
        raise KeyError(f"layout of {self.task!r} (seed {self.seed}) has no object {name!r}")

    def has(self, name: str) -> bool:
        return any(o.spec.name == name for o in self.objects)

    @property
    def signature(self) -> tuple:
        """What the compiled MuJoCo model depends on (names, shapes, sizes, kinds; not poses or colours)."""
        return tuple((o.spec.name, o.spec.shape, o.spec.size, o.spec.kind) for o in self.objects)


@dataclass(frozen=True)
class SceneSampling:
    """How a seed becomes a scene (the table region and the number of objects)."""

    #: x range (panda_link0, m) of object centres: in the Panda's reach and the agentview camera's view
    place_x: tuple[float, float] = (0.36, 0.64)
    #: y range of object centres, m
    place_y: tuple[float, float] = (-0.26, 0.26)
    #: fewest / most solid objects (distinct colours)
    n_objects: tuple[int, int] = (4, 5)
    #: fewest / most flat targets (distinct colours)
    n_targets: tuple[int, int] = (1, 2)
    #: m, free gap kept between the footprints of two placed things
    gap: float = 0.035
    #: m, clearance a pushed object keeps from every other solid object along its path
    push_clearance: float = 0.02

    def __post_init__(self) -> None:
        for f in ("place_x", "place_y", "n_objects", "n_targets"):
            lo, hi = getattr(self, f)
            if not lo <= hi:
                raise ValueError(f"SceneSampling.{f} must be an increasing pair, got {getattr(self, f)!r}")
        if not (1 <= self.n_objects[0] and self.n_objects[1] <= len(COLOURS)):
            raise ValueError(f"SceneSampling.n_objects must lie in [1, {len(COLOURS)}], got {self.n_objects!r}")
        if not (0 <= self.n_targets[0] and self.n_targets[1] <= len(COLOURS)):
            raise ValueError(f"SceneSampling.n_targets must lie in [0, {len(COLOURS)}], got {self.n_targets!r}")
        if self.gap < 0 or self.push_clearance < 0:
            raise ValueError(f"SceneSampling gaps must be >= 0, got {self.gap!r}, {self.push_clearance!r}")


SCENE = SceneSampling()
PLACE_X, PLACE_Y = SCENE.place_x, SCENE.place_y
#: minimal centre distance between two placed solid objects (two cube footprints plus the gap)
MIN_SEPARATION = 2 * CUBE_HALF * math.sqrt(2) + SCENE.gap


def _composition(seed: int, task: TaskSpec | None, cfg: SceneSampling) -> tuple[list[ObjectSpec], list[ObjectSpec]]:
    """The scene's objects and targets for ``seed``; the task's parts are forced in (a scene that already holds
    them is left exactly as it is, so every task valid in it gets the same scene)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x5CE7E]))
    palette = list(COLOURS)
    perm = [palette[i] for i in rng.permutation(len(palette))]
    n_obj = int(rng.integers(cfg.n_objects[0], cfg.n_objects[1] + 1))
    shape_of = {c: SHAPES[int(b)] for c, b in zip(palette, rng.integers(0, 2, size=len(palette)))}
    tperm = [palette[i] for i in rng.permutation(len(palette))]
    n_tgt = int(rng.integers(cfg.n_targets[0], cfg.n_targets[1] + 1))
    need_obj = {o.colour: o.shape for o in (task.solids if task else ())}
    need_tgt = [o.colour for o in (task.targets if task else ())]
    shape_of.update(need_obj)
    colours = list(need_obj) + [c for c in perm if c not in need_obj]
    colours = sorted(colours[: max(n_obj, len(need_obj))], key=perm.index)
    tcols = list(need_tgt) + [c for c in tperm if c not in need_tgt]
    tcols = sorted(tcols[: max(n_tgt, len(need_tgt))], key=tperm.index)
    return [solid(c, shape_of[c]) for c in colours], [target(c) for c in tcols]


def _place(specs: list[ObjectSpec], seed: int, k: int, cfg: SceneSampling, max_tries: int = 400):
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x9A7E, int(k)]))
    placed: list[tuple[np.ndarray, float]] = []
    out = []
    order = sorted(range(len(specs)), key=lambda i: -specs[i].footprint_radius)  # big targets first
    poses: dict[int, tuple[np.ndarray, float]] = {}
    for i in order:
        r = specs[i].footprint_radius
        for _ in range(max_tries):
            xy = np.array([rng.uniform(*cfg.place_x), rng.uniform(*cfg.place_y)])
            if all(np.linalg.norm(xy - c) >= r + rc + cfg.gap for c, rc in placed):
                break
        else:
            return None
        placed.append((xy, r))
        poses[i] = (xy, float(rng.uniform(-np.pi, np.pi)) if specs[i].kind == "object" else 0.0)
    for i, s in enumerate(specs):
        xy, yaw = poses[i]
        z = s.half_height if s.kind == "object" else s.half_height + 0.0005
        out.append(PlacedObject(s, s.colour, (float(xy[0]), float(xy[1]), float(z)), yaw))
    return tuple(out)


def feasible(task: TaskSpec, objects, cfg: SceneSampling = SCENE) -> bool:
    """Whether ``task`` can be done in a placement: its parts are there, and a pushed object's straight path to its
    goal (from behind it) keeps ``cfg.push_clearance`` from every other solid object."""
    by_name = {o.spec.name: o for o in objects}
    for o in task.objects:
        p = by_name.get(o.name)
        if p is None or p.spec != o:
            return False
    for step in task.steps:
        if isinstance(step, PushedTo):
            p, g = (np.array(by_name[n].position[:2]) for n in (step.obj, step.goal))
            d = g - p
            n = float(np.linalg.norm(d))
            if n < 1e-6:
                return False
            d /= n
            r = by_name[step.obj].spec.footprint_radius
            a, b = p - d * (r + 0.05), g
            for o in objects:
                if o.spec.kind != "object" or o.spec.name == step.obj:
                    continue
                c = np.array(o.position[:2])
                t = float(np.clip(np.dot(c - a, b - a) / max(1e-9, np.dot(b - a, b - a)), 0.0, 1.0))
                if np.linalg.norm(c - (a + t * (b - a))) < r + o.spec.footprint_radius + cfg.push_clearance:
                    return False
    return True


def sample_scene(seed: int, cfg: SceneSampling = SCENE, max_k: int = 50) -> Layout:
    """The seed's scene with no task forced in (``Layout.task`` is ""): what datagen enumerates tasks in."""
    objs, tgts = _composition(seed, None, cfg)
    for k in range(max_k):
        placed = _place(objs + tgts, seed, k, cfg)
        if placed is not None:
            return Layout("", int(seed), placed)
    raise RuntimeError(f"seed {seed}: could not place the scene after {max_k} tries")


def sample_layout(task: TaskSpec | str, seed: int, cfg: SceneSampling = SCENE, max_k: int = 200) -> Layout:
    """The scene of ``seed`` with the task's parts in it, placed so the task is feasible (deterministic).

    Two tasks whose parts the seed's scene already holds, and which are both feasible in its first placement,
    get the same layout: the same scene then admits several tasks, and only the demo (or the instruction) tells
    which one is asked for.
    """
    spec = get_task(task) if isinstance(task, str) else task
    objs, tgts = _composition(seed, spec, cfg)
    for k in range(max_k):
        placed = _place(objs + tgts, seed, k, cfg)
        if placed is not None and feasible(spec, placed, cfg):
            return Layout(spec.name, int(seed), placed)
    raise RuntimeError(f"task {spec.name!r} seed {seed}: no feasible placement after {max_k} tries")


def tasks_in(layout: Layout, split: str | None = None, cfg: SceneSampling = SCENE) -> list[str]:
    """Every task (optionally of one split) that is valid and feasible in ``layout`` as it is placed."""
    return [t.name for t in _TASKS if (split is None or t.split == split) and feasible(t, layout.objects, cfg)]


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

    def state(self) -> dict:
        """The predicate's state: steps done and the one it waits for (JSON-friendly)."""
        steps = self.task.steps
        return {
            "task": self.task.name,
            "stage": self.stage,
            "steps": len(steps),
            "success": self.success,
            "done": [repr(c) for c in steps[: self.stage]],
            "waiting_for": None if self.success else repr(steps[self.stage]),
        }


def describe(tasks: Sequence[TaskSpec] | None = None) -> list[dict]:
    """A JSON-friendly table of the suite (for ``--help`` texts, docs and data-generation manifests)."""
    return [
        {
            "name": t.name,
            "instruction": t.instruction,
            "split": t.split,
            "family": t.family,
            "template": t.template,
            "objects": [o.name for o in t.objects],
        }
        for t in (tasks or _TASKS)
    ]


def suite_summary(tasks: Sequence[TaskSpec] | None = None) -> list[dict]:
    """Per template: how many instances are seen / unseen, with an example of each (the README's table)."""
    rows = []
    for tpl, fam in TEMPLATES.items():
        sel = [t for t in (tasks or _TASKS) if t.template == tpl]
        seen = [t for t in sel if t.split == "seen"]
        unseen = [t for t in sel if t.split == "unseen"]
        rows.append(
            {
                "template": tpl,
                "family": fam,
                "seen": len(seen),
                "unseen": len(unseen),
                "seen_example": seen[0].instruction if seen else "",
                "unseen_example": unseen[0].instruction if unseen else "",
            }
        )
    return rows
