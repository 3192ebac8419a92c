"""``vivla_ros.heap``: glibc gives big freed blocks back (each case in a fresh interpreter: malloc state is global)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from vivla_ros.heap import pin_mmap_threshold

PROBE = r"""
import ctypes, sys
from vivla_ros.heap import pin_mmap_threshold
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
MB = 1024 * 1024

def mapped(addr):  # is the block at addr in a mapping of its own (not the [heap])?
    for line in open("/proc/self/maps"):
        lo, hi = (int(x, 16) for x in line.split()[0].split("-"))
        if lo <= addr < hi:
            return not line.rstrip().endswith("[heap]")
    return False

if sys.argv[1] == "pinned":
    assert pin_mmap_threshold()
first = libc.malloc(16 * MB)
libc.free(first)  # glibc's dynamic threshold now rises to 16 MB, unless pinned
block = libc.malloc(8 * MB)
print(mapped(block))
"""


@pytest.mark.parametrize("mode,mapped", [("dynamic", "False"), ("pinned", "True")])
def test_a_pinned_threshold_keeps_big_blocks_out_of_the_heap(mode, mapped):
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == mapped, out.stderr


def test_pin_refuses_a_threshold_glibc_would_not_take():
    with pytest.raises(ValueError, match="nbytes=0"):
        pin_mmap_threshold(0)
    with pytest.raises(ValueError, match="nbytes=67108864"):
        pin_mmap_threshold(64 * 1024 * 1024)


@pytest.mark.parametrize("value,mapped", [("0", "False"), ("", "True"), ("lots", "True")])
def test_the_env_knob_turns_the_pin_off_or_falls_back_to_the_default(value, mapped):
    probe = PROBE.replace(
        'if sys.argv[1] == "pinned":\n    assert pin_mmap_threshold()',
        "from vivla_ros.heap import pin_mmap_threshold_from_env\npin_mmap_threshold_from_env()",
    )
    env = {**os.environ, "VIVLA_MMAP_THRESHOLD": value}
    out = subprocess.run(
        [sys.executable, "-c", probe, "x"], capture_output=True, text=True, timeout=60, check=True, env=env
    )
    assert out.stdout.strip() == mapped, out.stderr
    assert ("ignored" in out.stderr) == (value == "lots")
