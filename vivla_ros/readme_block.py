"""Generated blocks in Markdown files: the text between a begin and an end marker is written by a command, never
typed, and ``--check`` says whether it is current (``vivla tasks --readme``, ``vivla eval --merge ... --readme``).

A begin marker is an HTML comment that names its block and the command that writes it, e.g.
``<!-- eval-table:begin (vivla eval --merge a.json b.json --readme README.md) -->``; the end marker is
``<!-- eval-table:end -->``. The command in the begin marker is part of the block, so a test can rerun it.
"""

from __future__ import annotations

import re
from pathlib import Path


def begin_marker(name: str, command: str) -> str:
    return f"<!-- {name}:begin ({command}) -->"


def end_marker(name: str) -> str:
    return f"<!-- {name}:end -->"


def find_block(text: str, name: str) -> tuple[int, int, str] | None:
    """(start, end, command) of block ``name`` in ``text``: ``text[start:end]`` runs from its begin marker to the end
    of its end marker. None when either marker is missing."""
    m = re.search(rf"<!-- {re.escape(name)}:begin \((.*?)\) -->", text)
    if m is None:
        return None
    end = text.find(end_marker(name), m.end())
    if end < 0:
        return None
    return m.start(), end + len(end_marker(name)), m.group(1)


def block_command(path: Path, name: str) -> str | None:
    """The command a file's block ``name`` was written by (None: no such block)."""
    found = find_block(Path(path).read_text(), name)
    return None if found is None else found[2]


def write_block(path: Path, name: str, command: str, body: str, check: bool = False) -> tuple[int, str]:
    """Replace block ``name`` of ``path`` with ``body`` under a begin marker naming ``command``.

    Returns (exit code, message): 0 written (or, with ``check``, already current); 1 stale under ``check`` (the file
    is left alone); 2 the file has no such block."""
    path = Path(path)
    text = path.read_text()
    found = find_block(text, name)
    if found is None:
        return 2, f"{path} has no {name} markers ({begin_marker(name, '...')} ... {end_marker(name)})"
    start, end, _ = found
    new = text[:start] + begin_marker(name, command) + "\n" + body.rstrip("\n") + "\n" + end_marker(name) + text[end:]
    if check:
        return (0, "current") if new == text else (1, f"the {name} block in {path} is stale; run `{command}`")
    path.write_text(new)
    return 0, "written"
