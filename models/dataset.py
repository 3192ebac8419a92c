"""Readers of the ``vivla datagen`` dataset (robomimic-style HDF5) for LAT and policy training. No ROS.

On disk (written by ``vivla_ros.datagen_cli``; the layout is documented there)::

    <root>/manifest.json          tasks, splits, seeds, counts, command, git revision
    <root>/stats.json             per-dimension mean/std/min/max of actions and proprio (panda demos)
    <root>/train/<task>.hdf5      one file per SEEN task:
        data/demo_<i>/obs/agentview  uint8 [T, H, W, 3]
        data/demo_<i>/obs/wrist      uint8 [T, H, W, 3]     (panda)
        data/demo_<i>/obs/joint_pos  float32 [T, n]         (panda: 7 arm joints)
        data/demo_<i>/obs/gripper    float32 [T]            finger position = half the gripper width, m
        data/demo_<i>/obs/tcp        float32 [T, 3]
        data/demo_<i>/actions        float32 [T, 8]         (panda) 7 joint targets + finger position at t + 0.1 s
        data/demo_<i>.attrs          embodiment, seed, success, num_samples, task, instruction
        mask/<embodiment>            demo names per embodiment (robomimic filter keys)

Two datasets:

* :class:`LATPairDataset`: frame pairs (I_t, I_{t+H}) of the agentview videos of every embodiment, with an
  embodiment id (``EMBODIMENT_IDS``), in the ``models.lat`` trainer's batch format.
* :class:`PolicyDataset`: expert-agent pairs as in ViVLA section V-A: for a Franka (agent) step t of task T in
  one layout, an expert video of the same task T from *another layout* (another seed), by any embodiment; the
  sample dict of ``models.policy.data``. Demo latent actions and agent latent actions come from a trained LAT
  (``lat=`` a ``LatentActionTokenizer`` or a checkpoint directory), cached per dataset and LAT checkpoint.

Only ``train/`` is read: the unseen tasks are never written there (``vivla datagen`` refuses them).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

EMBODIMENT_IDS: dict[str, int] = {"panda": 0, "ur5": 1, "allegro_hand": 2}
FORMAT = "vivla-robomimic-hdf5"


@dataclass
class Demo:
    """One episode held in memory."""

    name: str  # "<task>/demo_<i>"
    task: str
    instruction: str
    embodiment: str
    seed: int
    agentview: np.ndarray  # uint8 [T, H, W, 3]
    wrist: np.ndarray | None  # uint8 [T, H, W, 3] (panda)
    joint_pos: np.ndarray  # float32 [T, n]
    gripper: np.ndarray  # float32 [T]
    actions: np.ndarray | None  # float32 [T, 8] (panda)
    #: seen tasks valid in this demo's layout (datagen's ``scene_tasks``; () for older data)
    scene_tasks: tuple[str, ...] = ()

    @property
    def length(self) -> int:
        return int(self.agentview.shape[0])


def train_files(root: str | os.PathLike) -> list[Path]:
    root = Path(root)
    d = root / "train" if (root / "train").is_dir() else root
    files = sorted(d.glob("*.hdf5"))
    if not files:
        raise FileNotFoundError(f"no <task>.hdf5 files under {d} (run `vivla datagen --out {root}` first)")
    return files


def load_demos(
    root: str | os.PathLike,
    embodiments: tuple[str, ...] | None = None,
    tasks: tuple[str, ...] | None = None,
    successful_only: bool = True,
) -> list[Demo]:
    """All demos of ``root/train`` (optionally only some embodiments / tasks) in memory, in a stable order."""
    import h5py

    out: list[Demo] = []
    for f in train_files(root):
        with h5py.File(f, "r") as h:
            if h.attrs.get("format", "") != FORMAT:
                raise ValueError(f"{f}: not a {FORMAT} file (format={h.attrs.get('format')!r})")
            if h.attrs.get("split", "seen") != "seen":
                raise ValueError(f"{f}: holds split {h.attrs.get('split')!r}; only seen tasks may be trained on")
            task = str(h.attrs["task"])
            if tasks and task not in tasks:
                continue
            data = h["data"]
            for name in sorted(data.keys(), key=lambda s: int(s.split("_")[-1])):
                g = data[name]
                a = g.attrs
                if not bool(a.get("complete", True)) or (successful_only and not bool(a.get("success", False))):
                    continue
                emb = str(a["embodiment"])
                if embodiments and emb not in embodiments:
                    continue
                obs = g["obs"]
                out.append(
                    Demo(
                        name=f"{task}/{name}",
                        task=task,
                        instruction=str(a.get("instruction", h.attrs["instruction"])),
                        embodiment=emb,
                        seed=int(a["seed"]),
                        agentview=obs["agentview"][()],
                        wrist=obs["wrist"][()] if "wrist" in obs else None,
                        joint_pos=obs["joint_pos"][()].astype(np.float32),
                        gripper=obs["gripper"][()].astype(np.float32),
                        actions=g["actions"][()].astype(np.float32) if "actions" in g else None,
                        scene_tasks=tuple(json.loads(a["scene_tasks"])) if "scene_tasks" in a else (),
                    )
                )
    return out


def read_stats(root: str | os.PathLike) -> dict:
    p = Path(root) / "stats.json"
    if not p.is_file():
        raise FileNotFoundError(f"{p} missing (written by `vivla datagen`)")
    return json.loads(p.read_text())


def _chw(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x.transpose(2, 0, 1), dtype=np.float32) / 255.0


def resample_indices(T: int, n: int) -> np.ndarray:
    """n frame indices spread uniformly over [0, T-1] (as ``ViVLAPolicy`` subsamples a long demo)."""
    if T <= n:
        return np.arange(T)
    return np.round(np.linspace(0, T - 1, n)).astype(int)


def is_validation(demo: Demo, val_fraction: float) -> bool:
    """Whether an agent episode is held out for validation: a stable hash of (task, layout seed), so the split
    does not change when episodes are added and never depends on the order of files."""
    if val_fraction <= 0.0:
        return False
    h = hashlib.blake2b(f"{demo.task}/{demo.seed}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") / 2.0**64 < val_fraction


# ------------------------------------------------------------------------------------------ LAT
class LATPairDataset(torch.utils.data.Dataset):
    """(I_t, I_{t+H}) agentview pairs of every embodiment.

    Item: frame_t / frame_tH float32 [3, H, W] in [0, 1], embodiment int64 (``EMBODIMENT_IDS``).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        gap: int = 4,
        embodiments: tuple[str, ...] | None = None,
        demos: list[Demo] | None = None,
    ):
        if gap < 1:
            raise ValueError(f"gap must be >= 1, got {gap!r}")
        self.gap = int(gap)
        self.demos = demos if demos is not None else load_demos(root, embodiments)
        self.index = [(d, t) for d, demo in enumerate(self.demos) for t in range(demo.length - self.gap)]
        if not self.index:
            raise ValueError(f"no frame pairs with gap {gap} in {root}")

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        d, t = self.index[i]
        demo = self.demos[d]
        return {
            "frame_t": _chw(demo.agentview[t]),
            "frame_tH": _chw(demo.agentview[t + self.gap]),
            "embodiment": np.int64(EMBODIMENT_IDS.get(demo.embodiment, 0)),
        }


