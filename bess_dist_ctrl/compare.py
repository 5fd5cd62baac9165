"""``python -m bess_dist_ctrl.compare``: the documented entry point of :mod:`bess_dist_ctrl.analysis.compare`."""

import sys

from bess_dist_ctrl.analysis.compare import main

if __name__ == "__main__":
    sys.exit(main())
