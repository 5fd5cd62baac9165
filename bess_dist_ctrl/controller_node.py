"""One BESS zone controller as a managed ROS 2 node (``bess_ctrl_<N>``), a thin layer over ZoneAgent.

Subscribes only to ``grid/zone_<N>/measurement`` and the neighbour zones' ``bess/node_<M>/multipliers``;
publishes ``bess/node_<N>/multipliers``, ``bess/node_<N>/setpoint`` and ``diagnostics``.

Round (mirrors ``DistributedController.solve_period``):
- measurement (t, 0): ``begin_period``; publish multipliers (t, 1).
- measurement (t, k >= 1): ``update(v)`` -> (dV, residual); publish multipliers (t, k + 1).
- when all neighbour multipliers (t, k) are in: ``compute_setpoint`` (clipped by ``ZoneAgent.limit``)
  and publish setpoint (t, k) carrying the (dV, residual) of update k - 1 (``+inf`` for k = 1).
The plant decides when the period ends; a setpoint computed after the last update is speculative
and simply not applied (``compute_setpoint`` only caches the iterate, so the agent state stays
identical to the in-process loop).

If a neighbour stays silent for ``neighbour_timeout_s`` (steady clock) its last packet (or zeros) is
used, it is not waited for again until it speaks, and the controller reports "missing neighbour"
in diagnostics. Deactivating publishes a hold
setpoint (iteration 0) at ``limit(0, 0)`` and stops answering.
"""

from __future__ import annotations

import math
import time

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from std_msgs.msg import Float64MultiArray

from bess_dist_ctrl.distributed import zone_period_data
from bess_dist_ctrl.dual_ascent import ZoneAgent, ZonePeriodData
from bess_dist_ctrl.problem import period_problem
from bess_dist_ctrl.ros_common import (
    OK,
    WARN,
    DiagnosticsPublisher,
    activate_when_matched,
    declare_common,
    load_config,
)
from bess_dist_ctrl.runs import step_rule
from bess_dist_ctrl.zones import build_zone_models
from bess_msgs_py import topics
from bess_msgs_py.messages import MessageRejected, Multipliers, Setpoint, ZoneMeasurement, check_fresh
from grid_sim_node.config import ConfigError
from grid_sim_node.feeder import Feeder

CLIP_TOL = 1e-12


