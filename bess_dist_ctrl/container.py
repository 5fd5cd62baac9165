"""``python -m bess_dist_ctrl.container``: the documented entry point of :mod:`bess_dist_ctrl.ros.container`."""

import sys

from bess_dist_ctrl.ros.container import main

if __name__ == "__main__":
    sys.exit(main())
