"""``vivla node params``: write (or check) each node's ``config/<node>.yaml`` params file from its ParamTable.

    vivla node params --write config        # regenerate the files
    vivla node params --check config        # exit 1 if a file is not what its table gives (a test runs this)

Use a file with ``vivla node <kind> --ros-args --params-file config/<node>.yaml`` (rcl parses it; edit a copy).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

#: node kind -> (module, ParamTable attribute): the nodes whose parameters are declared by a table
TABLES = {
    "sim": ("sim_bridge.node", "SIM_PARAMS"),
    "controller": ("vivla_ros.nodes.controller_node", "CONTROLLER_PARAMS"),
    "ingest": ("vivla_ros.nodes.ingest_node", "INGEST_PARAMS"),
    "policy": ("vivla_ros.nodes.policy_node", "POLICY_PARAMS"),
}


def tables() -> dict:
    return {kind: getattr(importlib.import_module(mod), attr) for kind, (mod, attr) in TABLES.items()}


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", metavar="DIR", help="write DIR/<node>.yaml for every node")
    g.add_argument("--check", metavar="DIR", help="exit 1 unless DIR/<node>.yaml is current for every node")


def main(args) -> int:
    out = Path(args.write or args.check)
    stale = []
    for table in tables().values():
        path = out / f"{table.node_name}.yaml"
        text = table.params_yaml()
        if args.write:
            out.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            print(f"wrote {path}")
        elif not path.is_file() or path.read_text() != text:
            stale.append(str(path))
    if stale:
        print(f"vivla node params: stale or missing {stale}; run `vivla node params --write {out}`", file=sys.stderr)
        return 1
    return 0
