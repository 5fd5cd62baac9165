"""All zone controllers of a feeder as nodes of one process on one executor, as a ROS 2 component
container holds components: the same ``bess_ctrl_<N>`` nodes (names, topics, parameters, lifecycle
services, diagnostics) as one process per BESS, in one process.

    python -m bess_dist_ctrl.container [--bess-nodes 9 10 ...] --ros-args --params-file config/ros/controller.yaml

``--bess-nodes`` defaults to every BESS of the system file (``config_file``). The ROS arguments apply
to every node in it, except the name and ``bess_node``, which each node gets from the container (so do
not pass ``-r __node:=...``). Each node loads its own key file, so the keys of all zones sit in one
process: a layout for a trusted host, as a component container is (docs/security.md). The process
ends when every node has been shut down through its lifecycle, or at SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import sys

from rclpy.utilities import remove_ros_args

from bess_dist_ctrl.ros.zone_node import ZoneControllerNode
from bess_msgs_py import topics
from bess_msgs_py.errors import BessError
from grid_sim_node.config import DEFAULT_SYSTEM_FILE, load_system
from grid_sim_node.ros.common import param_arguments, run_nodes


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m bess_dist_ctrl.container``."""
    argv = list(sys.argv if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m bess_dist_ctrl.container", description=__doc__.splitlines()[0])
    ap.add_argument("--bess-nodes", type=int, nargs="+", default=None,
                    help="the BESS whose controllers this process runs (default: every BESS of config_file)")
    args = ap.parse_args(remove_ros_args(argv)[1:])
    try:
        system_file = next(iter(param_arguments(argv, "config_file")), DEFAULT_SYSTEM_FILE)
        feeder_bess = list(load_system(system_file).bess.nodes)
    except BessError as err:
        print(f"container: {err}", file=sys.stderr)
        return 2
    bess = args.bess_nodes or feeder_bess
    unknown = sorted(set(bess) - set(feeder_bess))
    if unknown or len(set(bess)) != len(bess):
        print(f"container: --bess-nodes {bess}: expected distinct BESS of the feeder {feeder_bess}", file=sys.stderr)
        return 2
    return run_nodes([lambda b=b: ZoneControllerNode(topics.zone_node(b), bess_node=b) for b in bess])
