"""The project's modules import each other without cycles (function-level imports included).

An AST walk over ``sim_bridge``, ``vivla_ros`` and ``models``: every ``import`` / ``from ... import`` of a module of
ours is an edge (a name imported from a package counts as its submodule when one exists), and a strongly connected
component of more than one module is a cycle: the test names it. A cycle is where a newcomer following the code
climbs back and forth (issue "A house a newcomer can live in"); the two found were ``vivla_ros.conversions`` <->
``vivla_ros.core.demo_processing`` and ``vivla_ros.demo`` <-> ``vivla_ros.oneshot``.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sim_bridge", "vivla_ros", "models")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = f
    return mods


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the modules of ours it imports (a package's own parents excluded: importing a submodule runs them)."""

    def resolve(name: str) -> str | None:
        parts = name.split(".")
        while parts:
            if ".".join(parts) in mods:
                return ".".join(parts)
            parts.pop()
        return None

    graph: dict[str, set[str]] = defaultdict(set)
    for mod, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            for t in targets:
                r = resolve(t)
                if r and r != mod and not mod.startswith(r + "."):
                    graph[mod].add(r)
    return graph


def cycles(graph: dict[str, set[str]], nodes) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles_between_our_modules():
    mods = _modules()
    assert len(mods) > 50  # the walk found the packages
    found = cycles(import_graph(mods), mods)
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_the_cycle_finder_finds_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph, "abcd") == [["a", "b", "c"]]


# ------------------------------------------------------------------------------------------ layers
#: the layers, lowest first (issue "A house a newcomer can live in"): a module may import its own layer and those
#: below, never one above. ``sim_bridge`` and ``models`` are siblings: neither imports the other.
LEAF = (
    "vivla_ros",
    "vivla_ros.constants",
    "vivla_ros.dds",
    "vivla_ros.heap",
    "vivla_ros.params",
    "vivla_ros.qos",
    "vivla_ros.throttle",
    "vivla_ros.spin",
)
#: ROS message helpers the nodes share, beside the ROS-free cores
NODE_SUPPORT = ("vivla_ros.conversions", "vivla_ros.taken")
LAYER_NAMES = ("leaf", "sim_bridge / models", "core", "learning", "nodes", "cli")


def layer(mod: str) -> int:
    """Rank of a module of ours in LAYER_NAMES."""
    if mod in LEAF or mod in ("sim_bridge", "models"):
        return 0
    if mod.startswith(("sim_bridge.", "models.")):
        return 1
    if mod.startswith("vivla_ros.core") or mod in NODE_SUPPORT:
        return 2
    if mod.startswith("vivla_ros.learning.") and not mod.endswith("_cli"):
        return 3
    if mod.startswith("vivla_ros.nodes"):
        return 4
    return 5  # CLI commands, benches, bring-up, the demo


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for a, targets in sorted(graph.items()):
        for b in sorted(targets):
            siblings = {a.split(".")[0], b.split(".")[0]} == {"sim_bridge", "models"}
            if layer(b) > layer(a) or siblings:
                bad.append(f"{a} ({LAYER_NAMES[layer(a)]}) imports {b} ({LAYER_NAMES[layer(b)]})")
    return bad


def test_imports_point_down_the_layers():
    found = layer_violations(import_graph(_modules()))
    assert not found, "imports that point up: " + "; ".join(found)


def test_models_import_nothing_from_ros():
    mods = {m: p for m, p in _modules().items() if m.startswith("models")}
    ros = ("rclpy", "sensor_msgs", "std_msgs", "trajectory_msgs", "geometry_msgs", "vivla_ros", "sim_bridge")
    found = []
    for mod, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module]
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0
                else []
            )
            found += [f"{mod}: {n}" for n in names if n.split(".")[0] in ros]
    assert not found, found


def test_the_layer_rule_flags_an_upward_import():
    assert layer_violations(
        {
            "sim_bridge.node": {"vivla_ros.bringup"},
            "vivla_ros.nodes.policy_node": {"vivla_ros.core.token_policy", "vivla_ros.spin"},
        }
    ) == ["sim_bridge.node (sim_bridge / models) imports vivla_ros.bringup (cli)"]
    assert layer_violations({"models.tokenpolicy.model": {"sim_bridge.sim"}})


def test_nodes_run_without_the_learning_package():
    """Everything a node imports (transitively) stays out of ``vivla_ros.learning``: experts, rollouts and datagen are
    for training and eval, so a robot host runs the nodes without them."""
    graph = import_graph(_modules())
    starts = [m for m in graph if m.startswith("vivla_ros.nodes.") or m == "sim_bridge.node"]
    assert len(starts) >= 4
    seen, todo = set(), list(starts)
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += graph.get(m, ())
    assert not sorted(m for m in seen if m.startswith("vivla_ros.learning")), "a node imports the learning package"
