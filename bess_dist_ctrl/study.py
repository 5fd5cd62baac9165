"""``python -m bess_dist_ctrl.study``: the documented entry point of :mod:`bess_dist_ctrl.studies.study`."""

import sys

from bess_dist_ctrl.studies.study import main

if __name__ == "__main__":
    sys.exit(main())
