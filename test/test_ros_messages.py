"""Message validation: round trips, and rejection of NaN, wrong length, unknown ids and stale rounds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bess_msgs_py.messages import (
    GridState,
    MessageRejected,
    Multipliers,
    PeriodSummary,
    Setpoint,
    ZoneMeasurement,
)
from bess_msgs_py.protocol import check_fresh
from grid_sim_node.ros.common import to_ros_message

NODES = set(range(1, 38))


def zone_msg(**over):
    base = dict(period=3, iteration=2, stamp_s=180.002, zone_nodes=[4, 5, 9],
                bus_voltage_pu=np.array([1.0, 1.01, 1.02]),
                p_base_pu=np.array([-0.1, 0.0, 0.2]), q_base_pu=np.array([-0.05, 0.0, 0.0]), energy_puh=0.75)
    base.update(over)
    return to_ros_message(ZoneMeasurement(**base))


def test_round_trips_are_exact():
    sp = Setpoint(1, 4, 60.004, -0.2, 0.1421270212345678, math.inf, math.inf)
    back = Setpoint.from_msg(to_ros_message(sp), "bess/node_9/setpoint")
    assert back == sp
    z = ZoneMeasurement.from_msg(zone_msg(), "grid/zone_9/measurement", NODES)
    assert z.zone_nodes == [4, 5, 9] and z.energy_puh == 0.75 and z.bus_voltage_pu[2] == 1.02
    m = Multipliers(0, 1, 0.0, [8, 9], np.array([0.1, -0.2]), np.array([0.0, 3.0]))
    mb = Multipliers.from_msg(to_ros_message(m), "bess/node_9/multipliers", NODES)
    nodes, values = mb.packet()
    assert nodes == [8, 9] and values.shape == (2, 2) and values[1, 1] == 3.0
    ps = PeriodSummary(0, 0, 0.1, 117, 0.01, 0.011, 0.002, 1.05, 1.0, [9, 10], np.array([-0.2, -0.2]),
                       np.array([0.1, 0.2]), np.array([0.5, 0.5]), np.array([0, 1]))
    assert PeriodSummary.from_msg(to_ros_message(ps), "grid/period_summary", {9, 10}).iterations == 117
    gs = GridState(0, 0, 0.0, [2, 3], np.array([0.1, 0.2]), np.array([0.0, 0.1]), [9], np.array([0.7]))
    assert GridState.from_msg(to_ros_message(gs), "grid/state", NODES, {9}).bess_nodes == [9]


def test_nan_is_rejected_with_topic_and_reason():
    msg = to_ros_message(Setpoint(0, 1, 0.0, float("nan"), 0.0, 0.0, 0.0))
    with pytest.raises(MessageRejected) as err:
        Setpoint.from_msg(msg, "bess/node_9/setpoint")
    assert err.value.topic == "bess/node_9/setpoint" and "NaN" in err.value.reason


def test_infinite_setpoint_is_rejected_but_infinite_figures_are_not():
    with pytest.raises(MessageRejected, match="not finite"):
        Setpoint.from_msg(to_ros_message(Setpoint(0, 1, 0.0, math.inf, 0.0, 0.0, 0.0)), "t")
    Setpoint.from_msg(to_ros_message(Setpoint(0, 1, 0.0, 0.0, 0.0, math.inf, math.inf)), "t")


def test_wrong_length_is_rejected():
    msg = zone_msg()
    msg.data = list(msg.data)[:-1]
    with pytest.raises(MessageRejected, match="wrong length"):
        ZoneMeasurement.from_msg(msg, "grid/zone_9/measurement", NODES)
    short = zone_msg(bus_voltage_pu=np.array([1.0, 1.0]))
    with pytest.raises(MessageRejected, match="bus_voltage_pu"):
        ZoneMeasurement.from_msg(short, "grid/zone_9/measurement", NODES)


def test_unknown_node_and_bess_are_rejected():
    with pytest.raises(MessageRejected, match="unknown node"):
        ZoneMeasurement.from_msg(zone_msg(zone_nodes=[4, 5, 99]), "grid/zone_9/measurement", NODES)
    gs = GridState(0, 0, 0.0, [2], np.array([0.1]), np.array([0.0]), [11], np.array([0.7]))
    with pytest.raises(MessageRejected, match="unknown BESS node"):
        GridState.from_msg(to_ros_message(gs), "grid/state", NODES, {9, 10})


def test_wrong_layout_is_rejected():
    msg = to_ros_message(Setpoint(0, 1, 0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(MessageRejected, match="layout"):
        ZoneMeasurement.from_msg(msg, "grid/zone_9/measurement", NODES)


def test_stale_round_is_rejected():
    check_fresh("t", (3, 2), (3, 2))
    check_fresh("t", (4, 0), (3, 9))
    with pytest.raises(MessageRejected, match="stale"):
        check_fresh("t", (3, 1), (3, 2))
    with pytest.raises(MessageRejected, match="stale"):
        check_fresh("t", (2, 50), (3, 0))


def _all_messages():
    return [Setpoint(0, 1, 0.0, 0.1, -0.2, math.inf, 3.0),
            Multipliers(2, 3, 1.5, [4, 5], np.array([1.0, 2.0]), np.array([3.0, 4.0])),
            Multipliers(2, 3, 1.5, [], np.array([]), np.array([])),
            ZoneMeasurement.from_msg(zone_msg(), "t", NODES),
            GridState(0, 0, 0.0, [2, 3], np.array([0.1, 0.2]), np.array([0.0, 0.1]), [9], np.array([0.7])),
            PeriodSummary(5, 0, 300.5, 17, 0.02, 0.021, 0.003, 1.04, 0.98, [9, 10], np.array([0.1, 0.2]),
                          np.array([0.0, -0.1]), np.array([0.5, 0.6]), np.array([2, 0]))]


def _same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a._blocks(), b._blocks(), strict=True)) and \
        (a.period, a.iteration, a.stamp_s) == (b.period, b.iteration, b.stamp_s)


def test_cdr_bytes_are_the_float64_multi_array_that_rclpy_and_rosbags_read():
    from rclpy.serialization import deserialize_message, serialize_message
    from rosbags.typesys import Stores, get_typestore
    from std_msgs.msg import Float64MultiArray

    store = get_typestore(Stores.ROS2_JAZZY)
    for m in _all_messages():
        raw = m.to_cdr()
        assert deserialize_message(raw, Float64MultiArray) == to_ros_message(m)
        seen = store.deserialize_cdr(raw, "std_msgs/msg/Float64MultiArray")
        assert [d.label for d in seen.layout.dim] == [d.label for d in to_ros_message(m).layout.dim]
        assert _same(type(m).from_msg(seen, "t"), m)
        # rclpy's own serialisation (its padding bytes are not zeroed) decodes to the same message
        assert _same(type(m).from_msg(serialize_message(to_ros_message(m)), "t"), m)
        assert _same(type(m).from_msg(raw, "t"), m)


def test_malformed_cdr_is_rejected_naming_the_topic():
    raw = Setpoint(0, 1, 0.0, 0.1, 0.2, 0.0, 0.0).to_cdr()
    for bad in (raw[:-8], raw[:10], b"\x01\x00" + raw[2:], raw[:4] + b"\xff\xff\xff\x7f" + raw[8:], b""):
        with pytest.raises(MessageRejected, match="bess/node_9/setpoint"):
            Setpoint.from_msg(bad, "bess/node_9/setpoint")


def test_same_length_message_with_another_layout_is_not_taken_for_a_known_one():
    good = Setpoint(0, 1, 0.0, 0.1, 0.2, 0.0, 0.0).to_cdr()
    Setpoint.from_msg(good, "t")  # the decoder now knows this prefix
    relabelled = good.replace(b"p_setpoint_pu:pu", b"p_setpoint_pu:MW")
    assert len(relabelled) == len(good)
    with pytest.raises(MessageRejected, match="p_setpoint_pu:MW"):
        Setpoint.from_msg(relabelled, "t")
    nan = Setpoint(0, 1, 0.0, math.nan, 0.2, 0.0, 0.0).to_cdr()
    with pytest.raises(MessageRejected, match="NaN"):
        Setpoint.from_msg(nan, "t")


class _StubNode:
    """Just what DiagnosticsPublisher and diagnostic() use of a node."""

    def __init__(self, period_s: float) -> None:
        from rclpy.clock import Clock

        self.period_s, self.sent, self._clock = period_s, [], Clock()

    def get_parameter(self, name):
        assert name == "diagnostics_period_s"
        return type("P", (), {"value": self.period_s})()

    def create_publisher(self, *args):
        return type("Pub", (), {"publish": lambda _, msg: self.sent.append(msg)})()

    def destroy_publisher(self, pub):
        pass

    def get_clock(self):
        return self._clock

    def get_fully_qualified_name(self):
        return "/bess_ctrl_9"

    def get_name(self):
        return "bess_ctrl_9"


def test_ok_diagnostics_are_throttled_per_concern_but_warnings_and_forced_reports_go_out_at_once():
    from grid_sim_node.ros.common import OK, WARN, DiagnosticsPublisher, Entities

    node = _StubNode(period_s=3600.0)
    diag = DiagnosticsPublisher(node, Entities(node), hardware_id="bess_9")
    assert diag.publish(OK, "rounds", "period done", {"period": 0})
    assert not diag.publish(OK, "rounds", "period done", {"period": 1})
    assert not diag.publish(OK, "rounds", "period done", {"period": 2})
    assert diag.publish(OK, "authentication", "keys loaded", {})  # another concern: its own throttle
    assert diag.publish(WARN, "neighbours", "missing neighbour multipliers", {"period": 3})
    assert diag.publish(OK, "rounds", "period done", {"period": 4}, force=True)
    assert [m.status[0].message for m in node.sent] == ["period done", "keys loaded", "missing neighbour multipliers",
                                                        "period done"]
    # named as diagnostic_updater names its tasks, so the aggregator groups them by node and concern
    assert [m.status[0].name for m in node.sent] == ["bess_ctrl_9: rounds", "bess_ctrl_9: authentication",
                                                     "bess_ctrl_9: neighbours", "bess_ctrl_9: rounds"]
    assert {m.status[0].hardware_id for m in node.sent} == {"bess_9"}
    skipped = [{kv.key: kv.value for kv in m.status[0].values}["ok_reports_skipped"] for m in node.sent]
    assert skipped == ["0", "0", "0", "2"]
    stub = _StubNode(period_s=0.0)
    every = DiagnosticsPublisher(stub, Entities(stub))
    assert all(every.publish(OK, "rounds", "period done", {"period": t}) for t in range(5))
