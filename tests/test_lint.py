"""The code passes the project's linter and formatter configuration (``[tool.ruff]`` in pyproject.toml: pycodestyle +
pyflakes, 120-character lines; ``ruff format``). ruff is pinned in requirements.txt, so ``./run tests`` has it. To fix
a formatting failure: ``.venv/bin/ruff format sim_bridge vivla_ros models tests scripts``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


PATHS = ["sim_bridge", "vivla_ros", "models", "tests", "scripts"]


def _ruff() -> str:
    ruff = Path(sys.executable).with_name("ruff")
    assert ruff.is_file(), f"ruff is not installed next to {sys.executable} (requirements.txt pins it)"
    return str(ruff)


def test_ruff_format_leaves_the_tree_as_it_is():
    res = subprocess.run([_ruff(), "format", "--check", *PATHS], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]


def test_ruff_finds_nothing():
    res = subprocess.run(
        [_ruff(), "check", "--output-format", "concise", *PATHS], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
