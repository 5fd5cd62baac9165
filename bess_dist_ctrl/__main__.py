"""``python -m bess_dist_ctrl --ros-args -p bess_node:=N ...``: run one zone controller node."""

import sys

from bess_dist_ctrl.ros.zone_node import main

sys.exit(main())
