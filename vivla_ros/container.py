"""``vivla node container sim,ingest,policy [--ros-args ...]``: several nodes in one process (ROS 2 composition).

What an rclcpp component container does, for vivla's Python nodes: the named nodes share one process and one
executor (:func:`vivla_ros.bringup.run_container`). Each entry is a node kind (``sim``, ``controller``, ``ingest``,
``policy``, or ``package.module:Class``), optionally ``kind=name`` for another node name. Parameters go in a ROS 2
params file with one section per node name, e.g.::

    vivla_sim:
      ros__parameters: {task: touch_red, camera_rate: 10.0}
    vivla_policy:
      ros__parameters: {require_demo: true}

    vivla node container sim,ingest,policy --ros-args --params-file stack.yaml

The 1 kHz controller is best left in a process of its own (``vivla node controller``): its stream thread then
competes for the GIL with nothing but its own callbacks.
"""

from __future__ import annotations

import sys


def add_arguments(parser) -> None:
    parser.add_argument("nodes", help="comma-separated node kinds, each optionally kind=name (e.g. sim,ingest,policy)")
    parser.epilog = (
        "ROS arguments follow --ros-args, e.g. --ros-args --params-file stack.yaml "
        "(one 'node_name: {ros__parameters: {...}}' section per node)"
    )


def main(args) -> int:
    from vivla_ros.bringup import parse_container_nodes, run_container

    try:
        specs = parse_container_nodes(args.nodes)
    except ValueError as exc:
        print(f"vivla node container: {exc}", file=sys.stderr)
        return 2
    return run_container(specs, list(getattr(args, "ros_args", None) or []))
