"""File paths taken from parameters and command lines, checked before use (ROS-free).

A path that arrives in a ROS parameter, a service call or a CLI flag is untrusted: it may contain ``..``,
point through a symlink, name a device or a FIFO, or be huge. Two checks cover the cases in this stack:

* ``resolve_inside(path, root)``: the path with ``~``, ``..`` and every symlink resolved, refused with a
  ``PathRefused`` unless it lies inside ``root`` (itself resolved). Use it for everything the stack *writes*
  (bag output folders, run folders, checkpoints being saved) and for files read from a run folder.
* ``check_readable_file(path, max_bytes)``: the path resolved, refused unless it is an existing regular
  file (not a folder, FIFO, socket or device) of at most ``max_bytes`` bytes that this process can read.

Both raise ``PathRefused`` (a ``ValueError``) whose message names the path and the reason, so a node can log it
and put it on its status topic, and a CLI can print it and exit with status 2.
"""

from __future__ import annotations

import os
import stat
from datetime import datetime, timezone
from pathlib import Path

__all__ = ["PathRefused", "resolve_inside", "check_readable_file", "check_readable_dir", "make_run_dir"]

#: longest path text accepted (bytes of its UTF-8 form); Linux PATH_MAX is 4096
MAX_PATH_CHARS = 4096


class PathRefused(ValueError):
    """A path from a parameter / flag that may not be used (``reason`` says why)."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def _text(path: str | os.PathLike, what: str) -> str:
    try:
        text = os.fspath(path)
    except TypeError:
        raise PathRefused(f"{what} {path!r} is not a path (a {type(path).__name__})") from None
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError:
            raise PathRefused(f"{what} {text[:64]!r} is not valid UTF-8") from None
    shown = text if len(text) <= 200 else text[:200] + "..."
    if not text.strip():
        raise PathRefused(f"{what} is empty")
    if "\x00" in text:
        raise PathRefused(f"{what} {shown!r} contains a NUL byte")
    try:
        n = len(text.encode("utf-8"))
    except UnicodeEncodeError:
        raise PathRefused(f"{what} {shown!r} is not encodable as UTF-8") from None
    if n > MAX_PATH_CHARS:
        raise PathRefused(f"{what} is {n} bytes long, more than {MAX_PATH_CHARS}")
    return text


def _resolve(text: str, what: str, strict: bool = False) -> Path:
    try:
        return Path(text).expanduser().resolve(strict=strict)
    except FileNotFoundError:
        raise PathRefused(f"{what} {text!r} does not exist") from None
    except (OSError, RuntimeError) as exc:  # symlink loop, permission, name too long
        raise PathRefused(f"{what} {text!r} cannot be resolved: {exc.__class__.__name__}: {exc}") from None


def resolve_inside(
    path: str | os.PathLike, root: str | os.PathLike, *, what: str = "path", must_exist: bool = False
) -> Path:
    """``path`` resolved (``~``, ``..``, symlinks); raises PathRefused unless it lies inside ``root``.

    A relative ``path`` is taken relative to ``root`` (not to the current directory). ``root`` itself counts as
    inside. With ``must_exist`` the path must exist. The returned path is absolute and free of symlinks, so a
    symlink swapped in later cannot redirect a write that uses it (the check and the use see the same path).
    """
    text = _text(path, what)
    root_text = _text(root, f"root folder for the {what}")
    root_p = _resolve(root_text, f"root folder for the {what}")
    p = Path(text).expanduser()
    if not p.is_absolute():
        p = root_p / p
    resolved = _resolve(str(p), what, strict=must_exist)
    if resolved != root_p and root_p not in resolved.parents:
        raise PathRefused(f"{what} {text!r} resolves to {str(resolved)!r}, outside the run folder {str(root_p)!r}")
    return resolved


def check_readable_file(path: str | os.PathLike, max_bytes: int, *, what: str = "file") -> Path:
    """``path`` resolved; raises PathRefused unless it is a readable regular file of at most ``max_bytes``."""
    if not isinstance(max_bytes, int) or max_bytes <= 0:
        raise ValueError(f"max_bytes must be an int > 0, got {max_bytes!r}")
    text = _text(path, what)
    p = _resolve(text, what, strict=True)
    try:
        st = p.stat()
    except OSError as exc:
        raise PathRefused(f"{what} {text!r} cannot be read: {exc.__class__.__name__}: {exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise PathRefused(f"{what} {text!r} is a folder, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise PathRefused(f"{what} {text!r} is not a regular file (a FIFO, socket or device)")
    if st.st_size > max_bytes:
        raise PathRefused(f"{what} {text!r} is {st.st_size} bytes, more than the limit of {max_bytes}")
    if not os.access(p, os.R_OK):
        raise PathRefused(f"{what} {text!r} is not readable by this process")
    return p


def check_readable_dir(path: str | os.PathLike, *, what: str = "folder") -> Path:
    """``path`` resolved; raises PathRefused unless it is an existing, readable folder."""
    text = _text(path, what)
    p = _resolve(text, what, strict=True)
    if not p.is_dir():
        raise PathRefused(f"{what} {text!r} is not a folder")
    if not os.access(p, os.R_OK | os.X_OK):
        raise PathRefused(f"{what} {text!r} is not readable by this process")
    return p


def make_run_dir(out: str | Path) -> Path:
    """A new folder ``<out>/<UTC timestamp>`` (``-1``, ``-2``, ... when that exists) for one run's outputs."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    base = Path(out) / stamp
    run_dir, i = base, 1
    while run_dir.exists():
        run_dir = Path(f"{base}-{i}")
        i += 1
    run_dir.mkdir(parents=True)
    return run_dir
