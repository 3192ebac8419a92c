"""``vivla bench policy --json``: ViVLA policy latency (tiny config), parallel vs KV-cached autoregressive decoding.

Measured in one run on this machine (imports only ``models``):

* ``chunk_ms_p50`` / ``chunk_ms_p99``: one ``ViVLAPolicy.predict_chunk`` (demo encoding cached, as in the node's
  steady state; block lengths fixed to the nominal ones: demo T' x l_z, agent l_z, k); ``chunk_ms_p50_uncached_demo``
  with the demo re-encoded each call;
* timings of the two decodings are interleaved (a, b, a, b, ...) so load on a shared CPU hits both alike;
* ``parallel_vs_ar_n8`` / ``parallel_vs_ar_n16``: for models with chunk size n (same seed, same weights used both
  ways), decoding the robot-action block after the same cached prefix: parallel = one forward pass of
  [START_ACT_n, n queries]; autoregressive = the same n+1 tokens one at a time with the KV cache.
  ``speedup`` = ar_ms / parallel_ms (medians).
* ``token_policy`` (policy v2, ``--token-checkpoint``, default the shipped one): one ``TokenPolicy.predict_chunk``
  on a real 128 px sim frame + depth (the learned segmenter's tokens, the agent memory, one parallel pass of
  ``TokenViVLA``, IK of the 8 chunk points), and its parts: ``perception_ms``, ``model_ms`` (the network alone),
  ``ik_ms``. The demo's flow is cached, as in the node.
"""

from __future__ import annotations

import argparse
import json
import platform
import time


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print only the JSON object")
    p.add_argument("--repeats", type=int, default=50, help="timed calls per measurement")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--token-checkpoint",
        default=None,
        help="token policy checkpoint (default models/checkpoints/token_policy); 'none' skips it",
    )


def _pct(xs: list[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(xs), q))


def _time(fn, repeats: int, warmup: int, sync) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        sync()
        t = time.perf_counter()
        fn()
        sync()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def _time_pair(fa, fb, repeats: int, warmup: int, sync) -> tuple[list[float], list[float]]:
    """Interleaved timing of two functions (a, b, a, b, ...) so drift of a shared CPU hits both alike."""
    for _ in range(warmup):
        fa()
        fb()
    ta, tb = [], []
    for _ in range(repeats):
        for f, acc in ((fa, ta), (fb, tb)):
            sync()
            t = time.perf_counter()
            f()
            sync()
            acc.append((time.perf_counter() - t) * 1e3)
    return ta, tb


