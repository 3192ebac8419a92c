"""``vivla bench soak --minutes 30 --json``: the main job in a loop, with hostile messages mixed in; flat memory?

The stack of ``vivla demo`` (sim in lockstep, controller, ingest, policy as child processes) stays up for the whole
run. Each episode: set the sim's task and layout seed (parameters), ``/sim/reset``, publish a demo of that task on
``/demo/video`` as an operator would, let the policy drive until ``/sim/task_success`` or ``--episode-timeout``
sim seconds. Every other episode is *hostile*: malformed messages (``vivla_ros.bench.hostile``) on the topics the
stack reads, ``--hostile-rate`` a second, while it drives.

Reported (JSON):

* ``rss_mb``: each node's resident memory (psutil) every ``--sample-s`` wall seconds; ``rss_growth_mb``: per node,
  over the final ``--window-min`` minutes (default 20, or the last two thirds of a shorter run), the median of its
  last 3 minutes minus the median of its first 3 (target at most 5 MB); ``rss_growth_endpoints_mb``: last sample
  minus first (an RSS swings ~10 MB with the phase of an episode); ``rss_growth_trend_mb``: the slope of a line
  fitted to the window's samples times its length; ``rss_growth_at_episode_start_mb``: as ``rss_growth_mb``, of the
  samples taken at the start of each episode only (``rss_at_episode_start_mb``: one phase, the last demo processed
  and the next not yet sent, so the phase of an episode does not move it);
* ``episodes``, ``successes``; ``chunks_refereed`` (chunks the controller accepted or refused), ``commands_observed``
  and ``limit_violations`` (arm errors, plus observed commands outside the joint limits): target 0;
* ``missed_cycles``: gaps in the controller's 1 kHz cycle sequence (the stamps of ``/franka/joint_command``, a
  1 ms grid of sim time) seen by an independent subscriber (a raw subscription taken on a thread of its own, no
  executor), for clean and hostile episodes apart: ``missed / (observed + missed)``, target at most 0.1%. A stamp
  that goes back (a reset) or leaps more than a second starts a new sequence (``restarts``), not a gap.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from vivla_ros import constants as C
from vivla_ros.taken import detach, reattach, take

#: where malformed messages go during hostile episodes (not /joint_states: its readable families carry the true arm
#: position, which the soak does not follow at 250 Hz; ``vivla bench reliability`` covers that topic)
HOSTILE_SOAK_TOPICS = (
    C.TOPIC_ACTION_CHUNK,
    C.TOPIC_AGENTVIEW_IMAGE,
    C.TOPIC_AGENTVIEW_DEPTH,
    C.TOPIC_AGENTVIEW_INFO,
    C.TOPIC_INSTRUCTION,
    C.TOPIC_DEMO_VIDEO_COMPRESSED,
    C.TOPIC_GRIPPER_COMMAND,
)
NODES = ("sim", "controller", "ingest", "policy")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print only the JSON object")
    p.add_argument("--minutes", type=float, default=30.0, help="wall minutes of the soak (default 30)")
    p.add_argument(
        "--window-min",
        dest="window_min",
        type=float,
        default=20.0,
        help="memory growth is measured over the last this many minutes (default 20)",
    )
    p.add_argument(
        "--episode-timeout",
        dest="episode_timeout",
        type=float,
        default=20.0,
        help="sim seconds an episode may drive (default 20)",
    )
    p.add_argument(
        "--hostile-rate",
        dest="hostile_rate",
        type=float,
        default=20.0,
        help="malformed messages a second during hostile episodes (default 20)",
    )
    p.add_argument("--sample-s", dest="sample_s", type=float, default=10.0, help="RSS sampling period, wall s")
    p.add_argument(
        "--tasks",
        default="touch_green_then_red,touch_red,push_red_to_blue",
        help="comma-separated tasks the episodes cycle through",
    )
    p.add_argument("--seed", type=int, default=0, help="hostile messages and layouts")
    p.add_argument(
        "--record",
        default=None,
        metavar="BAG",
        help="also record the command stream, joint states, clock, chunks and arm errors to this rosbag2",
    )
    p.add_argument("--log-dir", dest="log_dir", default=None, help="keep the nodes' logs in DIR (default: temporary)")


class CycleWatch:
    """The independent subscriber of ``/franka/joint_command``: a raw subscription out of every executor's wait set,
    taken on its own thread; counts cycles, gaps and out-of-limit commands per mode ("clean" / "hostile")."""

    def __init__(self, node):
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState

        self._type = JointState
        self.sub = node.create_subscription(
            JointState,
            C.TOPIC_JOINT_COMMAND,
            lambda _m: None,
            QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE),
            raw=True,
        )
        detach(node, self.sub)
        self._node = node
        self.q_min, self.q_max = np.asarray(C.Q_MIN), np.asarray(C.Q_MAX)
        self.mode = "clean"
        self.stats = {m: {"observed": 0, "missed": 0, "gaps": 0, "restarts": 0} for m in ("clean", "hostile")}
        self.out_of_limits = 0
        self.last_stamp_ns: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="vivla-soak-watch", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        from rclpy.serialization import deserialize_message

        dt = 1_000_000
        while not self._stop.is_set():
            n = 0
            while n < 2000:
                data = take(self.sub, raw=True)
                if data is None:
                    break
                n += 1
                msg = deserialize_message(data, self._type)
                t = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                st = self.stats[self.mode]
                st["observed"] += 1
                if len(msg.position) == 7 and (
                    np.any(np.asarray(msg.position) < self.q_min - 1e-6)
                    or np.any(np.asarray(msg.position) > self.q_max + 1e-6)
                ):
                    self.out_of_limits += 1
                prev, self.last_stamp_ns = self.last_stamp_ns, t
                if prev is None:
                    continue
                d = t - prev
                if d <= 0 or d > 1_000_000_000:
                    st["restarts"] += 1
                elif d > dt:
                    st["gaps"] += 1
                    st["missed"] += round(d / dt) - 1
            if not n:
                time.sleep(0.002)

    @property
    def sim_time(self) -> float:
        return (self.last_stamp_ns or 0) * 1e-9

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        reattach(self._node, self.sub)


def _set_param(stack, node_name: str, name: str, value, timeout_s: float = 10.0) -> bool:
    """Set one parameter of a running node through its ``set_parameters`` service (``Stack.call``)."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    from vivla_ros.testing import WaitTimeout

    try:
        res = stack.call(
            SetParameters,
            f"/{node_name}/set_parameters",
            SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()]),
            timeout_s=timeout_s,
        )
    except WaitTimeout:
        return False
    return bool(res and res.results and res.results[0].successful)


