"""``python -m bess_dist_ctrl.faults``: the documented entry point of :mod:`bess_dist_ctrl.studies.faults`."""

import sys

from bess_dist_ctrl.studies.faults import main

if __name__ == "__main__":
    sys.exit(main())
