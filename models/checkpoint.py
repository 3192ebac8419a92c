"""Checkpoints as a directory: ``model.safetensors`` (tensors) + ``config.json`` (config and metadata). No pickle.

Layout of a checkpoint directory::

    <dir>/model.safetensors   # flat {name: tensor} state dict
    <dir>/config.json         # {"format": "vivla-checkpoint", "version": 1, "config": {...}, "meta": {...}}

``save_checkpoint`` writes both files atomically (temp file + rename). ``load_checkpoint`` reads them back and
raises :class:`CheckpointError` with the path and the cause when a file is missing, unreadable or corrupt.
``check_state_dict`` compares a loaded state dict with a model's and names every missing, unexpected or
wrongly shaped tensor. ``load_into`` does both and loads the tensors into the model.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"
FORMAT = "vivla-checkpoint"
VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint directory is missing, incomplete, corrupt or does not fit the model."""


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(
    directory: str | os.PathLike,
    state_dict: dict[str, torch.Tensor],
    config_dict: dict[str, Any],
    extra_meta: dict[str, Any] | None = None,
) -> Path:
    """Write ``state_dict`` (tensors) and ``config_dict`` / ``extra_meta`` (JSON-serialisable) to ``directory``.

    Tensors are made contiguous and moved to CPU; tensors sharing storage are cloned (safetensors refuses shared
    storage). Returns the directory path.
    """
    from safetensors.torch import save

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    for name, t in state_dict.items():
        if not isinstance(t, torch.Tensor):
            raise CheckpointError(f"state_dict entry {name!r} is a {type(t).__name__}, not a tensor")
        tensors[name] = t.detach().to("cpu").contiguous().clone()
    try:
        meta_json = json.dumps(
            {"format": FORMAT, "version": VERSION, "config": config_dict, "meta": extra_meta or {}},
            indent=2,
            sort_keys=True,
        )
    except TypeError as exc:
        raise CheckpointError(f"config/meta for {d} is not JSON-serialisable: {exc}") from exc
    _atomic_write_bytes(d / WEIGHTS_NAME, save(tensors, metadata={"format": FORMAT}))
    _atomic_write_bytes(d / CONFIG_NAME, meta_json.encode())
    return d


def load_checkpoint(directory: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, Any]]:
    """Read a checkpoint directory -> (state_dict, config_dict, meta). Raises CheckpointError on any problem."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    d = Path(directory)
    if not d.is_dir():
        raise CheckpointError(f"checkpoint directory {d} does not exist")
    wpath, cpath = d / WEIGHTS_NAME, d / CONFIG_NAME
    for p in (wpath, cpath):
        if not p.is_file():
            raise CheckpointError(f"checkpoint {d} is incomplete: {p.name} is missing")
    try:
        doc = json.loads(cpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{cpath} is not valid JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("config"), dict):
        raise CheckpointError(f"{cpath} is not a {FORMAT} config (need keys format={FORMAT!r}, config)")
    version = doc.get("version", 0)
    if not isinstance(version, int) or isinstance(version, bool) or version > VERSION:
        raise CheckpointError(f"{cpath} has version {version!r}, this code reads integer versions up to {VERSION}")
    try:
        state = load(wpath.read_bytes())
    except (OSError, SafetensorError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{wpath} is corrupt or not a safetensors file: {exc}") from exc
    return state, doc["config"], doc.get("meta") or {}


def check_state_dict(model: torch.nn.Module, state: dict[str, torch.Tensor], where: str = "checkpoint") -> None:
    """Raise CheckpointError naming each missing, unexpected or wrongly shaped tensor of ``state`` vs ``model``."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k}: {tuple(state[k].shape)} in {where} vs {tuple(own[k].shape)} in model"
        for k in sorted(set(own) & set(state))
        if tuple(own[k].shape) != tuple(state[k].shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing {len(missing)}: {', '.join(missing[:8])}{' ...' if len(missing) > 8 else ''}")
    if unexpected:
        problems.append(
            f"unexpected {len(unexpected)}: {', '.join(unexpected[:8])}{' ...' if len(unexpected) > 8 else ''}"
        )
    if shapes:
        problems.append(f"wrong shape {len(shapes)}: {'; '.join(shapes[:8])}")
    if problems:
        raise CheckpointError(f"{where} does not fit {type(model).__name__}: " + " | ".join(problems))


def load_into(model: torch.nn.Module, state: dict[str, torch.Tensor], where: str = "checkpoint") -> None:
    """Check ``state`` against ``model`` (see check_state_dict), then load it strictly."""
    check_state_dict(model, state, where)
    model.load_state_dict(state, strict=True)


def optimizer_state_to_tensors(
    opt: torch.optim.Optimizer, prefix: str = "opt."
) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimizer state -> (flat tensors ``{prefix}{param_id}.{key}``, JSON-able dict: param_groups + scalar state)."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict] = {}
    for pid, st in sd["state"].items():
        for key, val in st.items():
            if isinstance(val, torch.Tensor):
                tensors[f"{prefix}{pid}.{key}"] = val
            else:
                scalars.setdefault(str(pid), {})[key] = val
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_state_from_tensors(
    opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict, prefix: str = "opt."
) -> None:
    """Inverse of optimizer_state_to_tensors; raises CheckpointError when the groups do not match ``opt``."""
    groups = meta["param_groups"]
    if [len(g["params"]) for g in groups] != [len(g["params"]) for g in opt.param_groups]:
        raise CheckpointError("optimizer state does not match: parameter groups differ in size")
    state: dict[int, dict] = {}
    for name, val in tensors.items():
        if name.startswith(prefix):
            pid, key = name[len(prefix) :].split(".", 1)
            state.setdefault(int(pid), {})[key] = val
    for pid, sc in meta.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(sc)
    opt.load_state_dict({"state": state, "param_groups": groups})
