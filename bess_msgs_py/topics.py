"""Topic names (relative, so a namespace moves a whole feeder) and QoS profiles.

The clock is the absolute ``/clock`` every rclpy time source listens to; to run two feeders in one
graph, remap it per feeder (``--ros-args -r /clock:=/feeder_a/clock``), which bringup does.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

CLOCK = "/clock"
DIAGNOSTICS = "diagnostics"
BUS_VOLTAGE = "grid/bus_voltage"
GRID_STATE = "grid/state"
PERIOD_SUMMARY = "grid/period_summary"

# Synchronous rounds: nothing may be lost (reliable; the depth covers many rounds of backlog for the
# recorder). Volatile, not transient local: keeping a history for late joiners costs ~15 % of every
# message's CPU, and the plant starts period 0 only when every round topic has all its subscribers.
ROUND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
# Recorder subscriptions: reliable and deep (it is never part of a round).
RECORD_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)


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
