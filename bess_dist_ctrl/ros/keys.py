"""Keystores for authenticated rounds: one key file per node, a fresh random key per link.

    python -m bess_dist_ctrl.keys create DIR [--config config/system.yaml] [--run-id ID]

The links of a feeder are the pairs of nodes that exchange packets which move a battery or steer
another controller: the plant with every zone controller and with the centralised controller, and
every two adjacent zones. Each node's file (``DIR/<node>.key.json``, mode 600, in a directory of
mode 700) holds only the keys of its own links, so one node's keys do not let it forge another's
packets (docs/security.md). No ROS needed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bess_msgs_py.auth import create_keystore
from bess_msgs_py.errors import BessError
from grid_sim_node.config import DEFAULT_SYSTEM_FILE, SystemConfig, load_system
from grid_sim_node.zones import feeder_links


def create(directory: Path | str, cfg: SystemConfig, run_id: str | None = None) -> str:
    """Write the keystore of the feeder of ``cfg`` into ``directory``; return its run id."""
    return create_keystore(directory, feeder_links(cfg), run_id)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m bess_dist_ctrl.keys``."""
    ap = argparse.ArgumentParser(prog="python -m bess_dist_ctrl.keys", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    mk = sub.add_parser("create", help="write a fresh keystore for one feeder")
    mk.add_argument("directory", type=Path, help="the keystore directory (created, mode 700; must be empty)")
    mk.add_argument("--config", default=str(DEFAULT_SYSTEM_FILE), help="system configuration of the feeder")
    mk.add_argument("--run-id", default=None, help="the run the tags are bound to (default: random)")
    args = ap.parse_args(argv)
    if args.directory.exists() and any(args.directory.iterdir()):
        print(f"keys: {args.directory} is not empty; not overwriting keys", file=sys.stderr)
        return 2
    try:
        run_id = create(args.directory, load_system(args.config), args.run_id)
    except BessError as err:
        print(f"keys: {err}", file=sys.stderr)
        return 2
    print(f"keys: keystore for run {run_id} written to {args.directory}")
    return 0
