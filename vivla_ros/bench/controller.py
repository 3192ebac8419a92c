"""``vivla bench controller --json``: chunk execution, side by side on the same seeded chunk streams.

Three executors turn the same action-chunk streams into a 1 kHz joint command stream:

* ``ruckig``: this controller's ``ChunkExecutor`` (Ruckig online trajectory generation, scaled limits);
* ``naive``: jump to the newest chunk, linear interpolation between its waypoints at 1 kHz, hold the last;
* ``lerobot_merge``: LeRobot async inference's aggregation, overlapping timesteps of the queued and the new
  chunk merged as 0.3 old + 0.7 new, one action per policy tick, zero-order hold up to 1 kHz.

Streams (seeded): a smooth random reference motion sampled by a 20 Hz "policy" that sends a 10-point chunk
(0.5 s) every 0.2 s, with per-chunk inconsistency noise; scenario ``jumps`` adds large offsets between
consecutive chunks (0.2-0.5 rad), ``late`` stamps chunks 50-150 ms before they arrive (their first points are
already past). Metrics of each commanded stream, from finite differences at 1 kHz against the *unscaled*
Franka limits: ``violations`` (1 ms samples over a velocity, acceleration or jerk limit, summed over the three),
``max_jerk`` (rad/s^3), ``tracking_rms`` (rad, against the newest chunk's linear interpolation, i.e. what the
chunks asked for; ``naive`` executes exactly that, so its value is 0 by construction),
``tracking_rms_reference`` (rad, against the smooth motion the chunks were sampled from);
for ``ruckig`` also the per-cycle compute time ``cycle_us_p50`` / ``cycle_us_p99`` of ``update``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from vivla_ros import constants as C
from vivla_ros.core.smoothing import Chunk, ChunkExecutor, ExecutorConfig

DT = C.CONTROL_PERIOD_S
NDOF = 7
VMAX, AMAX, JMAX = np.array(C.DQ_MAX), np.array(C.DDQ_MAX), np.array(C.DDDQ_MAX)
SCENARIOS = ("nominal", "jumps", "late")


@dataclass
class BenchConfig:
    """Chunk-stream generator and executor settings."""

    #: streams per scenario
    streams: int = 4
    #: s of commands per stream
    duration_s: float = 4.0
    #: Hz of the policy's action grid (spacing of chunk points)
    policy_fps: float = 20.0
    #: points per chunk
    chunk_size: int = 10
    #: s between chunk arrivals
    chunk_period_s: float = 0.2
    #: rad, amplitude of the smooth reference motion per joint
    amplitude: float = 0.35
    #: rad, per-chunk inconsistency noise (std of a constant offset per chunk)
    chunk_noise: float = 0.01
    #: rad, range of the adversarial offsets in scenario "jumps"
    jump_range: tuple[float, float] = (0.2, 0.5)
    #: s, range of the arrival delay in scenario "late"
    late_range: tuple[float, float] = (0.05, 0.15)
    #: ChunkExecutor safety factor (fraction of the Franka limits)
    safety_factor: float = 0.5
    #: base seed
    seed: int = 0

    def __post_init__(self) -> None:
        if self.streams < 1 or not self.duration_s > 0.5:
            raise ValueError(f"need streams >= 1 and duration_s > 0.5, got {self.streams!r}, {self.duration_s!r}")
        if not (self.policy_fps > 0 and self.chunk_size >= 1 and self.chunk_period_s > 0):
            raise ValueError(
                f"bad chunk timing: fps={self.policy_fps!r} size={self.chunk_size!r} period={self.chunk_period_s!r}"
            )
        if not 0 < self.safety_factor <= 1:
            raise ValueError(f"safety_factor must lie in (0, 1], got {self.safety_factor!r}")


# ---------------------------------------------------------------- streams


@dataclass
class Stream:
    arrivals: list  # s, arrival time of each chunk
    chunks: list  # Chunk per arrival (absolute stamp, times relative to it)
    ticks: list  # per chunk: policy-grid timestep index of each point (for the LeRobot merge)
    reference: callable  # t [T] -> [T, 7] the smooth motion the chunks were sampled from
    q0: np.ndarray


def make_stream(cfg: BenchConfig, scenario: str, seed: int) -> Stream:
    rng = np.random.default_rng(seed)
    q0 = np.array(C.Q_HOME)
    freqs = rng.uniform(0.15, 0.6, (3, NDOF))  # Hz
    phases = rng.uniform(0, 2 * np.pi, (3, NDOF))
    amps = cfg.amplitude * rng.uniform(0.3, 1.0, (3, NDOF)) / 3

    def reference(t):
        t = np.atleast_1d(np.asarray(t, float))[:, None, None]  # [T, 1, 1]
        s = np.sum(amps * (np.sin(2 * np.pi * freqs * t + phases) - np.sin(phases)), axis=1)  # [T, 7]
        return q0 + s

    dt_pt = 1.0 / cfg.policy_fps
    arrivals, chunks, ticks = [], [], []
    t_arr = 0.0
    while t_arr < cfg.duration_s - cfg.chunk_period_s:
        delay = rng.uniform(*cfg.late_range) if scenario == "late" else rng.uniform(0.0, 0.01)
        stamp = t_arr - delay
        k0 = int(math.floor(stamp / dt_pt)) + 1  # first policy tick after the observation
        k = k0 + np.arange(cfg.chunk_size)
        t_abs = k * dt_pt
        pos = reference(t_abs) + rng.normal(0, cfg.chunk_noise, NDOF)
        if scenario == "jumps" and len(chunks) % 2 == 1:
            direction = rng.normal(size=NDOF)
            pos = pos + rng.uniform(*cfg.jump_range) * direction / np.linalg.norm(direction)
        pos = np.clip(pos, np.array(C.Q_MIN) + 0.05, np.array(C.Q_MAX) - 0.05)
        arrivals.append(t_arr)
        chunks.append(Chunk(stamp=stamp, times=t_abs - stamp, positions=pos, chunk_id=len(chunks)))
        ticks.append(k)
        t_arr += cfg.chunk_period_s
    return Stream(arrivals, chunks, ticks, reference, q0)


# ---------------------------------------------------------------- executors


def run_ruckig(stream: Stream, cfg: BenchConfig, steps: int):
    ex = ChunkExecutor(ExecutorConfig(safety_factor=cfg.safety_factor, watchdog_timeout_s=0.0))
    ex.reset(stream.q0, 0.0)
    Q = np.empty((steps, NDOF))
    cyc = np.empty(steps)
    nxt = 0
    perf = time.perf_counter_ns
    for i in range(steps):
        now = i * DT
        while nxt < len(stream.arrivals) and stream.arrivals[nxt] <= now:
            ex.set_chunk(stream.chunks[nxt], now)
            nxt += 1
        t0 = perf()
        q, _ = ex.update(now)
        cyc[i] = perf() - t0
        Q[i] = q
    return Q, cyc / 1e3


def _interp_chunk(ch: Chunk, t: float) -> np.ndarray:
    ta = ch.stamp + ch.times
    if t <= ta[0]:
        return ch.positions[0]
    if t >= ta[-1]:
        return ch.positions[-1]
    j = int(np.searchsorted(ta, t)) - 1
    w = (t - ta[j]) / (ta[j + 1] - ta[j])
    return (1 - w) * ch.positions[j] + w * ch.positions[j + 1]


def _newest_chunk_target(stream: Stream, steps: int) -> np.ndarray:
    """What the chunks asked for: the newest arrived chunk's linear interpolation (start pose before any)."""
    R = np.empty((steps, NDOF))
    nxt, cur = 0, None
    for i in range(steps):
        now = i * DT
        while nxt < len(stream.arrivals) and stream.arrivals[nxt] <= now:
            cur = stream.chunks[nxt]
            nxt += 1
        R[i] = stream.q0 if cur is None else _interp_chunk(cur, now)
    return R