# ------------------------------------------------------------------------------------------ policy
def _lat_fingerprint(directory: Path) -> str:
    h = hashlib.blake2b(digest_size=8)
    for name in ("model.safetensors", "config.json"):
        p = directory / name
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


class PolicyDataset(torch.utils.data.Dataset):
    """Expert-agent pair samples (``models.policy.data`` format) for every step of every Franka demo.

    ``lat``: a ``LatentActionTokenizer``, a checkpoint directory, or None (latent targets are then zeros and
    ``has_latents`` is False). ``demo_frames``: frames per demo (the policy's ``max_demo_frames``);
    ``latent_gap``: H of the agent latent action (default: the LAT's ``frame_gap``).
    ``p_drop_instruction``: probability that a sample's instruction is "" (the no-instruction condition).
    Sample order is a fixed seeded permutation, so any prefix is a uniform sample (statistics).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        chunk_size: int = 8,
        demo_frames: int = 16,
        lat=None,
        latent_gap: int | None = None,
        num_latent_tokens: int = 4,
        expert_embodiments: tuple[str, ...] | None = None,
        p_drop_instruction: float = 0.15,
        seed: int = 0,
        cache_latents: bool = True,
        demos: list[Demo] | None = None,
        split: str = "all",
        val_fraction: float = 0.0,
    ):
        if chunk_size < 1 or demo_frames < 2:
            raise ValueError(f"need chunk_size >= 1 and demo_frames >= 2, got {chunk_size!r}, {demo_frames!r}")
        if not 0.0 <= p_drop_instruction <= 1.0:
            raise ValueError(f"p_drop_instruction must be a probability, got {p_drop_instruction!r}")
        self.root = Path(root)
        self.chunk_size, self.demo_frames, self.seed = int(chunk_size), int(demo_frames), int(seed)
        self.p_drop_instruction = float(p_drop_instruction)
        self.demos = demos if demos is not None else load_demos(root)
        self.epoch = 0
        if split not in ("all", "train", "val"):
            raise ValueError(f"split must be 'all', 'train' or 'val', got {split!r}")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction!r}")
        self.split, self.val_fraction = split, float(val_fraction)
        self.agents = [
            i
            for i, d in enumerate(self.demos)
            if d.embodiment == "panda"
            and d.actions is not None
            and (split == "all" or is_validation(d, val_fraction) == (split == "val"))
        ]
        if not self.agents:
            raise ValueError(f"{root}: no successful Franka demos to serve as agent trajectories")
        self.experts: dict[str, dict[str, list[int]]] = {}
        for i, d in enumerate(self.demos):
            if expert_embodiments and d.embodiment not in expert_embodiments:
                continue
            self.experts.setdefault(d.task, {}).setdefault(d.embodiment, []).append(i)
        alone = [
            a
            for a in self.agents
            if not any(
                self.demos[j].seed != self.demos[a].seed
                for lst in self.experts.get(self.demos[a].task, {}).values()
                for j in lst
            )
        ]
        if alone:  # a task recorded once has no expert video from another layout: its agent steps cannot pair
            print(
                f"PolicyDataset: {len(alone)} of {len(self.agents)} agent demos have no expert demo of their task "
                f"in another layout and are left out (record more episodes per task)"
            )
            self.agents = [a for a in self.agents if a not in set(alone)]
            if not self.agents:
                raise ValueError(f"{root}: no agent demo has an expert demo of its task in another layout")
        index = [(a, t) for a in self.agents for t in range(self.demos[a].length)]
        perm = np.random.default_rng(self.seed).permutation(len(index))
        self.index = [index[j] for j in perm]
        # ---- latent actions
        self.lat = None
        self.has_latents = False
        self.num_latent_tokens = int(num_latent_tokens)
        self.latent_gap = int(latent_gap or 4)
        self.demo_codes: list[np.ndarray | None] = [None] * len(self.demos)
        self.agent_codes: list[np.ndarray | None] = [None] * len(self.demos)
        if lat is not None:
            self._compute_latents(lat, latent_gap, cache_latents)

    # ---------------------------------------------------------------- latents
    def _compute_latents(self, lat, latent_gap: int | None, cache: bool) -> None:
        from models.lat.model import LatentActionTokenizer

        fp = None
        if not isinstance(lat, LatentActionTokenizer):
            fp = _lat_fingerprint(Path(lat))
            lat = LatentActionTokenizer.load(lat)
        lat.eval()
        self.num_latent_tokens = lat.cfg.num_latent_tokens
        self.latent_gap = int(latent_gap or lat.cfg.frame_gap)
        names = hashlib.blake2b("\n".join(d.name for d in self.demos).encode(), digest_size=6).hexdigest()
        cache_path = (
            self.root / f"latents_{fp}_{names}_g{self.latent_gap}_f{self.demo_frames}.npz" if (cache and fp) else None
        )
        if cache_path is not None and cache_path.is_file():
            z = np.load(cache_path)
            if all(f"demo{i}" in z for i in range(len(self.demos))):
                self.demo_codes = [z[f"demo{i}"] for i in range(len(self.demos))]
                self.agent_codes = [z[f"agent{i}"] if f"agent{i}" in z else None for i in range(len(self.demos))]
                self.has_latents = True
                return
        try:
            from tqdm import tqdm
        except ImportError:  # pragma: no cover
            tqdm = lambda x, **k: x  # noqa: E731
        with torch.no_grad():
            for i, d in enumerate(tqdm(self.demos, desc="latent actions", leave=False)):
                frames = torch.from_numpy(d.agentview).permute(0, 3, 1, 2)  # uint8 [T, 3, H, W]
                idx = resample_indices(d.length, self.demo_frames)
                sub = frames[idx]
                self.demo_codes[i] = lat.encode(sub[:-1], sub[1:]).cpu().numpy().astype(np.int64)  # [n-1, l_z]
                if d.embodiment == "panda" and d.actions is not None:
                    nxt = torch.from_numpy(np.minimum(np.arange(d.length) + self.latent_gap, d.length - 1))
                    codes = [lat.encode(frames[s : s + 128], frames[nxt[s : s + 128]]) for s in range(0, d.length, 128)]
                    self.agent_codes[i] = torch.cat(codes).cpu().numpy().astype(np.int64)  # [T, l_z]
        self.has_latents = True
        if cache_path is not None:
            arrays = {f"demo{i}": c for i, c in enumerate(self.demo_codes)}
            arrays.update({f"agent{i}": c for i, c in enumerate(self.agent_codes) if c is not None})
            tmp = cache_path.with_suffix(".tmp.npz")
            np.savez(tmp, **arrays)
            os.replace(tmp, cache_path)

    # ---------------------------------------------------------------- samples
    def set_epoch(self, epoch: int) -> None:
        """Re-draw the expert paired with each agent step (a different pairing every epoch)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def pick_expert(self, agent: int, rng: np.random.Generator) -> int:
        a = self.demos[agent]
        by_emb = self.experts.get(a.task, {})
        embs = sorted(e for e, lst in by_emb.items() if any(self.demos[j].seed != a.seed for j in lst))
        if not embs:
            raise ValueError(f"task {a.task!r}: no expert demo in another layout than seed {a.seed}")
        emb = embs[int(rng.integers(len(embs)))]
        cands = [j for j in by_emb[emb] if self.demos[j].seed != a.seed]
        return cands[int(rng.integers(len(cands)))]

    def swap_expert(self, agent: int, rng: np.random.Generator) -> int | None:
        """An expert demo of ANOTHER task that is valid in the agent's layout (its ``scene_tasks``), preferably
        from another layout; None if the dataset has none (the ``demo_swap_sensitivity`` gate)."""
        a = self.demos[agent]
        others = [t for t in a.scene_tasks if t != a.task and t in self.experts]
        if not others:
            return None
        task = others[int(rng.integers(len(others)))]
        cands = [j for lst in self.experts[task].values() for j in lst]
        away = [j for j in cands if self.demos[j].seed != a.seed]
        pool = away or cands
        return pool[int(rng.integers(len(pool)))]

    def episode_starts(self) -> list[int]:
        """Sample indices of the first step (t = 0) of every agent episode, in index order."""
        return [i for i, (_, t) in enumerate(self.index) if t == 0]

    def __getitem__(self, i: int) -> dict:
        return self.sample(i)

    def sample(self, i: int, expert: int | None = None, instruction: bool | None = None) -> dict:
        """Sample ``i``; ``expert`` overrides the paired demo (a demo index), ``instruction`` forces the instruction
        on (True) or off (False) instead of the ``p_drop_instruction`` draw."""
        a, t = self.index[i]
        rng = np.random.default_rng([self.seed, i, self.epoch])
        ag = self.demos[a]
        e = self.pick_expert(a, rng) if expert is None else int(expert)
        ex = self.demos[e]
        idx = resample_indices(ex.length, self.demo_frames)
        if len(idx) < self.demo_frames:  # short demo: repeat the last frame (fixed T in a batch)
            idx = np.concatenate([idx, np.full(self.demo_frames - len(idx), idx[-1])])
        T, k, lz = ag.length, self.chunk_size, self.num_latent_tokens
        acts = ag.actions[np.minimum(np.arange(t, t + k), T - 1)]  # [k, 8]
        if self.has_latents:
            dl = self.demo_codes[e]
            if dl.shape[0] < self.demo_frames - 1:
                dl = np.concatenate([dl, np.repeat(dl[-1:], self.demo_frames - 1 - dl.shape[0], 0)])
            al = self.agent_codes[a][t]
        else:
            dl = np.zeros((self.demo_frames - 1, lz), np.int64)
            al = np.zeros(lz, np.int64)
        drop = rng.random() < self.p_drop_instruction if instruction is None else not instruction
        return {
            "demo_frames": ex.agentview[idx],  # uint8 [n, H, W, 3]
            "demo_latents": dl.astype(np.int64),  # [n-1, l_z]
            "agent_agentview": ag.agentview[t],  # uint8 [H, W, 3]
            "agent_wrist": ag.wrist[t],
            "agent_next_agentview": ag.agentview[min(t + 1, T - 1)],
            "proprio": np.concatenate([ag.joint_pos[t], ag.gripper[t : t + 1]]).astype(np.float32),  # [8]
            "agent_latents": al.astype(np.int64),  # [l_z]
            "actions": acts.astype(np.float32),  # [k, 8]
            "instruction": "" if drop else ag.instruction,
            "progress": np.float32(t / max(1, T - 1)),
            "expert_embodiment": ex.embodiment,
        }