def main(args) -> int:
    import numpy as np
    import torch

    from models.policy.config import ViVLAConfig
    from models.policy.data import collate, to_model
    from models.policy.inference import ViVLAPolicy
    from models.policy.model import ViVLA
    from models.policy.synthetic import SyntheticConfig, SyntheticPairs

    torch.set_num_threads(max(1, args.threads))
    dev = torch.device(args.device)
    sync = (lambda: torch.cuda.synchronize()) if dev.type == "cuda" else (lambda: None)
    res: dict = {
        "device": str(dev),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "repeats": args.repeats,
    }

    # ---------------------------------------------------------------- one chunk through the public API
    torch.manual_seed(args.seed)
    cfg = ViVLAConfig.tiny()
    policy = ViVLAPolicy(ViVLA(cfg), dev)
    sc = SyntheticConfig(num_samples=1, img_size=cfg.vision.img_size, chunk_size=cfg.chunk_size, seed=args.seed)
    s = SyntheticPairs(sc)[0]
    obs = {"agentview": s["agent_agentview"], "wrist": s["agent_wrist"], "joint_positions": s["proprio"]}
    counts = {
        "demo_lat": int(np.prod(s["demo_latents"].shape)),
        "agent_lat": cfg.num_latent_tokens,
        "act": cfg.chunk_size,
    }
    cached = _time(
        lambda: policy.predict_chunk(s["demo_frames"], obs, "push the block", counts=counts),
        args.repeats,
        args.warmup,
        sync,
    )

    def uncached():
        policy.clear_cache()
        policy.predict_chunk(s["demo_frames"], obs, "push the block", counts=counts)

    unc = _time(uncached, max(5, args.repeats // 2), 2, sync)
    res.update(
        chunk_ms_p50=_pct(cached, 50),
        chunk_ms_p99=_pct(cached, 99),
        chunk_ms_p50_uncached_demo=_pct(unc, 50),
        demo_frames=int(s["demo_frames"].shape[0]),
        tokens=counts,
    )

    # ---------------------------------------------------------------- parallel vs autoregressive, same model
    for n in (8, 16):
        torch.manual_seed(args.seed)
        model = ViVLA(ViVLAConfig.tiny(chunk_size=n)).to(dev).eval()
        b = collate(
            [
                SyntheticPairs(
                    SyntheticConfig(num_samples=1, img_size=cfg.vision.img_size, chunk_size=n, seed=args.seed)
                )[0]
            ]
        )
        inp, _ = to_model(b, dev)
        with torch.inference_mode():
            st = model.prefill(inp)
            par, ar = _time_pair(
                lambda: model.decode_block(st.fork(), "act", n, "parallel"),
                lambda: model.decode_block(st.fork(), "act", n, "autoregressive"),
                args.repeats,
                args.warmup,
                sync,
            )
            cn = {"demo_lat": 16, "agent_lat": 4, "act": n}
            full_par, full_ar = _time_pair(
                lambda: model.decode(inp, "parallel", cn),
                lambda: model.decode(inp, "autoregressive", cn),
                max(5, args.repeats // 2),
                2,
                sync,
            )
        p50, a50 = _pct(par, 50), _pct(ar, 50)
        res[f"parallel_vs_ar_n{n}"] = {
            "tokens": n + 1,
            "parallel_ms": p50,
            "ar_ms": a50,
            "speedup": a50 / p50,
            "parallel_ms_p99": _pct(par, 99),
            "ar_ms_p99": _pct(ar, 99),
            "forward_passes": {"parallel": 1, "ar": n + 1},
            "full_decode_parallel_ms": _pct(full_par, 50),
            "full_decode_ar_ms": _pct(full_ar, 50),
            "full_decode_speedup": _pct(full_ar, 50) / _pct(full_par, 50),
        }
    if (args.token_checkpoint or "").lower() != "none":
        res["token_policy"] = bench_token_policy(args.token_checkpoint, args.repeats, args.warmup)
    if args.json:
        print(json.dumps(res))
    else:
        print(json.dumps(res, indent=2))
    return 0


def bench_token_policy(checkpoint: str | None, repeats: int, warmup: int) -> dict:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from sim_bridge.sim import FrankaSim
    from vivla_ros.learning.rollout import make_demo, observation
    from vivla_ros import constants as C
    from vivla_ros.core.token_policy import TokenPolicy

    path = checkpoint or C.DEFAULT_POLICY_CHECKPOINT
    pol = TokenPolicy(path, threads=torch.get_num_threads())
    frames, _ = make_demo("touch_green_then_red", 1_000_005_000, "ur5", 128)
    sim = FrankaSim("touch_green_then_red", 1_000_000_000)
    try:
        obs = observation(sim, 128, depth=True)
    finally:
        sim.close()
    pol.predict_chunk(frames, obs, None, demo_key="bench")  # builds and caches the demo's flow
    total = _time(lambda: pol.predict_chunk(frames, obs, None, demo_key="bench"), repeats, warmup, lambda: None)
    perc = _time(
        lambda: pol.perception.tokens(obs["agentview"], obs["depth"], obs["camera"], keep_masks=False),
        repeats,
        warmup,
        lambda: None,
    )
    flow = pol.demo_flow(frames, "bench")
    x, _ = pol._inputs(flow, None)
    with torch.inference_mode():
        model = _time(lambda: pol.model(x), repeats, warmup, lambda: None)
    ee = pol.last.ee_chunk
    q = obs["joint_positions"]
    ik = _time(lambda: pol._ik(ee, q), repeats, warmup, lambda: None)
    return {
        "checkpoint": str(path),
        "chunk_ms_p50": _pct(total, 50),
        "chunk_ms_p99": _pct(total, 99),
        "perception_ms_p50": _pct(perc, 50),
        "model_ms_p50": _pct(model, 50),
        "ik_ms_p50": _pct(ik, 50),
        "chunk_points": int(len(ee)),
        "parameters": int(sum(p.numel() for p in pol.model.parameters())),
    }
