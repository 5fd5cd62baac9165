"""``python -m bess_dist_ctrl.faults``: the documented entry point of :mod:`bess_dist_ctrl.studies.faults`,
with the ROS campaign of :mod:`bess_dist_ctrl.ros.campaign` behind ``--transport ros``."""

import sys

from bess_dist_ctrl.studies.faults import main


def _ros_campaign(names: list[str], periods: int, seed: int, config: str) -> list[dict[str, object]]:
    from bess_dist_ctrl.ros.campaign import campaign  # rclpy only when asked for

    return campaign(names, periods, seed, config)


def _ros_scenarios() -> list[str]:
    from bess_dist_ctrl.ros.campaign import scenarios

    return list(scenarios())


if __name__ == "__main__":
    sys.exit(main(ros_campaign=_ros_campaign, ros_scenarios=_ros_scenarios))
