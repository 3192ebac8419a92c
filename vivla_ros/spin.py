"""Spin nodes in this process: what every node module's ``main`` and a container use (``run_node``,
``run_nodes``), below bring-up in the layers (``sim_bridge`` and the node modules import this, never
``vivla_ros.bringup``, which starts them).
"""

from __future__ import annotations

import sys
import threading
from typing import Any

from vivla_ros.heap import pin_mmap_threshold_from_env


def to_parameters(params: dict[str, Any]):
    from rclpy.parameter import Parameter

    return [Parameter(k, value=list(v) if isinstance(v, tuple) else v) for k, v in params.items()]


def run_node(node_cls, ros_args: list[str] | None = None, parameter_overrides=None, **node_kwargs) -> int:
    """Init rclpy with ``ros_args`` (what follows ``--ros-args``), build ``node_cls`` on its own context and
    spin it until Ctrl-C / SIGINT / SIGTERM; returns an exit code. Every node module's ``main`` uses this.

    The executor is a MultiThreadedExecutor of 4 threads, or a SingleThreadedExecutor where the node class sets
    ``EXECUTOR_THREADS = 1``. rclpy's MultiThreadedExecutor rebuilds its wait set in Python after every wake and
    wakes again at once while a ready callback waits for its busy group, so a node that takes a steady stream (the
    controller's 250 Hz joint states) kept its main thread at 60-85% of a core doing no callback work (measured
    with ``top -H`` on this 2-core machine), which the 1 kHz threads of the same process then lacked."""
    return run_nodes([(node_cls, dict(node_kwargs, parameter_overrides=list(parameter_overrides or [])))], ros_args)


def node_main(node_cls, table, add_arguments, args=None, prog: str = "", description: str = "") -> int:
    """The ``main`` of a node module: ``vivla node <kind>`` hands ``args`` (its flags parsed, what followed
    ``--ros-args`` in ``args.ros_args``); ``python -m`` / ``ros2 run`` give none, and ``sys.argv`` is parsed here the
    same way. The flags the user gave become parameter overrides (``table``: the node's ``ParamTable``)."""
    import argparse

    if args is None:
        argv = sys.argv[1:]
        i = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
        parser = argparse.ArgumentParser(prog=prog, description=description)
        add_arguments(parser)
        args = parser.parse_args(argv[:i])
        args.ros_args = argv[i + 1 :]
    ros = list(getattr(args, "ros_args", None) or [])
    if ros[:1] == ["--ros-args"]:
        ros = ros[1:]
    return run_node(node_cls, ros, table.overrides(args))


def freeze_heap() -> None:
    """Collect once, then move every object alive to the collector's permanent generation (``gc.freeze``).

    Call it once a process's nodes are built (modules imported, checkpoints loaded). Without it each full
    (generation 2) collection walks the whole heap of torch, MuJoCo and rclpy objects while holding the GIL: during
    ``vivla bench e2e`` these took 95 ms in the controller (its 1 kHz stream stalled for ~100 ms, the gaps in the
    command stream), 87 ms in the sim and up to 337 ms in the policy node (measured with ``gc.callbacks``). Objects
    made later are still collected as before."""
    import gc

    gc.collect()
    gc.freeze()


def run_nodes(entries: list[tuple[Any, dict[str, Any]]], ros_args: list[str] | None = None) -> int:
    """Build each ``(node_cls, kwargs)`` on one new context, each node on its own executor (see :func:`run_node`
    for which), the first spun on this thread and the others on threads of their own, until Ctrl-C / SIGINT /
    SIGTERM; returns an exit code (2: bad parameters)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor

    from rclpy.signals import SignalHandlerOptions

    pin_mmap_threshold_from_env()  # big blocks (MjData arenas, frame stacks) go back to the OS: vivla_ros.heap
    context = rclpy.Context()
    # SIGINT/SIGTERM shut this context down (rclpy installs handlers only for the default context unless asked)
    rclpy.init(
        args=["vivla", "--ros-args", *ros_args] if ros_args else ["vivla"],
        context=context,
        signal_handler_options=SignalHandlerOptions.ALL,
    )
    nodes, executors, threads = [], [], []

    def spin(executor) -> None:
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:  # noqa: BLE001 - a take interrupted by the shutdown (SIGINT) is not a crash
            if context.ok():
                raise

    code = 0
    try:
        for node_cls, kwargs in entries:
            n = int(getattr(node_cls, "EXECUTOR_THREADS", 4))
            executor = (
                SingleThreadedExecutor(context=context)
                if n == 1
                else MultiThreadedExecutor(num_threads=n, context=context)
            )
            nodes.append(node_cls(context=context, **kwargs))
            executor.add_node(nodes[-1])
            executors.append(executor)
        freeze_heap()
        for i, executor in enumerate(executors[1:], 1):
            threads.append(
                threading.Thread(
                    target=spin, args=(executor,), daemon=True, name=f"vivla_executor_{nodes[i].get_name()}"
                )
            )
            threads[-1].start()
        spin(executors[0])
    except KeyboardInterrupt:
        pass
    except ValueError as exc:  # bad parameters: clear message, no traceback
        names = ", ".join(getattr(c, "__name__", str(c)) for c, _ in entries)
        print(f"vivla node {names}: {exc}", file=sys.stderr)
        code = 2
    finally:
        if context.ok():
            try:
                rclpy.shutdown(context=context)
            except Exception:  # noqa: BLE001 - SIGINT's handler shut it down between the check and the call
                if context.ok():
                    raise
        for executor in executors:
            executor.shutdown(timeout_sec=2.0)
        for t in threads:
            t.join(timeout=5.0)
        for node in reversed(nodes):
            node.destroy_node()
    return code
