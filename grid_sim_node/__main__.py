"""``python -m grid_sim_node --ros-args ...``: run the plant node."""

import sys

from grid_sim_node.ros.plant_node import main

sys.exit(main())
