"""Derive the zone partition of ``config/system.yaml``: one connected zone per BESS node.

Each node joins the zone of the BESS node nearest to it in hops along the feeder (a Voronoi
partition of the tree; ties go to the BESS listed first, breadth-first). Zones of a tree built
this way are connected. Prints the ``zones:`` block for system.yaml; ``--check`` exits non-zero
if the configuration's zones differ from it.
"""

from __future__ import annotations

import argparse
import sys
from collections import deque
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from grid_sim_node.config import DEFAULT_SYSTEM_FILE, load_system


def voronoi_zones(parent: list[int], bess_nodes: tuple[int, ...]) -> dict[int, list[int]]:
    """Zones (1-based node numbers) from 0-based parent indices (-1 at the root)."""
    n = len(parent)
    adj: list[list[int]] = [[] for _ in range(n)]
    for child, par in enumerate(parent):
        if par >= 0:
            adj[child].append(par)
            adj[par].append(child)
    owner = [-1] * n
    queue: deque[int] = deque()
    for node in bess_nodes:
        owner[node - 1] = node
        queue.append(node - 1)
    while queue:
        u = queue.popleft()
        for v in sorted(adj[u]):
            if owner[v] < 0:
                owner[v] = owner[u]
                queue.append(v)
    return {b: [i + 1 for i in range(n) if owner[i] == b] for b in bess_nodes}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_SYSTEM_FILE)
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    cfg = load_system(args.config)
    zones = voronoi_zones([int(p) for p in cfg.buses.parent], cfg.bess.nodes)
    if args.check:
        same = {b: tuple(v) for b, v in zones.items()} == cfg.zones
        print("zones match" if same else f"zones differ: derived {zones}")
        return 0 if same else 1
    print("zones:")
    for b, nodes in zones.items():
        print(f"  {b}: [{', '.join(map(str, nodes))}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
