"""The procedural task suite: counts, split rules (held out by combination), multi-task layouts, seed ranges."""

from __future__ import annotations

import argparse

import pytest

from sim_bridge.tasks import (
    COLOURS,
    NAMED_UNSEEN,
    SHAPES,
    TASKS,
    TEMPLATES,
    get_task,
    sample_layout,
    sample_scene,
    task_names,
    tasks_in,
)


def test_suite_size():
    assert len(task_names("seen")) >= 100 and len(task_names("unseen")) >= 20
    assert set(TEMPLATES) == {t.template for t in TASKS.values()}


def _roles(split: str) -> dict[tuple[str, str], set]:
    out: dict[tuple[str, str], set] = {}
    for t in TASKS.values():
        if t.split == split:
            for role, part in t.roles.items():
                out.setdefault((t.template, role), set()).add(part)
    return out


def test_every_colour_and_shape_in_every_role_of_the_seen_set():
    roles = _roles("seen")
    assert len(roles) == 10  # touch1: 1 role, touch2: 2, touch3: 3, push: 2, pick_place: 2
    for (tpl, role), parts in roles.items():
        assert {c for c, _ in parts} == set(COLOURS), (tpl, role)
        shapes = {s for _, s in parts}
        assert shapes == ({"target"} if role == "goal" else {"box"} if role == "support" else set(SHAPES)), (tpl, role)


def test_no_held_out_combination_in_the_seen_set():
    seen = [t for t in TASKS.values() if t.split == "seen"]
    unseen = [t for t in TASKS.values() if t.split == "unseen"]

    def pairs(t):  # ordered consecutive colour pairs of a touch sequence
        cols = [o.colour for o in t.objects]
        return set(zip(cols, cols[1:]))

    seen_touch_pairs = set().union(*(pairs(t) for t in seen if t.family == "touch"))
    for t in unseen:
        if t.template in ("touch2", "touch3"):
            assert pairs(t) - seen_touch_pairs, t.name  # some ordered pair of it never appears in training
        else:
            combo = tuple((o.colour, o.shape) for o in t.objects)
            assert all(tuple((o.colour, o.shape) for o in s.objects) != combo for s in seen if s.template == t.template)
    for name in NAMED_UNSEEN:
        t = get_task(name)
        assert t.split == "unseen"
        for o in t.objects:  # each part is seen, in this or another role
            assert any(o in s.objects for s in seen), (name, o.name)


def test_instructions_are_distinct():
    instr = [t.instruction for t in TASKS.values()]
    assert len(set(instr)) == len(instr)


def test_one_scene_admits_several_tasks_with_the_same_layout():
    scene = sample_scene(7)
    valid = tasks_in(scene, "seen")
    assert len(valid) >= 4
    families = {get_task(n).family for n in valid}
    assert "touch" in families
    for n in valid[:: max(1, len(valid) // 6)]:
        assert sample_layout(n, 7).objects == scene.objects  # same layout: only the demo says which task
    # a task that the scene does not hold gets its parts forced in, in a scene of the same size
    missing = next(n for n in task_names("seen", template="touch3") if n not in valid)
    forced = sample_layout(missing, 7)
    assert all(forced.has(o.name) for o in get_task(missing).objects)


def test_datagen_assigns_several_tasks_per_scene():
    from vivla_ros.datagen_cli import plan_scenes

    tasks = task_names("seen", template="touch1") + task_names("seen", template="touch2")[:20]
    plan = plan_scenes(tasks, "panda", episodes=3, base=0, per_scene=3)
    assert all(len(v) == 3 for v in plan.values())
    by_seed: dict[int, list[str]] = {}
    for t, seeds in plan.items():
        for s in seeds:
            by_seed.setdefault(s, []).append(t)
    shared = [(s, ts) for s, ts in by_seed.items() if len(ts) >= 2]
    assert shared  # the same agent layout with different tasks
    s, ts = shared[0]
    assert sample_layout(ts[0], s).objects == sample_layout(ts[1], s).objects
    assert all(t in tasks_in(sample_layout(t, s)) for t in ts)


def test_datagen_refuses_unseen_and_eval_range_seeds(tmp_path):
    from vivla_ros import datagen_cli

    p = argparse.ArgumentParser()
    datagen_cli.add_arguments(p)
    for name in NAMED_UNSEEN:
        assert datagen_cli.main(p.parse_args(["--out", str(tmp_path / "x"), "--tasks", name])) == 2
    assert (
        datagen_cli.main(p.parse_args(["--out", str(tmp_path / "x"), "--tasks", "touch_red", "--seed", "10000"])) == 2
    )
    with pytest.raises(ValueError, match="held out"):
        datagen_cli.resolve_tasks("touch_green_then_red", "touch")
    assert all(get_task(t).split == "seen" for t in datagen_cli.resolve_tasks("seen", "touch,push,pick_place"))


def test_readme_task_table_is_generated_from_the_suite():
    from pathlib import Path

    from vivla_ros import tasks_cli

    p = argparse.ArgumentParser()
    tasks_cli.add_arguments(p)
    readme = Path(__file__).resolve().parent.parent / "README.md"
    assert tasks_cli.main(p.parse_args(["--readme", str(readme), "--check"])) == 0, (
        "README task table is stale: run `vivla tasks --readme README.md`"
    )
