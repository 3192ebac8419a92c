"""Provenance recorded in checkpoint and dataset meta: the git revision and the dataset a run read.

Plain Python (no torch), so ``vivla datagen`` and the trainers share it.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path


def git_revision() -> str:
    """The repository's HEAD commit, or "unknown" outside a git checkout (recorded in checkpoint meta)."""
    try:
        return (
            subprocess.run(
                ["git", "rev-parse", "HEAD"],
                capture_output=True,
                text=True,
                timeout=5,
                cwd=Path(__file__).resolve().parent,
            ).stdout.strip()
            or "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def data_provenance(path) -> dict:
    """What a checkpoint records of the ``vivla datagen`` dataset it was trained on (its manifest.json)."""
    p = Path(path) / "manifest.json"
    if not p.is_file():
        return {"data": str(path)}
    man = json.loads(p.read_text())
    return {
        "data": str(path),
        "data_seed": man.get("seed"),
        "data_command": man.get("command"),
        "data_git_revision": man.get("git_revision"),
        "data_tasks": man.get("tasks"),
        "data_runs": [r.get("command") for r in man.get("runs", [])] or None,
    }


def init_provenance(path) -> dict | None:
    """What a warm-started checkpoint records of the checkpoint it started from: path, step, command, git revision,
    its own ``init`` (so the chain of stages stays readable after the starting checkpoint is overwritten)."""
    p = Path(path) / "config.json"
    if not p.is_file():
        return None
    meta = json.loads(p.read_text()).get("meta", {})
    return {
        "path": str(path),
        "step": meta.get("step"),
        "command": meta.get("command"),
        "git_revision": meta.get("git_revision"),
        "init": meta.get("init"),
    }
