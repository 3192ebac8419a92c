"""Give the memory a finished job freed back to the OS (ROS-free).

CPython's allocator and glibc's ``malloc`` keep freed blocks for reuse: after a demo is processed (frames, masks,
perception arrays: tens of MB) a node's resident memory stays near its peak, and with the phase of each job it
swings by 10-25 MB (``vivla bench soak``). ``release_free_heap()`` asks glibc to return its free pages
(``malloc_trim(0)``): live objects are untouched, so a leak still shows as growth, but freed memory no longer
looks like one. Elsewhere (no glibc) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

_LIBC = None


def release_free_heap() -> bool:
    """``malloc_trim(0)``: True when glibc returned memory to the OS, False when none (or not glibc)."""
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if not _LIBC:
        return False
    return bool(_LIBC.malloc_trim(0))
