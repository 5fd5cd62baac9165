"""``python -m bess_dist_ctrl --ros-args -p bess_node:=9``: run one zone controller node."""

import sys

from bess_dist_ctrl.controller_node import main

sys.exit(main())
