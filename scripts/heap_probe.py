"""Two probes of the policy's memory, without DDS (session 14; docs/reliability.md, "The policy's heap").

``episodes``: the shipped token policy drives ``N`` closed-loop episodes in one process, cycling 3 tasks x 2 demo
layouts, and prints glibc's counters (``vivla_ros.heap.malloc_stats_mb``) and the RSS at each episode start, after
a collection and a trim. A flat ``in_use`` says the policy core (perception, network, IK, the agent's memory) keeps
nothing per episode.

``steptime``: the median ``predict_chunk`` time with glibc's mmap threshold at 4, 1 and 0.25 MB, interleaved in
rounds (a mapping costs page faults when it is touched: does the pin slow a step?).

    MUJOCO_GL=egl .venv/bin/python scripts/heap_probe.py episodes --episodes 40 --max-steps 60
    MUJOCO_GL=egl .venv/bin/python scripts/heap_probe.py steptime --rounds 6
"""

from __future__ import annotations

import argparse
import gc
import json
import time

import numpy as np
import psutil

from vivla_ros.heap import malloc_stats_mb, pin_mmap_threshold, release_free_heap

TASKS = ("touch_green_then_red", "touch_red", "push_red_to_blue")


def episodes(args) -> None:
    from sim_bridge.sim import FrankaSim
    from sim_bridge.tasks import get_task
    from vivla_ros.core.token_policy import TokenPolicy
    from vivla_ros.learning.rollout import RolloutConfig, make_demo, run_episode

    pin_mmap_threshold()
    policy = TokenPolicy()
    policy.warm_up()
    flows = {(t, s): policy.demo_flow(make_demo(t, s, "panda", 128)[0]) for t in TASKS for s in range(2)}
    cfg = RolloutConfig(image_size=128, depth=True, max_steps=args.max_steps)
    sim = None
    for k in range(args.episodes):
        task, s = list(flows)[k % len(flows)]
        gc.collect()
        release_free_heap()
        print(
            json.dumps(
                {
                    "episode": k,
                    "rss_mb": round(psutil.Process().memory_info().rss / 2**20, 1),
                    **(malloc_stats_mb() or {}),
                }
            ),
            flush=True,
        )
        policy.reset_episode()
        sim = sim or FrankaSim(get_task(task), 1000 + s)
        run_episode(policy, task, 1000 + s, flows[(task, s)], None, sim=sim, config=cfg)


def steptime(args) -> None:
    from sim_bridge.sim import FrankaSim
    from sim_bridge.tasks import get_task
    from vivla_ros.core.token_policy import TokenPolicy
    from vivla_ros.learning.rollout import make_demo, observation

    policy = TokenPolicy()
    policy.warm_up()
    flow = policy.demo_flow(make_demo(TASKS[0], 0, "panda", 128)[0])
    obs = observation(FrankaSim(get_task(TASKS[0]), 1000), 128, True)
    medians: dict[int, list[float]] = {}
    for _ in range(args.rounds):
        for threshold in (4 << 20, 1 << 20, 256 << 10):
            pin_mmap_threshold(threshold)
            release_free_heap()
            policy.reset_episode()
            times = []
            for _ in range(args.calls):
                t0 = time.perf_counter()
                policy.predict_chunk(flow, obs, None)
                times.append(time.perf_counter() - t0)
            medians.setdefault(threshold, []).append(float(np.median(times[5:])) * 1e3)
    for threshold, v in medians.items():
        print(
            json.dumps(
                {
                    "mmap_threshold": threshold,
                    "step_ms_per_round": [round(x, 2) for x in v],
                    "step_ms_median": round(float(np.median(v)), 2),
                }
            )
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="probe", required=True)
    e = sub.add_parser("episodes", help="glibc counters at each episode start of an in-process policy")
    e.add_argument("--episodes", type=int, default=40)
    e.add_argument("--max-steps", dest="max_steps", type=int, default=60, help="policy steps an episode may take")
    s = sub.add_parser("steptime", help="predict_chunk time at three mmap thresholds, interleaved")
    s.add_argument("--rounds", type=int, default=6)
    s.add_argument("--calls", type=int, default=40, help="calls per round and threshold (the first 5 not counted)")
    args = p.parse_args()
    (episodes if args.probe == "episodes" else steptime)(args)


if __name__ == "__main__":
    main()
