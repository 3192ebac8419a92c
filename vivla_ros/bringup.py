"""Launch-free bring-up: start any set of the stack's nodes from Python, wait until they are up, stop them.

    from vivla_ros.bringup import NodeSpec, Stack
    with Stack([NodeSpec("sim", params={"task": "touch_red", "real_time_factor": 2.0})], mode="thread") as stack:
        stack.wait_for_message("/joint_states", JointState)        # stack.node is a helper node for your own
        ...                                                         # publishers / subscriptions / clients

``mode="thread"``: the nodes live in this process, on one ``MultiThreadedExecutor`` spinning on a thread,
with their own ``rclpy.Context`` (so several stacks and the test fixtures never share global state).
``mode="process"``: each node runs as a child process (``python -m vivla_ros.bringup <kind> --ros-args -p
name:=value ...``) in the same ROS domain; shutdown sends SIGINT, then SIGKILL after ``stop_timeout_s``.
``compose=("sim", "ingest", "policy")`` (process mode) puts those nodes in one child process instead, a container
(``python -m vivla_ros.bringup container sim,ingest,policy --ros-args --params-file ...``, see
:func:`run_container`; ``vivla node container`` is the same from the CLI).
Either way ``start()`` returns once every node's *ready topics* have a publisher visible to the helper node
(bounded by ``timeout_s``), and ``stop()`` (or leaving the ``with`` block) shuts everything down.

Node kinds (resolved lazily by import path, so a missing optional node costs nothing until used):
``sim`` -> ``sim_bridge.node.SimNode``, ``controller`` -> ``vivla_ros.nodes.controller_node.ControllerNode``,
``ingest`` -> ``vivla_ros.nodes.ingest_node.IngestNode``, ``policy`` -> ``vivla_ros.nodes.policy_node.PolicyNode``;
any other kind may be given as ``"package.module:ClassName"``.

Convention every vivla node class follows (so bring-up, tests and ``vivla node <kind>`` can build it):

* ``__init__(self, *, context=None, parameter_overrides=None, node_name=<default from constants>, **kwargs)``
  forwarding ``context`` and ``parameter_overrides`` (a list of ``rclpy.parameter.Parameter``) to
  ``rclpy.node.Node.__init__(node_name, context=context, parameter_overrides=parameter_overrides, **kwargs)``;
* parameters declared in ``__init__`` with types and descriptors; threads it starts are stopped in
  ``destroy_node()``;
* optional class attribute ``READY_TOPICS: tuple[str, ...]``: topics the node publishes once it is up
  (defaults per kind below); bring-up waits for a publisher on each.
* the module defines ``main(args=None)`` (use :func:`run_node`) and ``add_arguments(parser)`` for the CLI.
"""

from __future__ import annotations

import importlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vivla_ros import constants as C
from vivla_ros.dds import use_profiles
from vivla_ros.spin import freeze_heap, run_node, run_nodes, to_parameters  # noqa: F401 - re-exported
from vivla_ros.testing import WaitTimeout

