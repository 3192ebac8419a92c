"""The code passes the project's linter configuration (``[tool.ruff]`` in pyproject.toml: pycodestyle + pyflakes,
120-character lines). ruff is pinned in requirements.txt, so ``./run tests`` has it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_finds_nothing():
    ruff = Path(sys.executable).with_name("ruff")
    assert ruff.is_file(), f"ruff is not installed next to {sys.executable} (requirements.txt pins it)"
    res = subprocess.run([str(ruff), "check", "--output-format", "concise", "sim_bridge", "vivla_ros", "models",
                          "tests", "scripts"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
