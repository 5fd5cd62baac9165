"""``python -m bess_dist_ctrl.keys create DIR``: the documented entry point of :mod:`bess_dist_ctrl.ros.keys`."""

import sys

from bess_dist_ctrl.ros.keys import main

if __name__ == "__main__":
    sys.exit(main())