#: kind -> (module, class, default ready topics)
NODE_KINDS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "sim": ("sim_bridge.node", "SimNode", (C.TOPIC_JOINT_STATES,)),
    "controller": ("vivla_ros.nodes.controller_node", "ControllerNode", (C.TOPIC_CONTROLLER_STATUS,)),
    "ingest": ("vivla_ros.nodes.ingest_node", "IngestNode", (C.TOPIC_DEMO_STATUS,)),
    "policy": ("vivla_ros.nodes.policy_node", "PolicyNode", (C.TOPIC_POLICY_STATUS,)),
}
#: kind -> the node's default name (its section in a params file)
DEFAULT_NODE_NAMES: dict[str, str] = {
    "sim": C.NODE_SIM,
    "controller": C.NODE_CONTROLLER,
    "ingest": C.NODE_INGEST,
    "policy": C.NODE_POLICY,
}
#: the label of the child process of a composed group (``Stack(compose=...)``)
CONTAINER_LABEL = "container"
REPO_ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class NodeSpec:
    """One node to bring up."""

    #: a kind of NODE_KINDS ("sim", "controller", "ingest", "policy") or "package.module:ClassName"
    kind: str
    #: ROS parameters (name -> bool/int/float/str or a list of one of them)
    params: dict[str, Any] = field(default_factory=dict)
    #: node name (default: the class's default, e.g. constants.NODE_SIM)
    name: str | None = None
    #: topics that must have a publisher before the node counts as up (default: per kind / READY_TOPICS)
    ready_topics: tuple[str, ...] | None = None
    #: extra ROS arguments (remappings, log level), e.g. ("--log-level", "warn")
    ros_args: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in NODE_KINDS and ":" not in self.kind:
            raise ValueError(f"NodeSpec.kind must be one of {sorted(NODE_KINDS)} or 'module:Class', got {self.kind!r}")
        for k, v in self.params.items():
            if not _param_ok(v):
                raise ValueError(f"NodeSpec.params[{k!r}] must be bool/int/float/str or a list of them, got {v!r}")

    def resolve(self):
        """Import and return the node class."""
        if self.kind in NODE_KINDS:
            module, cls, _ = NODE_KINDS[self.kind]
        else:
            module, cls = self.kind.split(":", 1)
        return getattr(importlib.import_module(module), cls)

    def topics_to_wait_for(self, cls=None) -> tuple[str, ...]:
        if self.ready_topics is not None:
            return tuple(self.ready_topics)
        if cls is not None and getattr(cls, "READY_TOPICS", None):
            return tuple(cls.READY_TOPICS)
        return NODE_KINDS[self.kind][2] if self.kind in NODE_KINDS else ()

    @property
    def label(self) -> str:
        return self.name or self.kind


def _param_ok(v) -> bool:
    if isinstance(v, (bool, int, float, str)):
        return True
    return isinstance(v, (list, tuple)) and all(isinstance(x, (bool, int, float, str)) for x in v)


def _param_arg(name: str, v) -> str:
    """``name:=value`` for ``--ros-args -p`` (values are YAML: strings quoted so '1' stays a string)."""

    def one(x):
        if isinstance(x, bool):
            return "true" if x else "false"
        if isinstance(x, float):
            return repr(float(x))
        if isinstance(x, int):
            return str(x)
        return '"' + str(x).replace('"', '\\"') + '"'

    value = "[" + ", ".join(one(x) for x in v) + "]" if isinstance(v, (list, tuple)) else one(v)
    return f"{name}:={value}"


def run_container(specs: list[NodeSpec], ros_args: list[str] | None = None) -> int:
    """Composition: the nodes of ``specs`` in this one process, each on an executor of its own (what rclcpp's
    ``component_container_isolated`` does; SingleThreaded where the class sets ``EXECUTOR_THREADS = 1``).

    Every vivla node does its heavy work on threads of its own (sim physics, ingest processing, policy perception
    and inference) and keeps its callbacks short, so a node needs no more than its own executor; one executor for
    all would let a blocking callback (the ingest's ``load`` service waits for its file) hold up the others.
    Parameters come from ``ros_args``: ``--params-file FILE.yaml`` with a section per node name
    (``vivla_sim: {ros__parameters: {...}}``) is the ROS 2 way, and what :class:`Stack` writes for a composed
    group; ``-p vivla_sim:task:=touch_red`` sets one node's; ``NodeSpec.params`` apply on top."""
    entries = []
    for spec in specs:
        kwargs: dict[str, Any] = {"parameter_overrides": to_parameters(spec.params)}
        if spec.name:
            kwargs["node_name"] = spec.name
        entries.append((spec.resolve(), kwargs))
    return run_nodes(entries, ros_args)


def container_params_yaml(specs: list[NodeSpec]) -> str:
    """A ROS 2 params file (YAML; written as JSON, which YAML reads) with one section per node of ``specs``."""
    import json

    doc = {}
    for spec in specs:
        name = spec.name or DEFAULT_NODE_NAMES.get(spec.kind)
        if name is None:
            raise ValueError(f"NodeSpec {spec.kind!r} in a container needs a name (no default for that kind)")
        doc[name] = {"ros__parameters": {k: list(v) if isinstance(v, tuple) else v for k, v in spec.params.items()}}
    return json.dumps(doc, indent=2) + "\n"