def open_policy_dataset(
    path: str | os.PathLike,
    cfg,
    lat=None,
    seed: int = 0,
    split: str = "all",
    val_fraction: float = 0.0,
    p_drop_instruction: float = 0.15,
    demos: list[Demo] | None = None,
) -> PolicyDataset:
    """The policy trainer's entry point: a :class:`PolicyDataset` sized for a ``ViVLAConfig``.

    The LAT comes from ``lat``, else from ``$VIVLA_LAT_CHECKPOINT``, else from ``<path>/lat`` if it exists,
    else the shipped ``models/checkpoints/lat_tiny``; without any, latent targets are zeros.
    """
    path = Path(path)
    if lat is None:
        for cand in (
            os.environ.get("VIVLA_LAT_CHECKPOINT"),
            path / "lat",
            Path(__file__).resolve().parent / "checkpoints" / "lat_tiny",
        ):
            if cand and (Path(cand) / "config.json").is_file():
                lat = Path(cand)
                break
    ds = PolicyDataset(
        path,
        chunk_size=cfg.chunk_size,
        demo_frames=cfg.max_demo_frames,
        lat=lat,
        num_latent_tokens=cfg.num_latent_tokens,
        seed=seed,
        split=split,
        val_fraction=val_fraction,
        p_drop_instruction=p_drop_instruction,
        demos=demos,
    )
    if ds.has_latents and ds.demo_codes and ds.demo_codes[0] is not None:
        if int(max(c.max() for c in ds.demo_codes if c is not None and c.size)) >= cfg.codebook_size:
            raise ValueError(f"LAT codes exceed the policy's codebook_size {cfg.codebook_size}")
    print(
        f"policy dataset {path} ({split}): {len(ds.agents)} agent demos, {len(ds)} samples, "
        f"experts by task {{{', '.join(f'{t}: {sorted(v)}' for t, v in sorted(ds.experts.items()))}}}, "
        f"latents {'from LAT' if ds.has_latents else 'ZERO (no LAT checkpoint)'}"
    )
    return ds
