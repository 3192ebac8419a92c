"""``vivla tasks``: list the task suite, or write / check the README's task table (generated, never typed).

vivla tasks                         # one line per task: name, split, template, instruction
vivla tasks --split unseen --json   # JSON rows (sim_bridge.tasks.describe)
vivla tasks --readme README.md      # rewrite the table between the suite markers
vivla tasks --readme README.md --check   # exit 1 if the README's table is not what the suite gives
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

#: the README block this command writes (``vivla_ros.readme_block``)
BLOCK = "suite-table"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--split", choices=("seen", "unseen"), default=None, help="only this split")
    p.add_argument("--template", default=None, help="only this template (touch1, touch2, touch3, push, pick_place)")
    p.add_argument("--json", action="store_true", help="JSON rows instead of text")
    p.add_argument("--readme", default=None, help="a Markdown file whose suite table to rewrite (or --check)")
    p.add_argument("--check", action="store_true", help="with --readme: only check that the table is current")


def markdown_table() -> str:
    """The README's table: per template, seen / unseen counts and an example of each, then the named tasks."""
    from sim_bridge.tasks import HELD_OUT_PAIRS, NAMED_UNSEEN, get_task, suite_summary, task_names

    rows = suite_summary()
    lines = ["| template | family | seen | unseen | seen example | unseen example |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| `{r['template']}` | {r['family']} | {r['seen']} | {r['unseen']} | {r['seen_example']} | "
            f"{r['unseen_example']} |"
        )
    lines.append(f"| **all** | | **{len(task_names('seen'))}** | **{len(task_names('unseen'))}** | | |")
    named = ", ".join(f"`{n}` ({get_task(n).instruction})" for n in NAMED_UNSEEN)
    pairs = ", ".join(f"{a}->{b}" for a, b in HELD_OUT_PAIRS)
    return "\n".join(lines) + (f"\n\nNamed held-out tasks: {named}. Held-out ordered colour pairs: {pairs}.")


def main(args) -> int:
    from sim_bridge.tasks import describe, get_task, task_names

    if args.readme:
        from vivla_ros.readme_block import write_block

        code, msg = write_block(
            Path(args.readme), BLOCK, f"vivla tasks --readme {Path(args.readme).name}", markdown_table(), args.check
        )
        if code:
            print(f"vivla tasks: {msg}", file=sys.stderr)
        return code
    names = task_names(args.split, template=args.template)
    if args.json:
        print(json.dumps(describe([get_task(n) for n in names]), indent=1))
    else:
        for n in names:
            t = get_task(n)
            print(f"{n:55s} {t.split:6s} {t.template:10s} {t.instruction}")
    return 0