class Stack:
    """A set of running nodes plus a helper node; a context manager (see the module docstring)."""

    def __init__(
        self,
        specs: list[NodeSpec] | tuple[NodeSpec, ...],
        mode: str = "thread",
        *,
        timeout_s: float = 30.0,
        stop_timeout_s: float = 5.0,
        num_threads: int = 8,
        context=None,
        log_dir: str | Path | None = None,
        env: dict[str, str] | None = None,
        helper_name: str | None = None,
        compose: tuple[str, ...] = (),
    ):
        if mode not in ("thread", "process"):
            raise ValueError(f"Stack mode must be 'thread' or 'process', got {mode!r}")
        labels = [s.label for s in specs]
        if len(set(labels)) != len(labels):
            raise ValueError(f"Stack: node names must be unique, got {labels}; give NodeSpec.name")
        compose = tuple(compose)
        if compose and mode != "process":
            raise ValueError(f"Stack compose={compose!r} needs mode='process' (thread mode composes everything)")
        unknown = [c for c in compose if c not in labels]
        if unknown:
            raise ValueError(f"Stack compose names {unknown} that are not among the nodes {labels}")
        #: labels of the nodes that share one child process (a container, see run_container); the rest get one each
        self.compose = compose
        self.specs = list(specs)
        self.mode = mode
        self.timeout_s = float(timeout_s)
        self.stop_timeout_s = float(stop_timeout_s)
        self.num_threads = int(num_threads)
        self._own_context = context is None
        self.context = context
        self.log_dir = Path(log_dir) if log_dir else None
        self.env = env
        self.helper_name = helper_name or f"vivla_bringup_{os.getpid()}_{id(self) & 0xFFFF:x}"
        self.node = None  # the helper node
        self.nodes: dict[str, Any] = {}  # thread mode: label -> Node
        self.processes: dict[str, subprocess.Popen] = {}  # process mode: label -> child
        self.logs: dict[str, Path] = {}
        self.executor = None
        self._spin_thread: threading.Thread | None = None
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._started = False
        self._stopping = False

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "Stack":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> "Stack":
        import rclpy
        from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
        from rclpy.node import Node

        if self._started:
            return self
        self._started = True
        try:
            if self.context is None:
                use_profiles()  # this process's first participant reads it (a no-op once DDS is up)
                self.context = rclpy.Context()
                rclpy.init(context=self.context, args=["vivla_bringup"])
            self.executor = (
                SingleThreadedExecutor(context=self.context)
                if self.num_threads == 1
                else MultiThreadedExecutor(num_threads=self.num_threads, context=self.context)
            )
            self.node = Node(self.helper_name, context=self.context)
            self.executor.add_node(self.node)
            wait_for: list[tuple[str, str]] = []
            composed = [spec for spec in self.specs if spec.label in self.compose]
            if composed:
                self._spawn_container(composed)
                wait_for += [(CONTAINER_LABEL, t) for spec in composed for t in spec.topics_to_wait_for()]
            for spec in self.specs:
                if spec.label in self.compose:
                    continue
                if self.mode == "thread":
                    cls = spec.resolve()
                    kwargs = {"context": self.context, "parameter_overrides": to_parameters(spec.params)}
                    if spec.name:
                        kwargs["node_name"] = spec.name
                    if spec.ros_args:
                        kwargs["cli_args"] = ["--ros-args", *spec.ros_args]
                    node = cls(**kwargs)
                    self.nodes[spec.label] = node
                    self.executor.add_node(node)
                    wait_for += [(spec.label, t) for t in spec.topics_to_wait_for(cls)]
                else:
                    self._spawn(spec)
                    cls = None
                    try:  # the class's READY_TOPICS, if it imports cheaply here
                        cls = spec.resolve() if spec.ready_topics is None and spec.kind not in NODE_KINDS else None
                    except Exception:  # noqa: BLE001 - the child reports import errors itself
                        cls = None
                    wait_for += [(spec.label, t) for t in spec.topics_to_wait_for(cls)]
            self._spin_thread = threading.Thread(target=self._spin, name="vivla_bringup_executor", daemon=True)
            self._spin_thread.start()
            self._wait_up(wait_for)
        except BaseException:
            self.stop()
            raise
        return self

    def _spin(self) -> None:
        """Spin until stopped. An entity destroyed while the executor builds its wait set raises InvalidHandle
        (an rclpy race, e.g. a helper subscription removed from another thread): skip that round, keep going."""
        from rclpy.executors import ExternalShutdownException

        try:
            from rclpy._rclpy_pybind11 import InvalidHandle
        except ImportError:  # pragma: no cover - other rclpy builds
            InvalidHandle = RuntimeError  # noqa: N806
        executor = self.executor
        while self.context.ok() and not self._stopping:
            try:
                executor.spin_once(timeout_sec=0.1)
            except ExternalShutdownException:
                return
            except InvalidHandle:
                continue
            except Exception:  # noqa: BLE001 - the executor was shut down under us
                if self._stopping or not self.context.ok():
                    return
                raise

    def _log_dir(self) -> Path:
        if self.log_dir is None:
            self._tmp = self._tmp or tempfile.TemporaryDirectory(prefix="vivla_bringup_")
            return Path(self._tmp.name)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        return self.log_dir

    def _spawn(self, spec: NodeSpec) -> None:
        ros = []
        for k, v in spec.params.items():
            ros += ["-p", _param_arg(k, v)]
        if spec.name:
            ros += ["-r", f"__node:={spec.name}"]
        ros += list(spec.ros_args)
        self._popen(spec.label, [spec.kind, "--ros-args", *ros])

    def _spawn_container(self, specs: list[NodeSpec]) -> None:
        """One child process for ``specs`` (``python -m vivla_ros.bringup container sim,ingest=NAME,...``), their
        parameters in a ROS 2 params file beside the logs."""
        params = self._log_dir() / f"{CONTAINER_LABEL}_params.yaml"
        params.write_text(container_params_yaml(specs))
        which = ",".join(f"{s.kind}={s.name}" if s.name else s.kind for s in specs)
        ros = ["--params-file", str(params)] + [a for s in specs for a in s.ros_args]
        self._popen(CONTAINER_LABEL, [CONTAINER_LABEL, which, "--ros-args", *ros])

    def _popen(self, label: str, argv: list[str]) -> None:
        cmd = [sys.executable, "-m", "vivla_ros.bringup", *argv]
        env = dict(os.environ if self.env is None else self.env)
        use_profiles(env)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(REPO_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
        )
        env.setdefault("PYTHONUNBUFFERED", "1")
        log = self._log_dir() / f"{label}.log"
        self.logs[label] = log
        with open(log, "wb") as fh:
            self.processes[label] = subprocess.Popen(
                cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=str(REPO_ROOT)
            )

    def _wait_up(self, wait_for: list[tuple[str, str]]) -> None:
        deadline = time.monotonic() + self.timeout_s
        pending = list(wait_for)
        while True:
            for label, proc in self.processes.items():
                if proc.poll() is not None:
                    raise RuntimeError(
                        f"node {label!r} exited with code {proc.returncode} during start-up:\n{self.log_tail(label)}"
                    )
            pending = [(label, t) for label, t in pending if self.node.count_publishers(t) == 0]
            if not pending:
                return
            if time.monotonic() > deadline:
                tails = "\n".join(f"--- {label}:\n{self.log_tail(label)}" for label in self.processes)
                raise WaitTimeout(
                    f"bring-up timed out after {self.timeout_s:.1f}s; no publisher yet on {pending}\n{tails}"
                )
            time.sleep(0.05)

    def log_tail(self, label: str, n_chars: int = 3000) -> str:
        path = self.logs.get(label)
        if path is None or not path.exists():
            return "(no log)"
        return path.read_bytes()[-n_chars:].decode(errors="replace")

    def stop(self) -> None:
        """Shut everything down (idempotent): children get SIGINT, then SIGKILL after ``stop_timeout_s``."""
        import rclpy

        self._stopping = True
        for label, proc in list(self.processes.items()):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + self.stop_timeout_s
        for label, proc in list(self.processes.items()):
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5.0)
        if self.executor is not None:
            self.executor.shutdown(timeout_sec=2.0)
        for node in self.nodes.values():
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001 - teardown continues with the others
                pass
        self.nodes.clear()
        if self.node is not None:
            try:
                self.node.destroy_node()
            except Exception:  # noqa: BLE001
                pass
            self.node = None
        if self._own_context and self.context is not None and self.context.ok():
            rclpy.shutdown(context=self.context)
        if self._spin_thread is not None:
            self._spin_thread.join(timeout=5.0)
            self._spin_thread = None
        self.executor = None

    def returncodes(self) -> dict[str, int | None]:
        return {label: p.returncode for label, p in self.processes.items()}

    # ------------------------------------------------------------------ helpers for tests and scripts
    def get(self, label: str):
        """The in-process node (thread mode) by its label (NodeSpec.name or kind)."""
        return self.nodes[label]

    def wait_for_message(self, topic: str, msg_type, timeout_s: float = 10.0, qos=10, predicate=None):
        """The first message on ``topic`` (satisfying ``predicate``), within ``timeout_s``; raises WaitTimeout."""
        got: list = []
        event = threading.Event()

        def cb(msg):
            if not event.is_set() and (predicate is None or predicate(msg)):
                got.append(msg)
                event.set()

        sub = self.node.create_subscription(msg_type, topic, cb, qos)
        try:
            if not event.wait(timeout_s):
                raise WaitTimeout(f"no message on {topic} within {timeout_s:.1f}s")
            return got[0]
        finally:
            self.node.destroy_subscription(sub)

    def call(self, srv_type, name: str, request=None, timeout_s: float = 10.0):
        """Call a service and return its response; raises WaitTimeout if it is not there or does not answer."""
        client = self.node.create_client(srv_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout_s):
                raise WaitTimeout(f"service {name} not available within {timeout_s:.1f}s")
            future = client.call_async(request if request is not None else srv_type.Request())
            event = threading.Event()
            future.add_done_callback(lambda _f: event.set())
            if not event.wait(timeout_s):
                raise WaitTimeout(f"service {name} did not answer within {timeout_s:.1f}s")
            return future.result()
        finally:
            self.node.destroy_client(client)


