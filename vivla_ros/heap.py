"""Give the memory a finished job freed back to the OS (ROS-free).

CPython's allocator and glibc's ``malloc`` keep freed blocks for reuse: after a demo is processed (frames, masks,
perception arrays: tens of MB) a node's resident memory stays near its peak, and with the phase of each job it
swings by 10-25 MB (``vivla bench soak``). ``release_free_heap()`` asks glibc to return its free pages
(``malloc_trim(0)``): live objects are untouched, so a leak still shows as growth, but freed memory no longer
looks like one. Elsewhere (no glibc) it does nothing.

``pin_mmap_threshold()`` (every node process, at start: ``vivla_ros.spin.run_nodes``) keeps big blocks (1 MB and
more) out of the heap. glibc's mmap threshold is dynamic: freeing an mmapped block raises it to that block's size
(up to 32 MB), and from then on blocks of that size come from the heap, where a freed one leaves a hole that the
next may or may not fill. The sim's MjData arena (15 MB, one per scene) did that: the sim's ``[heap]`` toggled
between 20.0 and 32.4 MB from one episode to the next in a soak (its RSS with it). A pin at 4 MB still left the
policy's ``[heap]`` stepping with the demo: a processed demo (128 px frames + mask, a few MB, as a message and as
copies) and a big camera image came from the heap. In a 12-minute soak its main arena held 104.9-126.9 MB, up to
11.9 MB of it free, and followed whichever demo was current; pinned at 1 MB it held 99.7-102.6 MB, at most 2.0 free.
With the threshold pinned, blocks of at least ``MMAP_THRESHOLD`` are always mapped, and given back to the OS the
moment they are freed.

``malloc_stats_mb()`` / ``malloc_arenas_mb()`` say what glibc holds (live, free inside the heaps, mapped), for a
node's ``/diagnostics`` and for finding where a node's memory goes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

#: blocks of at least this many bytes are mmapped (``pin_mmap_threshold``): the MjData arena, demo frame stacks and
#: messages, big camera images. A mapping costs page faults when it is touched, but a token-policy step took the same
#: time with the threshold at 4, 1 and 0.25 MB (docs/reliability.md, soak run 9)
MMAP_THRESHOLD = 1024 * 1024
_M_MMAP_THRESHOLD = -3  # mallopt parameter (malloc.h)
_LIBC = None


def _libc():
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
            _LIBC.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
            _LIBC.open_memstream.restype = ctypes.c_void_p
            _LIBC.open_memstream.argtypes = [ctypes.POINTER(ctypes.c_char_p), ctypes.POINTER(ctypes.c_size_t)]
            _LIBC.fclose.argtypes = [ctypes.c_void_p]
            _LIBC.free.argtypes = [ctypes.c_void_p]
            if hasattr(_LIBC, "malloc_info"):
                _LIBC.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
            if hasattr(_LIBC, "mallinfo2"):  # glibc >= 2.33
                _LIBC.mallinfo2.restype = _MallInfo2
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


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in (
            "arena",
            "ordblks",
            "smblks",
            "hblks",
            "hblkhd",
            "usmblks",
            "fsmblks",
            "uordblks",
            "fordblks",
            "keepcost",
        )
    ]


def malloc_stats_mb() -> dict[str, float] | None:
    """glibc's ``mallinfo2()`` over all arenas, in MB: ``arena`` (bytes the heaps hold from the OS, not mmapped
    blocks), ``in_use`` (allocated there), ``free`` (free there: fragmentation when it stays high after a trim),
    ``mmapped`` (blocks mapped on their own) and ``top`` (the free top of the main heap, what a trim gives back);
    None without glibc >= 2.33."""
    libc = _libc()
    if not libc or not hasattr(libc, "mallinfo2"):
        return None
    m = libc.mallinfo2()
    mb = 1.0 / (1024 * 1024)
    return {
        "arena": round(m.arena * mb, 2),
        "in_use": round(m.uordblks * mb, 2),
        "free": round(m.fordblks * mb, 2),
        "mmapped": round(m.hblkhd * mb, 2),
        "top": round(m.keepcost * mb, 2),
    }


def malloc_arenas_mb() -> list[dict[str, float]] | None:
    """Per arena (the first is the main arena, the process's ``[heap]``): ``current`` (MB the arena holds from the
    OS) and ``free`` (MB free inside it), from glibc's ``malloc_info``; None without glibc."""
    import re

    libc = _libc()
    if not libc or not hasattr(libc, "malloc_info"):
        return None
    buf, size = ctypes.c_char_p(), ctypes.c_size_t()
    fp = libc.open_memstream(ctypes.byref(buf), ctypes.byref(size))
    if not fp:
        return None
    try:
        libc.malloc_info(0, fp)
    finally:
        libc.fclose(fp)
    try:
        xml = ctypes.string_at(buf, size.value).decode("ascii", "replace")
    finally:
        libc.free(ctypes.cast(buf, ctypes.c_void_p))
    mb = 1.0 / (1024 * 1024)
    out = []
    for heap in re.findall(r"<heap nr=\"\d+\">(.*?)</heap>", xml, re.S):
        cur = re.search(r'<system type="current" size="(\d+)"/>', heap)
        free = sum(int(n) for n in re.findall(r'<total type="(?:fast|rest)" count="\d+" size="(\d+)"/>', heap))
        out.append({"current": round(int(cur.group(1)) * mb, 2) if cur else 0.0, "free": round(free * mb, 2)})
    return out
