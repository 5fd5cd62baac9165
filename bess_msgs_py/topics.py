"""Topic names, relative so a namespace moves a whole feeder (pure Python, no ROS).

The QoS of each topic lives with the ROS adapters (:mod:`grid_sim_node.ros.common`).

The clock is the absolute ``/clock`` every rclpy time source listens to; to run two feeders in one
graph, remap it per feeder (``--ros-args -r /clock:=/feeder_a/clock``), which bringup does.
"""

from __future__ import annotations

# node names (the default ones; the key files of bess_msgs_py.auth are named after them)
PLANT_NODE = "grid_sim"
CENTRAL_NODE = "central_ctrl"
RECORDER_NODE = "recorder"


def zone_node(bess_node: int) -> str:
    """The name of the controller of BESS ``bess_node``."""
    return f"bess_ctrl_{bess_node}"


# A fault relay (bess_dist_ctrl.ros.relay, the fault campaign) stands between a sender and the receivers
# of its round topics: the sender's topic is remapped to this prefix plus the resolved name, the relay
# republishes on the resolved name. A publisher on a relayed topic has one subscriber to wait for.
FAULT_RELAY_PREFIX = "/fault_relay"
FAULT_RELAY_NODE = "fault_relay"


def relayed(resolved_topic: str) -> str:
    """The name a sender publishes ``resolved_topic`` under when a fault relay stands in between."""
    return FAULT_RELAY_PREFIX + resolved_topic


def is_relayed(resolved_topic: str) -> bool:
    """Whether a resolved topic name is a fault relay's input."""
    return resolved_topic.startswith(FAULT_RELAY_PREFIX + "/")


CLOCK = "/clock"
DIAGNOSTICS = "diagnostics"
BUS_VOLTAGE = "grid/bus_voltage"
GRID_STATE = "grid/state"
PERIOD_SUMMARY = "grid/period_summary"
PERIOD_OPTIMUM = "central/period_optimum"  # the centralised optimum of each period, for the summary's gap
# the message type of every topic of one feeder that is not a labelled Float64MultiArray
BATTERY_STATE_TYPE = "sensor_msgs/msg/BatteryState"
ARRAY_TYPE = "std_msgs/msg/Float64MultiArray"
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"


def feeder_topics(bess_nodes: list[int] | tuple[int, ...]) -> dict[str, str]:
    """Every relative topic of one feeder (the clock excepted) -> its message type."""
    out = {BUS_VOLTAGE: ARRAY_TYPE, GRID_STATE: ARRAY_TYPE, PERIOD_SUMMARY: ARRAY_TYPE, PERIOD_OPTIMUM: ARRAY_TYPE,
           DIAGNOSTICS: DIAGNOSTICS_TYPE}
    for b in bess_nodes:
        out[zone_measurement(b)] = ARRAY_TYPE
        out[setpoint(b)] = ARRAY_TYPE
        out[multipliers(b)] = ARRAY_TYPE
        out[battery_state(b)] = BATTERY_STATE_TYPE
    return out


def zone_measurement(bess_node: int) -> str:
    """Plant -> the controller of BESS ``bess_node``: that zone's measurement."""
    return f"grid/zone_{bess_node}/measurement"


def setpoint(bess_node: int) -> str:
    """Controller (or centralised node) -> plant: the setpoint of BESS ``bess_node``."""
    return f"bess/node_{bess_node}/setpoint"


def multipliers(bess_node: int) -> str:
    """Controller of ``bess_node`` -> its neighbour zones' controllers: boundary multipliers."""
    return f"bess/node_{bess_node}/multipliers"


def battery_state(bess_node: int) -> str:
    """Plant -> everyone, once per period: sensor_msgs/BatteryState (percentage = SoC 0..1)."""
    return f"bess/node_{bess_node}/battery_state"
