"""``python -m bess_dist_ctrl.centralized``: the documented entry point of :mod:`bess_dist_ctrl.ros.central_node`."""

import sys

from bess_dist_ctrl.ros.central_node import main

if __name__ == "__main__":
    sys.exit(main())