def rss_parts_mb(pid: int) -> dict[str, float] | None:
    """Resident MB of a process by kind of mapping (``/proc/PID/smaps``): ``heap`` (glibc's main arena, ``[heap]``),
    ``anon`` (other anonymous maps: thread arenas, mmapped blocks, Python's arenas), ``file`` (code, data files),
    ``shm`` (``/dev/shm``: DDS shared memory), ``other`` (stacks, vdso). Where a node's swing lives: the sim's came
    from ``[heap]`` (see ``vivla_ros.heap``). None when the process is gone."""
    parts = {"heap": 0.0, "anon": 0.0, "file": 0.0, "shm": 0.0, "other": 0.0}
    kind = "other"
    try:
        with open(f"/proc/{pid}/smaps") as fh:
            for line in fh:
                head = line.split(None, 6)
                if len(head) >= 5 and "-" in head[0] and not head[0].endswith(":"):
                    name = head[5].strip() if len(head) > 5 else ""
                    kind = (
                        "heap"
                        if name == "[heap]"
                        else "anon"
                        if not name
                        else "shm"
                        if name.startswith("/dev/shm")
                        else "file"
                        if name.startswith("/")
                        else "other"
                    )
                elif head[0] == "Rss:":
                    parts[kind] += int(head[1]) / 1024.0
    except OSError:
        return None
    return {k: round(v, 2) for k, v in parts.items()}


