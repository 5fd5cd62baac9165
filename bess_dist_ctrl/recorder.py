"""``python -m bess_dist_ctrl.recorder``: the documented entry point of :mod:`bess_dist_ctrl.ros.recorder`."""

import sys

from bess_dist_ctrl.ros.recorder import main

if __name__ == "__main__":
    sys.exit(main())