def parse_container_nodes(text: str) -> list[NodeSpec]:
    """``"sim,ingest=my_ingest,policy"`` -> NodeSpecs (kind, optional ``=name``); ValueError quoting a bad entry."""
    specs = []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        kind, _, name = item.partition("=")
        specs.append(NodeSpec(kind.strip(), name=name.strip() or None))
    if not specs:
        raise ValueError(f"a container needs at least one node kind (e.g. 'sim,ingest,policy'), got {text!r}")
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise ValueError(f"container nodes must have distinct names, got {labels} from {text!r}")
    return specs


def _child_main(argv: list[str]) -> int:
    """``python -m vivla_ros.bringup <kind|module:Class> [--ros-args ...]``: run one node (process mode);
    ``python -m vivla_ros.bringup container sim,ingest,policy [--ros-args ...]``: several in one process."""
    usage = (
        "usage: python -m vivla_ros.bringup <kind|module:Class> [--ros-args ...]\n"
        "       python -m vivla_ros.bringup container <kind[=name],...> [--ros-args ...]"
    )
    if not argv or argv[0].startswith("-"):
        print(usage, file=sys.stderr)
        return 2
    rest = argv[1:]
    ros = rest[rest.index("--ros-args") + 1 :] if "--ros-args" in rest else []
    if argv[0] == CONTAINER_LABEL:
        if not rest or rest[0].startswith("-"):
            print(usage, file=sys.stderr)
            return 2
        return run_container(parse_container_nodes(rest[0]), ros)
    return run_node(NodeSpec(argv[0]).resolve(), ros)


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