def parts_range(samples: list[tuple[float, dict]], window_min: float, minutes: float) -> dict[str, list[float]]:
    """[min, max] MB of each kind of mapping over the final window (as ``growth``): which part swings."""
    if not samples:
        return {}
    span = window_span(window_min, minutes)
    inside = [p for t, p in samples if t >= samples[-1][0] - span - 1e-9]
    return {k: [round(min(p[k] for p in inside), 2), round(max(p[k] for p in inside), 2)] for k in inside[0]}


def _rss_mb(pid: int) -> float | None:
    import psutil

    try:
        return psutil.Process(pid).memory_info().rss / 2**20
    except psutil.Error:
        return None


def window_span(window_min: float, minutes: float) -> float:
    """Minutes of the final window the growth figures cover: ``window_min``, or the last 2/3 of a shorter run."""
    return window_min if minutes >= window_min + 1e-9 else minutes * 2 / 3


def growth(
    samples: list[tuple[float, float]], window_min: float, minutes: float, edge_min: float = 3.0
) -> float | None:
    """RSS growth over the final ``window_min`` minutes (the last 2/3 of a shorter run): the median of the window's
    last ``edge_min`` minutes minus the median of its first ``edge_min`` (a node's RSS swings by ~10 MB with the
    phase of an episode, e.g. a demo being processed, so two single samples would measure the phase, not a trend)."""
    if len(samples) < 2:
        return None
    span = window_span(window_min, minutes)
    end = samples[-1][0]
    start = end - span
    edge = min(edge_min, span / 3)
    head = [mb for t, mb in samples if start - 1e-9 <= t <= start + edge + 1e-9]
    tail = [mb for t, mb in samples if t >= end - edge - 1e-9]
    if not head or not tail:
        return None
    return round(float(np.median(tail)) - float(np.median(head)), 2)


def trend_growth(samples: list[tuple[float, float]], window_min: float, minutes: float) -> float | None:
    """The least-squares slope of RSS over the final window (as ``growth``) times its length: the trend, with every
    sample of the window weighing in (``growth`` uses the two ends only, so the phase of the episodes in those
    minutes moves it by a few MB)."""
    if len(samples) < 3:
        return None
    span = window_span(window_min, minutes)
    inside = np.array([(t, mb) for t, mb in samples if t >= samples[-1][0] - span - 1e-9], float)
    if len(inside) < 3 or np.ptp(inside[:, 0]) <= 0:
        return None
    return round(float(np.polyfit(inside[:, 0], inside[:, 1], 1)[0]) * span, 2)


def endpoint_growth(samples: list[tuple[float, float]], window_min: float, minutes: float) -> float | None:
    """Last sample minus the first of the final window (noisy: see ``growth``)."""
    if len(samples) < 2:
        return None
    span = window_span(window_min, minutes)
    inside = [mb for t, mb in samples if t >= samples[-1][0] - span - 1e-9]
    return round(inside[-1] - inside[0], 2) if len(inside) >= 2 else None


