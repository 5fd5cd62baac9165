"""``python -m bess_dist_ctrl.recover BAG``: make the bag of a killed recorder readable
(:func:`bess_dist_ctrl.analysis.bags.recover`)."""

import sys

from bess_dist_ctrl.analysis.bags import recover_main

if __name__ == "__main__":
    sys.exit(recover_main())
