"""Every check of a packet's decode, on CDR bytes as the nodes receive them (ROS-free).

The decode keeps what it validated once per layout and per distinct node-number block (messages.py), so each
malformed packet is sent right after an accepted one of the same layout and nodes: a check skipped because the
same layout or the same nodes were seen before would let it through.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bess_msgs_py import cdr
from bess_msgs_py.errors import MessageRejected
from bess_msgs_py.messages import Multipliers, Setpoint, ZoneMeasurement

NODES = set(range(1, 38))
TOPIC = "grid/zone_33/measurement"


def _measurement(**changes: object) -> ZoneMeasurement:
    fields = dict(period=3, iteration=5, stamp_s=180.0, zone_nodes=[29, 30, 31], bus_voltage_pu=np.full(3, 1.03),
                  p_base_pu=np.full(3, 0.1), q_base_pu=np.full(3, 0.05), energy_puh=0.7)
    fields.update(changes)
    return ZoneMeasurement(**fields)


def _with_value(raw: bytes, index: int, value: float) -> bytes:
    """The packet with its ``index``-th float64 replaced (meta first: period, iteration, stamp)."""
    view = cdr.decode(raw)
    data = view.data.copy()
    data[index] = value
    return cdr.encode(view.dims, data)


GOOD = _measurement().to_cdr()
VOLTAGE_AT = 3 + 3  # meta, then the three node numbers, then the voltages


@pytest.mark.parametrize(("raw", "reason"), [
    (_with_value(GOOD, VOLTAGE_AT, math.nan), "NaN"),
    (_with_value(GOOD, VOLTAGE_AT, math.inf), "not finite"),
    (_with_value(GOOD, 0, math.inf), "bad meta"),
    (_with_value(GOOD, 2, -math.inf), "bad meta"),
    (_with_value(GOOD, 0, -1.0), "bad meta"),
    (_with_value(GOOD, 1, 2.5), "bad meta"),
    (_with_value(GOOD, 3, 29.5), "must be integers"),
    (_measurement(zone_nodes=[29, 30, 99]).to_cdr(), "unknown node"),
    (_measurement(bus_voltage_pu=np.array([1.0, 0.0, 1.0])).to_cdr(), "non-positive voltage"),
    (_measurement(bus_voltage_pu=np.array([1.0, 1.0])).to_cdr(), "bus_voltage_pu"),
])
def test_each_malformed_measurement_is_rejected_right_after_an_accepted_one(raw, reason):
    accepted = ZoneMeasurement.from_msg(GOOD, TOPIC, NODES)
    assert accepted.zone_nodes == [29, 30, 31] and accepted.energy_puh == 0.7
    with pytest.raises(MessageRejected, match=reason):
        ZoneMeasurement.from_msg(raw, TOPIC, NODES)
    again = ZoneMeasurement.from_msg(GOOD, TOPIC, NODES)
    np.testing.assert_array_equal(again.bus_voltage_pu, accepted.bus_voltage_pu)


def test_node_numbers_checked_against_each_callers_own_set():
    """The same node block, accepted for one set of valid nodes, is still checked against another."""
    assert ZoneMeasurement.from_msg(GOOD, TOPIC, NODES).zone_nodes == [29, 30, 31]
    with pytest.raises(MessageRejected, match="unknown node"):
        ZoneMeasurement.from_msg(GOOD, TOPIC, {1, 2, 29})
    assert ZoneMeasurement.from_msg(GOOD, TOPIC, None).zone_nodes == [29, 30, 31]


def test_the_returned_node_list_is_the_callers_own():
    first = ZoneMeasurement.from_msg(GOOD, TOPIC, NODES)
    first.zone_nodes.append(99)
    assert ZoneMeasurement.from_msg(GOOD, TOPIC, NODES).zone_nodes == [29, 30, 31]


def test_infinite_convergence_figures_pass_and_infinite_setpoints_do_not_in_either_order():
    figures = Setpoint(0, 1, 0.0, 0.1, 0.0, math.inf, math.inf).to_cdr()
    infinite_p = Setpoint(0, 1, 0.0, math.inf, 0.0, 0.0, 0.0).to_cdr()
    for _ in range(2):
        assert math.isinf(Setpoint.from_msg(figures, "t").primal_residual_pu)
        with pytest.raises(MessageRejected, match="p_setpoint_pu"):
            Setpoint.from_msg(infinite_p, "t")


def test_a_layout_seen_before_is_still_checked_for_length_and_labels():
    good = Multipliers(0, 1, 0.0, [4, 5], np.full(2, 0.01), np.full(2, 0.02)).to_cdr()
    Multipliers.from_msg(good, "t", NODES)
    view = cdr.decode(good)
    with pytest.raises(MessageRejected, match="wrong length"):
        Multipliers.from_msg(cdr.encode(view.dims, view.data[:-1]), "t", NODES)
    relabelled = (view.dims[0], ("boundary_nodes:node", 2, 2), ("nu:pu", 2, 2), ("rho:pu", 2, 2))
    with pytest.raises(MessageRejected, match="block"):
        Multipliers.from_msg(cdr.encode(relabelled, view.data), "t", NODES)


def test_a_genuinely_tagged_packet_is_still_checked_after_its_tag(tmp_path):
    """A lying but keyed neighbour: its tag verifies, the decode after it must still refuse the values (the tagged
    path hands the decode the same data dims object every time, so this is the cached-layout path)."""
    from bess_msgs_py.auth import Authenticator, create_keystore

    create_keystore(tmp_path, [("bess_ctrl_9", "bess_ctrl_10")])
    sender, receiver = Authenticator.load(tmp_path, "bess_ctrl_9"), Authenticator.load(tmp_path, "bess_ctrl_10")
    topic = "bess/node_9/multipliers"

    def tagged(nu: float) -> bytes:
        msg = Multipliers(0, 1, 0.0, [4, 5], np.array([0.01, nu]), np.full(2, 0.02))
        return sender.sign(topic, *msg.dims_and_data(), ["bess_ctrl_10"])

    for _ in range(2):
        good = Multipliers.from_msg(receiver.verify(topic, tagged(0.01), "bess_ctrl_9"), topic, NODES)
        assert good.boundary_nodes == [4, 5]
        with pytest.raises(MessageRejected, match="NaN"):
            Multipliers.from_msg(receiver.verify(topic, tagged(math.nan), "bess_ctrl_9"), topic, NODES)


def test_layouts_of_several_sizes_alternating_are_each_checked():
    """One plan per layout and size (the zones of a container receive measurements of different sizes): a
    malformed packet of either size is refused right after accepted ones of both."""
    small, large = GOOD, _measurement(zone_nodes=[4, 5, 6, 7], bus_voltage_pu=np.full(4, 1.02),
                                      p_base_pu=np.zeros(4), q_base_pu=np.zeros(4)).to_cdr()
    for raw, voltage_at in ((small, VOLTAGE_AT), (large, 3 + 4)):
        assert ZoneMeasurement.from_msg(small, TOPIC, NODES).zone_nodes == [29, 30, 31]
        assert ZoneMeasurement.from_msg(large, TOPIC, NODES).zone_nodes == [4, 5, 6, 7]
        with pytest.raises(MessageRejected, match="NaN"):
            ZoneMeasurement.from_msg(_with_value(raw, voltage_at, math.nan), TOPIC, NODES)
        view = cdr.decode(raw)
        with pytest.raises(MessageRejected, match="wrong length"):
            ZoneMeasurement.from_msg(cdr.encode(view.dims, view.data[:-1]), TOPIC, NODES)
        for byte in (0, 1):  # the encapsulation (CDR little endian) is checked on a known layout too
            flipped = bytearray(raw)
            flipped[byte] ^= 0x02
            with pytest.raises(MessageRejected, match="not CDR little endian"):
                ZoneMeasurement.from_msg(bytes(flipped), TOPIC, NODES)