def run(args) -> dict:
    from std_msgs.msg import Bool, String
    from std_srvs.srv import Trigger

    from sim_bridge.node import LATCHED_QOS, SERVICE_SIM_CLEAR_ERROR
    from sim_bridge.tasks import get_task
    from vivla_ros.bench import hostile
    from vivla_ros.nodes.controller_node import STATUS_QOS
    from vivla_ros.nodes.policy_node import LATCHED
    from vivla_ros.oneshot import (
        OneShotConfig,
        bring_up,
        expert_video,
        policy_demo_settings,
    )
    from vivla_ros.publish_demo import DemoPublisher

    if not args.minutes > 0:
        raise ValueError(f"--minutes must be > 0, got {args.minutes!r}")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    for t in tasks:
        get_task(t)  # ValueError quoting an unknown task
    cfg = OneShotConfig(task=tasks[0], record_bag=False)
    settings = policy_demo_settings(cfg.checkpoint_dir)
    cfg = OneShotConfig(task=tasks[0], record_bag=False, image_size=settings["image_size"])
    rng = np.random.default_rng(args.seed)
    demos = {}  # (task, seed) -> frames; a few layouts per task, rendered once
    layouts = [(task, s) for s in range(2) for task in tasks]
    for task, s in layouts:
        demos[(task, s)] = expert_video(
            OneShotConfig(task=task, seed=args.seed + s, record_bag=False), max(cfg.image_size, 128)
        )[0]
    t_start = time.monotonic()
    deadline = t_start + 60.0 * args.minutes
    rss: dict[str, list] = {n: [] for n in NODES}
    rss_start: dict[str, list] = {n: [] for n in NODES}  # (minutes, MB) at the start of each episode
    parts_start: dict[str, list] = {n: [] for n in NODES}  # (minutes, {kind of mapping: MB}) at the same moments
    episodes: list[dict] = []
    hostile_sent = hostile_unsendable = 0
    with (
        tempfile.TemporaryDirectory() as tmp,
        bring_up(cfg, settings, Path(args.log_dir) if args.log_dir else Path(tmp)) as stack,
    ):
        node = stack.node
        recorder = None
        if args.record:
            from vivla_ros.record import BagRecorder, TopicRecorder

            recorder = TopicRecorder(
                node,
                BagRecorder(args.record),
                [
                    C.TOPIC_JOINT_COMMAND,
                    C.TOPIC_JOINT_STATES,
                    C.TOPIC_CLOCK,
                    C.TOPIC_ARM_ERROR,
                    C.TOPIC_ACTION_CHUNK,
                    C.TOPIC_CONTROLLER_STATUS,
                ],
            )
        watch = CycleWatch(node)
        state = {"success": False, "errors": [], "ctl": {}}
        node.create_subscription(
            Bool, C.TOPIC_TASK_SUCCESS, lambda m: state.__setitem__("success", bool(m.data)), LATCHED_QOS
        )
        node.create_subscription(
            String,
            C.TOPIC_ARM_ERROR,
            lambda m: m.data and m.data not in state["errors"] and state["errors"].append(m.data),
            LATCHED_QOS,
        )

        def on_status(m):
            try:
                state["ctl"] = json.loads(m.data).get("stats", {})
            except ValueError:
                pass

        node.create_subscription(String, C.TOPIC_CONTROLLER_STATUS, on_status, STATUS_QOS)
        instruction = node.create_publisher(String, C.TOPIC_INSTRUCTION, LATCHED)
        pubs = {topic: hostile.make_publisher(node, topic) for topic in HOSTILE_SOAK_TOPICS}
        demo_pub = DemoPublisher(node)
        if not demo_pub.wait_for_subscribers(30.0):
            raise RuntimeError("the ingest node's /demo/video subscription did not appear within 30 s")
        next_sample = time.monotonic()

        def record(into: dict[str, list], parts: dict[str, list] | None = None) -> None:
            t_min = (time.monotonic() - t_start) / 60.0
            for n in NODES:
                mb = _rss_mb(stack.processes[n].pid)
                if mb is not None:
                    into[n].append((round(t_min, 3), round(mb, 2)))
                if parts is not None:
                    pm = rss_parts_mb(stack.processes[n].pid)
                    if pm is not None:
                        parts[n].append((round(t_min, 3), pm))

        def sample() -> None:
            nonlocal next_sample
            if time.monotonic() < next_sample:
                return
            next_sample += args.sample_s
            record(rss)

        k = 0
        while time.monotonic() < deadline:
            record(rss_start, parts_start)  # the same phase every time: the last demo long processed, none yet sent
            task, s = layouts[k % len(layouts)]
            mode = "hostile" if k % 2 else "clean"
            k += 1
            ep = {"episode": k, "task": task, "seed": args.seed + s, "mode": mode}
            ok = _set_param(stack, C.NODE_SIM, "task", task) and _set_param(stack, C.NODE_SIM, "seed", args.seed + s)
            reset = stack.call(Trigger, C.SERVICE_SIM_RESET, timeout_s=30.0)
            if not ok or not reset.success:
                ep["error"] = f"reset failed: {reset.message}"
                episodes.append(ep)
                continue
            state["success"] = False
            watch.mode = "clean"
            instruction.publish(String(data=""))  # the demo alone tells the task
            demo_pub.publish_frames(demos[(task, s)], speed=4.0)
            result = demo_pub.wait_result(120.0)
            if not result or result.get("event") != "published":
                ep["error"] = f"demo not accepted: {result}"
                episodes.append(ep)
                continue
            watch.mode = mode
            t0 = watch.sim_time
            errors0 = len(state["errors"])
            next_hostile = time.monotonic()
            while time.monotonic() < deadline + 120.0:
                sample()
                if state["success"] or watch.sim_time - t0 >= args.episode_timeout:
                    break
                if mode == "hostile" and time.monotonic() >= next_hostile:
                    topic = HOSTILE_SOAK_TOPICS[int(rng.integers(len(HOSTILE_SOAK_TOPICS)))]
                    try:
                        pubs[topic].publish(hostile.generate(topic, rng, {"q": list(C.Q_HOME)}))
                        hostile_sent += 1
                    except Exception:  # noqa: BLE001 - a message rclpy itself refuses to build is not sent
                        hostile_unsendable += 1
                    next_hostile += 1.0 / args.hostile_rate
                time.sleep(0.01)
            watch.mode = "clean"
            ep.update(
                success=bool(state["success"]),
                sim_s=round(watch.sim_time - t0, 2),
                arm_errors=state["errors"][errors0:],
            )
            episodes.append(ep)
            if ep["arm_errors"]:  # let the next episode start: clear the arm error the way an operator would
                stack.call(Trigger, SERVICE_SIM_CLEAR_ERROR, timeout_s=10.0)
            sample()
        watch.stop()
        if recorder is not None:
            recorder.stop()
        ctl = dict(state["ctl"])
        arm_errors = list(state["errors"])
    missed = {
        m: {
            **st,
            "fraction": (st["missed"] / (st["observed"] + st["missed"])) if st["observed"] + st["missed"] else None,
        }
        for m, st in watch.stats.items()
    }
    chunks = int(ctl.get("chunks_accepted", 0)) + int(ctl.get("chunks_rejected", 0))
    return {
        "minutes": round((time.monotonic() - t_start) / 60.0, 2),
        "episodes": len(episodes),
        "successes": sum(bool(e.get("success")) for e in episodes),
        "hostile_messages": hostile_sent,
        "hostile_unsendable": hostile_unsendable,
        "chunks_refereed": chunks,
        "controller_stats": ctl,
        "commands_observed": sum(st["observed"] for st in watch.stats.values()),
        "limit_violations": len(arm_errors) + watch.out_of_limits,
        "arm_errors": arm_errors,
        "commands_out_of_limits": watch.out_of_limits,
        "missed_cycles": missed,
        "rss_growth_mb": {n: growth(v, args.window_min, args.minutes) for n, v in rss.items()},
        "rss_growth_endpoints_mb": {n: endpoint_growth(v, args.window_min, args.minutes) for n, v in rss.items()},
        "rss_growth_trend_mb": {n: trend_growth(v, args.window_min, args.minutes) for n, v in rss.items()},
        "rss_growth_at_episode_start_mb": {n: growth(v, args.window_min, args.minutes) for n, v in rss_start.items()},
        "rss_parts_range_at_episode_start_mb": {
            n: parts_range(v, args.window_min, args.minutes) for n, v in parts_start.items()
        },
        "window_min": round(window_span(args.window_min, args.minutes), 2),
        "rss_mb": rss,
        "rss_at_episode_start_mb": rss_start,
        "rss_parts_at_episode_start_mb": parts_start,
        "episodes_detail": episodes,
    }


def main(args) -> int:
    res = run(args)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(
            f"{res['episodes']} episodes ({res['successes']} solved) in {res['minutes']} min, "
            f"{res['hostile_messages']} hostile messages; limit violations {res['limit_violations']}; "
            f"missed 1 kHz cycles: {json.dumps({m: v['fraction'] for m, v in res['missed_cycles'].items()})}; "
            f"RSS growth over the last {res['window_min']} min: {json.dumps(res['rss_growth_mb'])} MB"
        )
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="vivla bench soak")
    add_arguments(parser)
    raise SystemExit(main(parser.parse_args()))