def run_naive(stream: Stream, steps: int) -> np.ndarray:
    """Jump to the newest chunk at once; linear interpolation between its waypoints at 1 kHz."""
    return _newest_chunk_target(stream, steps)


def run_lerobot_merge(stream: Stream, cfg: BenchConfig, steps: int) -> np.ndarray:
    """LeRobot async inference: per-timestep queue, overlap = 0.3 old + 0.7 new, one action per policy tick."""
    dt_pt = 1.0 / cfg.policy_fps
    queue: dict[int, np.ndarray] = {}
    Q = np.empty((steps, NDOF))
    held = stream.q0.copy()
    last_tick = -1
    nxt = 0
    for i in range(steps):
        now = i * DT
        while nxt < len(stream.arrivals) and stream.arrivals[nxt] <= now:
            for k, a in zip(stream.ticks[nxt], stream.chunks[nxt].positions):
                if k <= last_tick:
                    continue  # that timestep has been executed already
                queue[k] = 0.3 * queue[k] + 0.7 * a if k in queue else a.copy()
            nxt += 1
        tick = int(math.floor(now / dt_pt + 1e-9))
        if tick != last_tick:
            last_tick = tick
            if tick in queue:
                held = queue.pop(tick)
            for k in [k for k in queue if k < tick]:
                queue.pop(k)
        Q[i] = held
    return Q


# ---------------------------------------------------------------- metrics


