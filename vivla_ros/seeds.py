"""Seed lists on the command line: ``3``, ``0,2,5``, ``0-4`` or ``0..4`` (ranges inclusive).

``vivla demo --seed 0..4`` runs five demos one after another; ``vivla bench perception --seed 0-3`` pools four
blocks of held-out scene seeds. One parser, so both flags read the same forms and refuse the same mistakes.
"""

from __future__ import annotations

import argparse
import re

_RANGE = re.compile(r"^\s*(\d+)\s*(?:(?:-|\.\.)\s*(\d+)\s*)?$")


def parse_seeds(text: str, flag: str = "--seed") -> tuple[int, ...]:
    """'3' / '0,2,5' / '0-4' / '0..4' -> (3,) / (0, 2, 5) / (0, 1, 2, 3, 4); distinct seeds >= 0, in the given
    order. Raises ``argparse.ArgumentTypeError`` naming ``flag`` and quoting the text otherwise (an empty or
    backwards range, a repeat, a negative or non-integer seed)."""
    out: list[int] = []
    for part in str(text).split(","):
        m = _RANGE.match(part)
        if not m or (m.group(2) is not None and int(m.group(2)) < int(m.group(1))):
            raise argparse.ArgumentTypeError(f"{flag}: expected seeds >= 0 like 3, 0,2,5, 0-4 or 0..4, got {text!r}")
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        out += range(a, b + 1)
    if len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"{flag}: each seed at most once, got {text!r}")
    return tuple(out)
