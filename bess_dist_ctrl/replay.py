"""``python -m bess_dist_ctrl.replay``: the documented entry point of :mod:`bess_dist_ctrl.ros.replay`."""

import sys

from bess_dist_ctrl.ros.replay import main

if __name__ == "__main__":
    sys.exit(main())