def stream_metrics(Q: np.ndarray, target: np.ndarray, reference: np.ndarray, q0: np.ndarray) -> dict:
    Qp = np.vstack([np.tile(q0, (3, 1)), Q])  # at rest before the stream
    v = np.diff(Qp, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    j = np.diff(a, axis=0) / DT
    eps = 1 + 1e-6
    vv = int(np.count_nonzero(np.any(np.abs(v) > VMAX * eps, axis=1)))
    av = int(np.count_nonzero(np.any(np.abs(a) > AMAX * eps, axis=1)))
    jv = int(np.count_nonzero(np.any(np.abs(j) > JMAX * eps, axis=1)))
    return {
        "violations": vv + av + jv,
        "violations_velocity": vv,
        "violations_acceleration": av,
        "violations_jerk": jv,
        "max_velocity": float(np.max(np.abs(v))),
        "max_acceleration": float(np.max(np.abs(a))),
        "max_jerk": float(np.max(np.abs(j))),
        "max_jerk_over_limit": float(np.max(np.abs(j) / JMAX)),
        "tracking_rms": float(np.sqrt(np.mean((Q - target) ** 2))),
        "tracking_rms_reference": float(np.sqrt(np.mean((Q - reference) ** 2))),
    }


def _merge(parts: list[dict]) -> dict:
    out = {}
    for key in parts[0]:
        vals = [p[key] for p in parts]
        if key.startswith("violations"):
            out[key] = int(sum(vals))
        elif key.startswith("max_"):
            out[key] = float(max(vals))
        elif key.startswith("tracking_rms"):
            out[key] = float(math.sqrt(np.mean(np.square(vals))))
    return out


def run_bench(cfg: BenchConfig) -> dict:
    steps = int(round(cfg.duration_s / DT))
    per: dict[str, dict[str, list]] = {s: {"ruckig": [], "naive": [], "lerobot_merge": []} for s in SCENARIOS}
    cycles = []
    for si, scenario in enumerate(SCENARIOS):
        for k in range(cfg.streams):
            stream = make_stream(cfg, scenario, cfg.seed + 1000 * si + k)
            t = np.arange(steps) * DT
            target = _newest_chunk_target(stream, steps)
            ref = stream.reference(t)
            Qr, cyc = run_ruckig(stream, cfg, steps)
            cycles.append(cyc)
            per[scenario]["ruckig"].append(stream_metrics(Qr, target, ref, stream.q0))
            per[scenario]["naive"].append(stream_metrics(run_naive(stream, steps), target, ref, stream.q0))
            per[scenario]["lerobot_merge"].append(
                stream_metrics(run_lerobot_merge(stream, cfg, steps), target, ref, stream.q0)
            )
    result: dict = {}
    for method in ("ruckig", "naive", "lerobot_merge"):
        result[method] = _merge([m for s in SCENARIOS for m in per[s][method]])
    cyc = np.concatenate(cycles)
    result["ruckig"]["cycle_us_p50"] = float(np.percentile(cyc, 50))
    result["ruckig"]["cycle_us_p99"] = float(np.percentile(cyc, 99))
    result["ruckig"]["cycle_us_max"] = float(np.max(cyc))
    r = result["ruckig"]
    for other in ("naive", "lerobot_merge"):
        o = result[other]
        result[f"max_jerk_ratio_{other}_over_ruckig"] = o["max_jerk"] / max(r["max_jerk"], 1e-12)
        result[f"violations_{other}_minus_ruckig"] = o["violations"] - r["violations"]
        result[f"tracking_rms_ratio_{other}_over_ruckig"] = o["tracking_rms"] / max(r["tracking_rms"], 1e-12)
    result["scenarios"] = {s: {m: _merge(v) for m, v in per[s].items()} for s in SCENARIOS}
    result["config"] = asdict(cfg)
    result["limits"] = "unscaled Franka limits (constants.DQ_MAX / DDQ_MAX / DDDQ_MAX), finite differences at 1 kHz"
    result["cycles"] = int(cyc.size)
    return result


# ---------------------------------------------------------------- CLI


def add_arguments(parser) -> None:
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.add_argument("--streams", type=int, default=BenchConfig.streams, help="streams per scenario")
    parser.add_argument("--duration", type=float, default=BenchConfig.duration_s, help="s per stream")
    parser.add_argument(
        "--safety-factor",
        type=float,
        default=BenchConfig.safety_factor,
        help="ChunkExecutor fraction of the Franka limits",
    )
    parser.add_argument("--seed", type=int, default=0)


def main(args) -> int:
    cfg = BenchConfig(streams=args.streams, duration_s=args.duration, safety_factor=args.safety_factor, seed=args.seed)
    res = run_bench(cfg)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for m in ("ruckig", "naive", "lerobot_merge"):
            r = res[m]
            extra = f"  cycle p50 {r['cycle_us_p50']:.1f} us p99 {r['cycle_us_p99']:.1f} us" if m == "ruckig" else ""
            print(
                f"{m:14s} violations {r['violations']:6d}  max_jerk {r['max_jerk']:12.1f}  "
                f"tracking_rms {r['tracking_rms']:.4f}{extra}"
            )
        print(
            f"max jerk ratio naive/ruckig {res['max_jerk_ratio_naive_over_ruckig']:.1f}, "
            f"lerobot/ruckig {res['max_jerk_ratio_lerobot_merge_over_ruckig']:.1f}"
        )
    return 0
