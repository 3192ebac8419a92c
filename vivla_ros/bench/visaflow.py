"""``vivla bench visaflow --json``: ViSA-Flow preprocessing + encoding throughput and LAT encode latency (CPU).

Measured in one run, on the same seeded synthetic 128x128 videos (two embodiments, ground-truth segmentation as the
mask source, as in sim):

* ``visaflow_fps``: the live-observation path, frame by frame: ``ViSAFlowPreprocessor.step`` (grounding, LK tracking
  with forward-backward check, Eq. 1-2 amplification) + ``ViSAFlowEncoder.encode`` of that frame (batch 1) + pool;
* baseline ``vit_only_fps``: the same encoder on the plain frames (no flow preprocessing), batch 1;
  ``flow_overhead_ratio`` = vit_only_fps / visaflow_fps (cost factor of ViSA-Flow over a plain ViT); the
  ``*_fps_from_p50`` variants use per-frame medians (robust when the machine is shared and a few frames stall);
* ``preprocess_ms_p50``, ``encode_ms_p50``: the two stages of the ViSA-Flow path;
* ``lat_encode_ms_p50`` / ``_p90``: ``LatentActionTokenizer.encode`` of one frame pair (batch 1), ``--lat-config``
  preset (default tiny); ``lat_video_ms_per_pair``: ``encode_video`` amortised over a whole video (batched).
Imports only ``models`` (no ROS). Threads: ``--threads`` (default 1, the machine is shared).
"""

from __future__ import annotations

import json
import time

import numpy as np


def add_arguments(parser) -> None:
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.add_argument("--frames", type=int, default=48, help="frames per video")
    parser.add_argument("--videos", type=int, default=2, help="videos (alternating embodiments)")
    parser.add_argument("--size", type=int, default=128, help="frame side in pixels")
    parser.add_argument("--lat-config", choices=("tiny", "paper"), default="tiny")
    parser.add_argument("--lat-pairs", type=int, default=30, help="timed LAT encodes")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0)


def _pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def run_bench(
    frames: int = 48,
    videos: int = 2,
    size: int = 128,
    lat_config: str = "tiny",
    lat_pairs: int = 30,
    threads: int = 1,
    seed: int = 0,
) -> dict:
    import torch

    from models.lat import LATConfig, LatentActionTokenizer
    from models.synthetic import SEG_MANIPULATOR, SEG_OBJECT, make_video
    from models.visaflow import SegmentationMaskSource, ViSAFlowConfig, ViSAFlowEncoder, ViSAFlowPreprocessor
    from models.vit import ViTConfig

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    cfg = ViSAFlowConfig(vit=ViTConfig(img_size=size, patch_size=16, dim=128, depth=4, heads=4))
    enc = ViSAFlowEncoder(cfg).eval()
    pp = ViSAFlowPreprocessor.from_config(cfg, SegmentationMaskSource([SEG_MANIPULATOR, SEG_OBJECT]))
    vids = [
        make_video(
            frames,
            size,
            embodiment=i % 2,
            speed=size / 64,
            seed=seed + i,
            motions=np.random.default_rng(seed + i).integers(0, 4, frames - 1),
        )
        for i in range(videos)
    ]
    to_t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)[None]  # noqa: E731  [1,3,H,W]

    with torch.no_grad():
        enc.encode(to_t(vids[0]["frames"][0].astype(np.float32) / 255))  # warm-up
        pre_s, encd_s, flow_total, n_pts = [], [], 0.0, []
        for v in vids:
            pp.reset()
            for f, s in zip(v["frames"], v["seg"]):
                t0 = time.perf_counter()
                ff = pp.step(f, seg=s)
                t1 = time.perf_counter()
                enc.pool(enc.encode(to_t(ff.amplified)))
                t2 = time.perf_counter()
                pre_s.append(t1 - t0)
                encd_s.append(t2 - t1)
                flow_total += t2 - t0
                n_pts.append(int(ff.tracks.valid.sum()))
        base_s, base_total = [], 0.0
        for v in vids:
            for f in v["frames"]:
                t0 = time.perf_counter()
                enc.pool(enc.encode(to_t(f.astype(np.float32) / 255)))
                dt = time.perf_counter() - t0
                base_s.append(dt)
                base_total += dt

        lcfg = LATConfig.preset(lat_config)
        lat = LatentActionTokenizer(lcfg).eval()
        clip = torch.from_numpy(vids[0]["frames"]).permute(0, 3, 1, 2).float() / 255  # [T,3,H,W]
        gap = min(lcfg.frame_gap, frames - 1)
        lat.encode(clip[:1], clip[gap : gap + 1])
        lat_s = []
        for i in range(lat_pairs):
            a = i % (frames - gap)
            t0 = time.perf_counter()
            lat.encode(clip[a : a + 1], clip[a + gap : a + gap + 1])
            lat_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        codes = lat.encode_video(clip, gap=gap)
        video_s = time.perf_counter() - t0

    n = sum(len(v["frames"]) for v in vids)
    visaflow_fps = n / flow_total
    vit_fps = n / base_total
    return {
        "device": "cpu",
        "threads": threads,
        "img_size": size,
        "frames_timed": n,
        "visaflow_fps": visaflow_fps,
        "vit_only_fps": vit_fps,
        "flow_overhead_ratio": vit_fps / visaflow_fps,
        "visaflow_fps_from_p50": 1e3 / (_pct(pre_s, 50) + _pct(encd_s, 50)),
        "vit_only_fps_from_p50": 1e3 / _pct(base_s, 50),
        "preprocess_ms_p50": _pct(pre_s, 50),
        "preprocess_ms_p90": _pct(pre_s, 90),
        "encode_ms_p50": _pct(encd_s, 50),
        "vit_only_ms_p50": _pct(base_s, 50),
        "tracked_points_mean": float(np.mean(n_pts)),
        "lat_config": lat_config,
        "lat_img_size": lcfg.img_size,
        "lat_encode_ms_p50": _pct(lat_s, 50),
        "lat_encode_ms_p90": _pct(lat_s, 90),
        "lat_video_ms_per_pair": 1e3 * video_s / max(1, len(codes)),
        "lat_batched_speedup": _pct(lat_s, 50) / max(1e-9, 1e3 * video_s / max(1, len(codes))),
    }


def main(args) -> int:
    res = run_bench(args.frames, args.videos, args.size, args.lat_config, args.lat_pairs, args.threads, args.seed)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(
            f"ViSA-Flow {res['visaflow_fps']:.1f} fps (preprocess p50 {res['preprocess_ms_p50']:.2f} ms, encode p50 "
            f"{res['encode_ms_p50']:.2f} ms) vs plain ViT {res['vit_only_fps']:.1f} fps: "
            f"x{res['flow_overhead_ratio']:.2f} cost"
        )
        print(
            f"LAT ({res['lat_config']}) encode p50 {res['lat_encode_ms_p50']:.2f} ms / pair, batched video "
            f"{res['lat_video_ms_per_pair']:.2f} ms / pair"
        )
    return 0
