"""``ViVLAPolicy``: the inference API the ROS policy node calls.

    policy = ViVLAPolicy.from_checkpoint("ckpt/", device="cuda")
    pred = policy.predict_chunk(demo, observation, instruction=None)
    pred.chunk          # [k, 8] float64: 7 joint positions (rad) + gripper finger position (m), de-normalised
    pred.agent_latents  # [l_z] latent codes of the agent's next latent action
    pred.demo_latents   # [T', l_z] (or [n] when n is not a multiple of l_z) codes of the demo, None without demo
    pred.progress       # task progress in [0, 1]

``demo``: uint8 frames [T, H, W, 3] (raw or ViSA-Flow processed) or None. Longer than ``max_demo_frames`` ->
subsampled uniformly; time codes are frame indices of the (sub)sampled demo, i.e. the demo is expected at the
policy's frame rate (the ingestion node resamples). The demo's encoding (ViT + pooling) is cached across calls,
keyed by a hash of its bytes (or by ``demo_key`` when the caller gives one).
``observation``: {"agentview": uint8 [H, W, 3], "wrist": uint8 [H, W, 3], "joint_positions": [9] (7 arm + 2
fingers; the first finger is the gripper channel) or [8]}. Bad inputs raise ``ValueError`` with the reason.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import torch

from .data import images_to_float
from .io import load_policy, save_policy
from .model import PolicyInputs, ViVLA


@dataclass
class ChunkPrediction:
    chunk: np.ndarray  # [k, action_dim] joint units
    agent_latents: np.ndarray  # [n_o] int64 (n_o = l_z normally)
    demo_latents: np.ndarray | None  # [T', l_z] int64, or [n] if n % l_z != 0; None without a demo
    progress: float  # [0, 1]
    counts: dict = field(default_factory=dict)  # block kind -> decoded length n (from the START tokens)
    latency_ms: float = 0.0  # wall time of predict_chunk
    demo_cached: bool = False  # the demo encoding came from the cache


def resolve_device(device: str | torch.device) -> torch.device:
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    return dev


class ViVLAPolicy:
    def __init__(
        self, model: ViVLA, device: str | torch.device = "cpu", demo_cache_size: int = 4, decoding: str | None = None
    ):
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.cfg = model.cfg
        self.decoding = decoding or model.cfg.decoding
        self._cache: OrderedDict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = OrderedDict()
        self.demo_cache_size = demo_cache_size
        self.meta: dict = {}
        self._lock = threading.Lock()  # one prediction at a time (the node may call from several threads)

    # ---------------------------------------------------------------- checkpoints
    @classmethod
    def from_checkpoint(cls, directory: str | os.PathLike, device: str | torch.device = "cpu", **kw) -> "ViVLAPolicy":
        model, meta = load_policy(directory, "cpu")
        pol = cls(model, device, **kw)
        pol.meta = meta
        return pol

    def save(self, directory: str | os.PathLike, meta: dict | None = None):
        return save_policy(self.model, directory, meta)

    # ---------------------------------------------------------------- input checks
    def _image(self, x, name: str) -> torch.Tensor:
        a = np.asarray(x)
        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
            raise ValueError(f"{name} must be uint8 [H, W, 3], got {a.dtype} {list(a.shape)}")
        return images_to_float(torch.from_numpy(np.ascontiguousarray(a)).to(self.device))[None]  # [1, 3, H, W]

    def _proprio(self, q) -> torch.Tensor:
        a = np.asarray(q, dtype=np.float64).reshape(-1)
        if a.shape[0] == 9:
            a = a[:8]  # 7 arm joints + first finger (the gripper channel)
        if a.shape[0] != self.cfg.proprio_dim:
            raise ValueError(
                f"joint_positions must have 9 (arm + fingers) or {self.cfg.proprio_dim} values, got {a.shape[0]}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"joint_positions must be finite, got {a.tolist()}")
        return torch.tensor(a, dtype=torch.float32, device=self.device)[None]

    def _demo_tokens(self, demo, demo_key: str | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, bool]:
        a = np.asarray(demo)
        if a.dtype != np.uint8 or a.ndim != 4 or a.shape[-1] != 3 or a.shape[0] < 1:
            raise ValueError(f"demo must be uint8 [T >= 1, H, W, 3], got {a.dtype} {list(a.shape)}")
        key = demo_key or hashlib.blake2b(
            np.ascontiguousarray(a).data, digest_size=16, person=b"vivla-demo"
        ).hexdigest() + str(a.shape)
        if key in self._cache:
            self._cache.move_to_end(key)
            return (*self._cache[key], True)
        T = a.shape[0]
        if T > self.cfg.max_demo_frames:
            a = a[np.round(np.linspace(0, T - 1, self.cfg.max_demo_frames)).astype(int)]
        frames = images_to_float(torch.from_numpy(np.ascontiguousarray(a)).to(self.device))[None]  # [1,T,3,H,W]
        t = torch.arange(frames.shape[1], device=self.device, dtype=torch.float32)[None]
        tok, time_ = self.model.encode_demo(frames, t)  # no masking at inference
        entry = (tok, time_, torch.tensor([float(frames.shape[1])], device=self.device))
        self._cache[key] = entry
        while len(self._cache) > self.demo_cache_size:
            self._cache.popitem(last=False)
        return (*entry, False)

    def clear_cache(self) -> None:
        with self._lock:
            self._cache.clear()

    # ---------------------------------------------------------------- the call
    def predict_chunk(
        self,
        demo,
        observation: dict,
        instruction: str | None = None,
        demo_key: str | None = None,
        counts: dict | None = None,
    ) -> ChunkPrediction:
        """One chunk. ``counts`` ({"demo_lat": n, "agent_lat": n, "act": n}) overrides the START predictions
        (benchmarks, or callers that know the block lengths); by default the model decides n."""
        t0 = time.perf_counter()
        if not isinstance(observation, dict):
            raise ValueError(f"observation must be a dict, got {type(observation).__name__}")
        for k in ("agentview", "wrist", "joint_positions"):
            if k not in observation:
                raise ValueError(f"observation is missing {k!r} (has {sorted(observation)})")
        if instruction is not None and not isinstance(instruction, str):
            raise ValueError(f"instruction must be a str or None, got {type(instruction).__name__}")
        with self._lock, torch.inference_mode():
            inp = PolicyInputs(
                agentview=self._image(observation["agentview"], "observation['agentview']"),
                wrist=self._image(observation["wrist"], "observation['wrist']"),
                proprio=self._proprio(observation["joint_positions"]),
                instruction=[instruction or None],
            )
            cached = False
            if demo is not None:
                inp.demo_tokens, inp.demo_token_time, inp.demo_len, cached = self._demo_tokens(demo, demo_key)
            out = self.model.decode(inp, self.decoding, counts)
            chunk = out.actions[0].double().cpu().numpy()
            lz = self.cfg.num_latent_tokens
            dl = None
            if out.demo_latents is not None:
                dl = out.demo_latents[0].cpu().numpy().astype(np.int64)
                if dl.shape[0] % lz == 0:
                    dl = dl.reshape(-1, lz)
            return ChunkPrediction(
                chunk=chunk,
                agent_latents=out.agent_latents[0].cpu().numpy().astype(np.int64),
                demo_latents=dl,
                progress=float(out.progress[0]),
                counts=out.counts,
                latency_ms=(time.perf_counter() - t0) * 1e3,
                demo_cached=cached,
            )
