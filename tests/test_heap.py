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


STATS_PROBE = r"""
import ctypes, json, threading
from vivla_ros.heap import malloc_arenas_mb, malloc_stats_mb
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
base = malloc_stats_mb()
held = [libc.malloc(64 * 1024) for _ in range(160)]  # 10 MB in the main arena (under the mmap threshold)
grown = malloc_stats_mb()
for p in held[::2]:
    libc.free(p)  # every other block: 5 MB free inside the arena, none of it at the top
holey = malloc_stats_mb()
main_arena = malloc_arenas_mb()[0]
in_thread = []
t = threading.Thread(target=lambda: in_thread.append(libc.malloc(64 * 1024)))
t.start(); t.join()
print(json.dumps({"base": base, "grown": grown, "holey": holey, "main": main_arena,
                  "arenas": len(malloc_arenas_mb())}))
"""


def test_malloc_stats_and_arenas_show_live_and_free_memory():
    import json

    out = subprocess.run([sys.executable, "-c", STATS_PROBE], capture_output=True, text=True, timeout=60, check=True)
    r = json.loads(out.stdout)
    assert r["grown"]["in_use"] - r["base"]["in_use"] >= 9.5
    assert r["grown"]["in_use"] - r["holey"]["in_use"] >= 4.5  # freed blocks leave in_use ...
    assert r["holey"]["free"] - r["base"]["free"] >= 4.5  # ... and stay free inside the arena
    assert r["main"]["current"] >= 9.5 and r["main"]["free"] >= 4.5
    assert r["arenas"] >= 2  # the thread's malloc got an arena of its own
