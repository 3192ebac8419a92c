"""Give the memory a finished job freed back to the OS (ROS-free).

CPython's allocator and glibc's ``malloc`` keep freed blocks for reuse: after a demo is processed (frames, masks,
perception arrays: tens of MB) a node's resident memory stays near its peak, and with the phase of each job it
swings by 10-25 MB (``vivla bench soak``). ``release_free_heap()`` asks glibc to return its free pages
(``malloc_trim(0)``): live objects are untouched, so a leak still shows as growth, but freed memory no longer
looks like one. Elsewhere (no glibc) it does nothing.

``pin_mmap_threshold()`` (every node process, at start: ``vivla_ros.spin.run_nodes``) keeps big blocks out of the
heap. glibc's mmap threshold is dynamic: freeing an mmapped block raises it to that block's size (up to 32 MB), and
from then on blocks of that size come from the heap, where a freed one leaves a hole that the next may or may not
fill. The sim's MjData arena (15 MB, one per scene) did that: the sim's ``[heap]`` toggled between 20.0 and 32.4 MB
from one episode to the next in a soak (its RSS with it). With the threshold pinned, blocks of at least
``MMAP_THRESHOLD`` are always mapped, and given back to the OS the moment they are freed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

#: blocks of at least this many bytes are mmapped (``pin_mmap_threshold``): the MjData arena, demo frame stacks;
#: not a policy step's tensors (each mapping costs page faults when it is touched)
MMAP_THRESHOLD = 4 * 1024 * 1024
_M_MMAP_THRESHOLD = -3  # mallopt parameter (malloc.h)
_LIBC = None


def _libc():
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
            _LIBC.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        except (OSError, AttributeError):
            _LIBC = False
    return _LIBC


def release_free_heap() -> bool:
    """``malloc_trim(0)``: True when glibc returned memory to the OS, False when none (or not glibc)."""
    libc = _libc()
    return bool(libc.malloc_trim(0)) if libc else False


def pin_mmap_threshold(nbytes: int = MMAP_THRESHOLD) -> bool:
    """``mallopt(M_MMAP_THRESHOLD, nbytes)``: blocks of at least ``nbytes`` always mmapped (see the module
    docstring); True when glibc took it, False otherwise (not glibc, or ``nbytes`` over its 32 MB maximum)."""
    if not 0 < int(nbytes) <= 32 * 1024 * 1024:
        raise ValueError(f"nbytes={nbytes!r} must be in (0, 32 MiB]")
    libc = _libc()
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, int(nbytes))) if libc else False


def pin_mmap_threshold_from_env() -> bool:
    """``pin_mmap_threshold`` at ``$VIVLA_MMAP_THRESHOLD`` bytes (default ``MMAP_THRESHOLD``; 0: leave glibc's dynamic
    threshold, e.g. to compare); a bad value is reported on stderr and the default used."""
    raw = os.environ.get("VIVLA_MMAP_THRESHOLD", "").strip()
    if not raw:
        return pin_mmap_threshold(MMAP_THRESHOLD)
    try:
        nbytes = int(raw)
        return nbytes != 0 and pin_mmap_threshold(nbytes)
    except ValueError as exc:
        import sys

        print(f"VIVLA_MMAP_THRESHOLD={raw!r} ignored ({exc}); using {MMAP_THRESHOLD}", file=sys.stderr)
        return pin_mmap_threshold(MMAP_THRESHOLD)
