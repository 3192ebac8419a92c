"""The `vivla` command line: `vivla <group> [<name>] ...`.

Subcommands are registered here by module path and imported lazily, so `vivla --help` is fast and a
subcommand's heavy imports (torch, rclpy, mujoco) load only when it runs. Each module named below
defines ``add_arguments(parser)`` and ``main(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from vivla_ros.dds import use_profiles

# (group, name or None) -> (module path, one-line help)
COMMANDS: dict[tuple[str, str | None], tuple[str, str]] = {
    ("node", "sim"): ("sim_bridge.node", "MuJoCo simulated Franka node"),
    ("node", "controller"): ("vivla_ros.nodes.controller_node", "Ruckig-smoothed 1 kHz Franka controller node"),
    ("node", "ingest"): ("vivla_ros.nodes.ingest_node", "demo-video ingestion node"),
    ("node", "policy"): ("vivla_ros.nodes.policy_node", "ViVLA policy inference node"),
    ("node", "params"): ("vivla_ros.params_cli", "write / check each node's config/<node>.yaml params file"),
    ("node", "container"): (
        "vivla_ros.container",
        "several nodes in one process (composition), e.g. sim,ingest,policy",
    ),
    ("demo", None): ("vivla_ros.demo", "the main job: one-shot demo end to end in sim"),
    ("bench", "controller"): ("vivla_ros.bench.controller", "controller smoothing benchmark (JSON)"),
    ("bench", "visaflow"): ("vivla_ros.bench.visaflow", "ViSA-Flow / LAT speed benchmark (JSON)"),
    ("bench", "policy"): ("vivla_ros.bench.policy", "policy latency, parallel vs autoregressive (JSON)"),
    ("bench", "perception"): ("vivla_ros.bench.perception", "learned perception vs sim truth + HSV baseline (JSON)"),
    ("bench", "e2e"): ("vivla_ros.bench.e2e", "camera-to-command latency over a sim run (JSON)"),
    ("bench", "soak"): ("vivla_ros.bench.soak", "the main job in a loop with hostile input: memory, cycles (JSON)"),
    ("bench", "a3c"): ("vivla_ros.bench.a3c", "does A3C make latent actions agree across embodiments? (JSON)"),
    ("bench", "reliability"): ("vivla_ros.bench.reliability", "fault injection and hostile inputs (JSON)"),
    ("bench", "latched"): (
        "vivla_ros.bench.latched",
        "late latched messages after a lost DDS sample, per profile (JSON)",
    ),
    ("datagen", None): ("vivla_ros.datagen_cli", "generate expert-agent pairs in sim"),
    ("train", "lat"): ("models.train_lat", "train the latent action tokenizer"),
    ("train", "mae"): ("models.train_mae", "MAE pre-training of the ViSA-Flow vision encoder"),
    ("train", "policy"): ("models.train_policy", "train the ViVLA policy"),
    ("train", "segmenter"): ("vivla_ros.perception_cli", "render sim stills and train the perception segmenter"),
    ("train", "shipped"): (
        "vivla_ros.learning.shipped_cli",
        "from nothing to the shipped checkpoints (segmenter + policy v2)",
    ),
    ("train", "token-policy"): (
        "vivla_ros.learning.token_cli",
        "datagen + training of policy v2 (semantic-flow tokens)",
    ),
    ("eval", None): ("vivla_ros.eval_cli", "one-shot evaluation in sim (lockstep)"),
    ("tasks", None): ("vivla_ros.tasks_cli", "list the task suite / write the README's task table"),
    ("publish-demo", None): ("vivla_ros.publish_demo", "publish a video file or bag on /demo/video"),
    ("record", None): ("vivla_ros.record", "record the stack's topics to a rosbag2"),
}


def _groups() -> dict[str, dict[str | None, tuple[str, str]]]:
    groups: dict[str, dict[str | None, tuple[str, str]]] = {}
    for (group, name), entry in COMMANDS.items():
        groups.setdefault(group, {})[name] = entry
    return groups


def _load(module_path: str):
    try:
        return importlib.import_module(module_path)
    except ModuleNotFoundError as exc:
        if exc.name and module_path.startswith(exc.name):
            return None
        raise


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, list[str]]:
    """Build the parser, importing only the module of the subcommand named in argv."""
    parser = argparse.ArgumentParser(prog="vivla", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="group", metavar="<command>")
    groups = _groups()
    for group, entries in groups.items():
        if None in entries:
            module_path, help_ = entries[None]
            p = sub.add_parser(group, help=help_, description=help_)
            p.set_defaults(_module=module_path)
            if argv[:1] == [group]:
                mod = _load(module_path)
                if mod is not None:
                    mod.add_arguments(p)
            continue
        p = sub.add_parser(group, help=f"{group} commands: " + ", ".join(sorted(n for n in entries if n)))
        gsub = p.add_subparsers(dest="name", metavar="<name>")
        for name, (module_path, help_) in entries.items():
            q = gsub.add_parser(name, help=help_, description=help_)
            q.set_defaults(_module=module_path)
            if argv[:2] == [group, name]:
                mod = _load(module_path)
                if mod is not None:
                    mod.add_arguments(q)
    return parser, argv


def headless_default() -> None:
    """MuJoCo picks its OpenGL platform at import: default it to EGL (headless) unless the caller chose one, so
    that ``.venv/bin/vivla ...`` run directly renders like ``./run`` does."""
    os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv: list[str] | None = None) -> int:
    headless_default()
    use_profiles()  # before any rclpy.init of this process and of the children it starts
    argv = list(sys.argv[1:] if argv is None else argv)
    # ROS arguments (`--ros-args -p name:=value ...`) pass through untouched to the node: everything from
    # the first `--ros-args` on is handed over, without that flag, as ``args.ros_args`` (a list, [] when absent)
    ros_args: list[str] = []
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], argv[i + 1 :]
    parser, argv = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "ros_args", None):
        args.ros_args = ros_args
    module_path = getattr(args, "_module", None)
    if module_path is None:
        parser.print_help()
        return 2
    mod = _load(module_path)
    if mod is None:
        print(f"vivla: '{' '.join(argv[:2])}' is not available in this build ({module_path} missing)", file=sys.stderr)
        return 2
    return int(mod.main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
