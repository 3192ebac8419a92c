"""One spelling for every trainer's recipe flags (``vivla train lat|mae|policy|segmenter|token-policy``).

- ``--preset NAME`` picks a named recipe (the trainer's presets; one of them is the shipped recipe);
- ``--config JSON`` overrides fields of that recipe's config: a JSON file, or a JSON object on the command line.

Before this, ``train lat`` and ``train mae`` took the preset's name as ``--config``; such a value is still read as
``--preset`` with a warning (``take_legacy_preset``). No torch here: the CLIs parse arguments before they load it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Iterable


def add_recipe_arguments(
    p: argparse.ArgumentParser, presets: Iterable[str] | None, default: str, what: str, preset_help: str = ""
) -> None:
    """``--preset`` (choices ``presets``; None: checked by the trainer) and ``--config`` for the config ``what``."""
    choices = sorted(presets) if presets is not None else None
    p.add_argument(
        "--preset", default=default, choices=choices, help=preset_help or f"named {what} recipe (default {default})"
    )
    add_config_argument(p, what)


def add_config_argument(p: argparse.ArgumentParser, what: str) -> None:
    """``--config``: JSON overrides of the fields of ``what`` (over the preset)."""
    p.add_argument(
        "--config",
        default=None,
        metavar="JSON",
        help=f"{what} field overrides over --preset: a JSON file or a JSON object, e.g. '{{\"steps\": 10}}'",
    )


def config_overrides(text: str | None) -> dict:
    """The overrides of ``--config``: {} for None; ValueError quoting a bad value."""
    if not text:
        return {}
    path = Path(text).expanduser()
    is_file = len(text) < 4096 and not text.lstrip().startswith("{") and path.is_file()
    source = path.read_text() if is_file else text
    try:
        over = json.loads(source)
    except json.JSONDecodeError as exc:
        shown = str(path) if is_file else (text if len(text) <= 80 else text[:80] + "...")
        raise ValueError(f"--config {shown!r} is neither a JSON file nor a JSON object ({exc.msg})") from None
    if not isinstance(over, dict):
        raise ValueError(f"--config must hold a JSON object of field overrides, got {type(over).__name__}: {text!r}")
    return over


def take_legacy_preset(args: argparse.Namespace, presets: Iterable[str], prog: str) -> None:
    """``--config NAME`` with NAME a preset (the old spelling of ``train lat`` / ``train mae``) -> ``--preset``."""
    if args.config is not None and args.config in set(presets):
        print(
            f"{prog}: --config {args.config} names a preset; that spelling is deprecated, use --preset "
            f"{args.config} (--config now takes JSON overrides)",
            file=sys.stderr,
        )
        args.preset, args.config = args.config, None


def known_fields(over: dict, fields: Iterable[str], what: str) -> dict:
    """``over`` if every key is a field of ``what``; ValueError naming the unknown ones otherwise."""
    fields = set(fields)
    bad = sorted(k for k in over if k not in fields)
    if bad:
        raise ValueError(f"--config: {bad} are not fields of {what} (have: {sorted(fields)})")
    return over