class ZoneControllerNode(LifecycleNode):
    """Managed controller of one BESS zone."""

    def __init__(self) -> None:
        super().__init__("bess_ctrl")
        declare_common(self)
        self.declare_parameter("bess_node", 0)
        self.declare_parameter("mode", "distributed")
        self.declare_parameter("neighbour_timeout_s", 5.0)
        self.active = False
        self.rejected = 0

    # --- lifecycle ---------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            cfg = load_config(self)
            bess_node = int(self.get_parameter("bess_node").value)
            if bess_node not in cfg.bess.nodes:
                raise ConfigError("parameter", "bess_node", f"expected one of {list(cfg.bess.nodes)}, got {bess_node}")
            mode = self.get_parameter("mode").value
            if mode not in ("distributed", "paper_exact"):
                raise ConfigError("parameter", "mode", f"expected distributed or paper_exact, got {mode!r}")
        except ConfigError as err:
            self.get_logger().error(str(err))
            return TransitionCallbackReturn.FAILURE
        self.cfg = cfg
        self.bess_node = bess_node
        zone_id = cfg.bess.nodes.index(bess_node)
        self.model = build_zone_models(cfg, Feeder(cfg.buses))[zone_id]
        self.agent = ZoneAgent(self.model, step_rule(cfg, mode))
        self.neighbours = [cfg.bess.nodes[z] for z in self.model.neighbour_zones]
        self.neighbour_zone = {cfg.bess.nodes[z]: z for z in self.model.neighbour_zones}
        # node numbers each neighbour's packet must carry: its nodes adjacent to this zone
        self.expected_from = {nb: {int(v) + 2 for v, z in zip(self.model.remote_nodes, self.model.remote_zone,
                                                               strict=True) if z == zone}
                              for nb, zone in self.neighbour_zone.items()}
        self.zone_nodes = self.model.node_numbers
        self.valid_nodes = set(range(1, cfg.buses.n_nodes + 1))
        self.timeout_s = float(self.get_parameter("neighbour_timeout_s").value)
        self.mult_pub = self.create_publisher(Float64MultiArray, topics.multipliers(bess_node), topics.ROUND_QOS)
        self.sp_pub = self.create_publisher(Float64MultiArray, topics.setpoint(bess_node), topics.ROUND_QOS)
        self.diagnostics = DiagnosticsPublisher(self)
        self.create_subscription(Float64MultiArray, topics.zone_measurement(bess_node), self._on_measurement,
                                 topics.ROUND_QOS, raw=True)
        for nb in self.neighbours:
            self.create_subscription(Float64MultiArray, topics.multipliers(nb),
                                     lambda msg, nb=nb: self._on_multipliers(nb, msg), topics.ROUND_QOS,
                                     raw=True)
        self.create_timer(0.2, self._check_neighbours, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.period = -1
        self.waiting = 0  # iteration whose setpoint is due (neighbour packets awaited)
        self.packets: dict[tuple[int, int], dict[int, Multipliers]] = {}
        self.last_packet: dict[int, Multipliers] = {}
        self.silent: set[int] = set()  # neighbours that timed out: not waited for until they speak again
        self.report = (math.inf, math.inf)
        self.wait_since = 0.0
        self.stats = {"clipped": 0, "voltage_violations": 0, "missing_neighbour_events": 0, "iterations": 0}
        self.data: ZonePeriodData | None = None
        self.get_logger().info(f"configured: BESS {bess_node}, zone nodes {self.zone_nodes}, "
                               f"neighbours {self.neighbours}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Answer rounds once the plant, the neighbours and the recorder are matched on both topics."""
        return activate_when_matched(self, {self.mult_pub: len(self.neighbours), self.sp_pub: 1})

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Leave the BESS at a safe setpoint: P = Q = 0, clipped into the limits of the current period."""
        self.active = False
        p, q = self.agent.limit(0.0, 0.0) if self.data is not None else (0.0, 0.0)
        stamp = self.get_clock().now().nanoseconds * 1e-9
        self.sp_pub.publish(Setpoint(max(self.period, 0), 0, stamp, p, q, 0.0, 0.0).to_cdr())
        self.diagnostics.publish(WARN, "deactivated: holding safe setpoint", {"p_setpoint_pu": p, "q_setpoint_pu": q})
        return TransitionCallbackReturn.SUCCESS

    # --- callbacks ---------------------------------------------------------------------------------
    def _reject(self, err: MessageRejected) -> None:
        self.rejected += 1
        self.get_logger().warn(f"rejected: {err}")

    def _on_measurement(self, msg: bytes) -> None:
        topic = topics.zone_measurement(self.bess_node)
        if not self.active:
            return
        try:
            m = ZoneMeasurement.from_msg(msg, topic, self.valid_nodes)
            if m.zone_nodes != self.zone_nodes:
                raise MessageRejected(topic, f"zone nodes {m.zone_nodes} are not this zone's {self.zone_nodes}")
            if m.iteration == 0:
                if m.period <= self.period:
                    raise MessageRejected(topic, f"stale: period {m.period} already started")
            else:
                check_fresh(topic, (m.period, m.iteration), (self.period, self.waiting))
                if (m.period, m.iteration) != (self.period, self.waiting):
                    raise MessageRejected(topic, f"unexpected round {(m.period, m.iteration)}")
        except MessageRejected as err:
            self._reject(err)
            return
        if m.iteration == 0:
            self._begin_period(m)
            nxt = 1
        else:
            dv, res = self.agent.update(m.bus_voltage_pu)
            self.report = (dv, res)
            self.stats["iterations"] = m.iteration
            cfg = self.cfg
            self.stats["voltage_violations"] += int(np.sum((m.bus_voltage_pu > cfg.v_upper_pu + 1e-9)
                                                           | (m.bus_voltage_pu < cfg.v_lower_pu - 1e-9)))
            nxt = m.iteration + 1
        self.waiting = nxt
        self.stamp = m.stamp_s
        self.mult_pub.publish(self._own_multipliers(nxt).to_cdr())
        self.wait_since = time.monotonic()
        self._try_compute()

    def _begin_period(self, m: ZoneMeasurement) -> None:
        if self.period >= 0:
            self._publish_period_diagnostics()
        cfg = self.cfg
        k = len(cfg.bess.nodes)
        energy = np.zeros(k)
        energy[self.model.zone_id] = m.energy_puh
        m_nodes = cfg.buses.n_nodes - 1
        p_base = np.zeros(m_nodes)
        q_base = np.zeros(m_nodes)
        p_base[self.model.nodes] = m.p_base_pu
        q_base[self.model.nodes] = m.q_base_pu
        # only this zone's entries are read by zone_period_data
        self.data = zone_period_data(self.model, period_problem(cfg, p_base, q_base, energy))
        self.agent.begin_period(self.data)
        self.period = m.period
        self.report = (math.inf, math.inf)
        self.stats = {"clipped": 0, "voltage_violations": 0, "missing_neighbour_events": 0, "iterations": 0}
        self.packets = {key: v for key, v in self.packets.items() if key[0] >= m.period}

    def _own_multipliers(self, k: int) -> Multipliers:
        values = self.agent.boundary_multipliers()
        return Multipliers(self.period, k, self.stamp, self.model.boundary_node_numbers, values[0], values[1])

    def _on_multipliers(self, nb: int, msg: bytes) -> None:
        topic = topics.multipliers(nb)
        try:
            mm = Multipliers.from_msg(msg, topic, self.valid_nodes)
            lacking = self.expected_from[nb] - set(mm.boundary_nodes)
            if lacking:
                raise MessageRejected(topic, f"lacks boundary nodes {sorted(lacking)} adjacent to this zone")
            if mm.period < self.period:  # speculative packet of a period that has ended: not an error
                self.stats["late_packets"] = self.stats.get("late_packets", 0) + 1
                return
            if mm.period == self.period:
                check_fresh(topic, (mm.period, mm.iteration), (self.period, self.waiting))
        except MessageRejected as err:
            self._reject(err)
            return
        self.silent.discard(nb)
        self.packets.setdefault((mm.period, mm.iteration), {})[nb] = mm
        self.last_packet[nb] = mm
        if self.active:
            self._try_compute()

    def _try_compute(self, force: bool = False) -> None:
        key = (self.period, self.waiting)
        if self.period < 0 or self.waiting == 0 or getattr(self, "_computed", None) == key:
            return
        got = self.packets.get(key, {})
        missing = [nb for nb in self.neighbours if nb not in got and nb not in self.silent]
        if missing and not force:
            return
        packets = {}
        for nb in self.neighbours:
            mm = got.get(nb) or self.last_packet.get(nb)
            if mm is None:  # never heard of: zero multipliers at its boundary
                nodes = sorted(self.expected_from[nb])
                packets[self.neighbour_zone[nb]] = (nodes, np.zeros((2, len(nodes))))
            else:
                packets[self.neighbour_zone[nb]] = mm.packet()
        it = self.agent.compute_setpoint(self.agent.remote_from_packets(packets))
        raw_p, raw_q = it.p_pu[self.model.bess_local], it.q_pu[self.model.bess_local]
        p, q = self.agent.limit(it.p_setpoint_pu, it.q_setpoint_pu)  # belt and braces: never out of limits
        if abs(p - raw_p) > CLIP_TOL or abs(q - raw_q) > CLIP_TOL:
            self.stats["clipped"] += 1
        self.sp_pub.publish(Setpoint(self.period, self.waiting, self.stamp, p, q, *self.report).to_cdr())
        self.packets.pop(key, None)
        self._computed = key  # ``waiting`` stays until the measurement of this round arrives

    def _check_neighbours(self) -> None:
        if not self.active or self.period < 0 or getattr(self, "_computed", None) == (self.period, self.waiting):
            return
        if time.monotonic() - self.wait_since > self.timeout_s:
            got = self.packets.get((self.period, self.waiting), {})
            missing = [nb for nb in self.neighbours if nb not in got]
            self.silent.update(missing)
            self.stats["missing_neighbour_events"] += 1
            self.diagnostics.publish(WARN, "missing neighbour multipliers; using last known",
                                     {"period": self.period, "iteration": self.waiting, "missing": missing})
            self._try_compute(force=True)

    def _publish_period_diagnostics(self, force: bool = False) -> None:
        s = self.stats
        converged = (self.report[0] < self.cfg.control.stop_voltage_change_pu
                     and self.report[1] < self.cfg.control.stop_primal_residual_pu)
        level = OK if converged and not s["missing_neighbour_events"] and not self.rejected else WARN
        self.diagnostics.publish(level, "period done", {
            "period": self.period, "converged": converged, "max_voltage_change_pu": self.report[0],
            "primal_residual_pu": self.report[1], "rejected_messages": self.rejected, **s}, force=force)

    def close(self) -> None:
        """Last diagnostics on shutdown."""
        if getattr(self, "period", -1) >= 0:
            self._publish_period_diagnostics(force=True)


def main() -> int:
    from bess_dist_ctrl.ros_common import run_node

    return run_node(ZoneControllerNode)
