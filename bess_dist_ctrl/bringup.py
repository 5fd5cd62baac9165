"""``python -m bess_dist_ctrl.bringup``: the documented entry point of :mod:`bess_dist_ctrl.ros.bringup`."""

import sys

from bess_dist_ctrl.ros.bringup import main

if __name__ == "__main__":
    sys.exit(main())
