"""The plant as a managed ROS 2 node: power flow + BESS fleet, sim-time master (/clock), round keeper.

Per period ``t`` (sim time ``t * period_s``; the stamp of iteration ``k``'s messages adds ``k`` ms so every
round has its own stamp; ``/clock`` ticks once per period, at its start, and once more at the end of the
case, not per iteration, because every tick wakes every node; end-of-period messages carry their own
stamp, half an iteration stamp after the last iteration):

- distributed: publish ``grid/zone_<N>/measurement`` (t, 0) with the period data; then for each
  k = 1, 2, ...: wait for all setpoints (t, k); if k > 1 and every controller's figures of update
  k-1 meet the stop rule (or k-1 = max_iterations) the period ended at k-1 (setpoints (t, k) were
  speculative and are not applied); else apply them (Plant.measure) and publish the zone
  measurements and ``grid/bus_voltage`` (t, k). This is exactly the agent-call sequence of
  ``DistributedController.solve_period``.
- centralized: publish ``grid/state`` (t, 0), wait for all setpoints (t, 1), apply, end period.
- none: apply zero setpoints, end period.

Ending a period: ``Plant.advance``, ``grid/period_summary``, ``sensor_msgs/BatteryState`` per BESS
(percentage = SoC as 0..1; power is in the setpoint/summary arrays) and diagnostics.

A setpoint with iteration 0 is a *hold*: its controller was deactivated; the plant keeps applying
that setpoint and counts the controller as converged until it sends a regular setpoint again.
"""

from __future__ import annotations

import time

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import BatteryState
from std_msgs.msg import Float64MultiArray

from bess_dist_ctrl.problem import period_problem, regulation_cost
from bess_dist_ctrl.ros_common import CASES, OK, WARN, DiagnosticsPublisher, declare_common, load_config
from bess_dist_ctrl.zones import build_zone_models
from bess_msgs_py import topics
from bess_msgs_py.messages import (
    BusVoltage,
    GridState,
    MessageRejected,
    PeriodSummary,
    Setpoint,
    ZoneMeasurement,
    check_fresh,
)
from grid_sim_node.config import MINUTES_PER_DAY, ConfigError
from grid_sim_node.feeder import Feeder
from grid_sim_node.plant import PLANT_MODELS, Plant, PlantMeasurement
from grid_sim_node.scenario import minute_injections, static_injections

MODES = ("none", "centralized", "distributed")
ITERATION_STAMP_S = 1e-3
START_SETTLE_S = 0.5
UNCONTROLLED_PACE_S = 0.005


class GridSimNode(LifecycleNode):
    """Managed plant node (``grid_sim``)."""

    def __init__(self) -> None:
        super().__init__("grid_sim")
        declare_common(self)
        self.declare_parameter("case", "static")
        self.declare_parameter("mode", "distributed")
        self.declare_parameter("plant_model", "lindistflow")
        self.declare_parameter("periods", 0)  # 0 = the whole case
        self.rejected = 0
        self.active = False
        self.done = False

    # --- lifecycle ---------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.cfg = load_config(self)
            self.case = self.get_parameter("case").value
            self.mode = self.get_parameter("mode").value
            model = self.get_parameter("plant_model").value
            periods = int(self.get_parameter("periods").value)
            if self.case not in CASES:
                raise ConfigError("parameter", "case", f"expected one of {CASES}, got {self.case!r}")
            if self.mode not in MODES:
                raise ConfigError("parameter", "mode", f"expected one of {MODES}, got {self.mode!r}")
            if model not in PLANT_MODELS:
                raise ConfigError("parameter", "plant_model", f"expected one of {PLANT_MODELS}, got {model!r}")
            full = 1 if self.case == "static" else MINUTES_PER_DAY
            if not 0 <= periods <= full:
                raise ConfigError("parameter", "periods", f"expected 0..{full}, got {periods}")
        except ConfigError as err:
            self.get_logger().error(str(err))
            return TransitionCallbackReturn.FAILURE
        self.n_periods = periods or full
        cfg = self.cfg
        feeder = Feeder(cfg.buses)
        soc0 = cfg.static.soc_initial if self.case == "static" else cfg.day_soc_initial
        self.plant = Plant(cfg, feeder, model, soc0)
        self.r_bb = feeder.r_block(np.asarray(cfg.bess.nodes) - 2)
        self.bess_nodes = list(cfg.bess.nodes)
        self.held: dict[int, tuple[float, float]] = {}  # BESS node -> (P, Q) held for a deactivated controller
        self.zone_nodes = {b: [v for v in cfg.zones[b] if v > 1] for b in self.bess_nodes}
        self.zone_index = {b: np.asarray(nodes) - 2 for b, nodes in self.zone_nodes.items()}  # into p_base
        self.all_nodes = list(range(1, cfg.buses.n_nodes + 1))
        self.neighbour_count = {b: len(m.neighbour_zones)
                                for b, m in zip(self.bess_nodes, build_zone_models(cfg, feeder), strict=True)}
        self.clock_pub = self.create_publisher(ClockMsg, topics.CLOCK, topics.CLOCK_QOS)
        self.diagnostics = DiagnosticsPublisher(self)
        self.voltage_pub = self.create_publisher(Float64MultiArray, topics.BUS_VOLTAGE, topics.ROUND_QOS)
        self.summary_pub = self.create_publisher(Float64MultiArray, topics.PERIOD_SUMMARY, topics.ROUND_QOS)
        self.state_pub = self.create_publisher(Float64MultiArray, topics.GRID_STATE, topics.ROUND_QOS)
        self.zone_pubs = {b: self.create_publisher(Float64MultiArray, topics.zone_measurement(b), topics.ROUND_QOS)
                          for b in self.bess_nodes}
        self.battery_pubs = {b: self.create_publisher(BatteryState, topics.battery_state(b), topics.ROUND_QOS)
                             for b in self.bess_nodes}
        for b in self.bess_nodes:
            self.create_subscription(Float64MultiArray, topics.setpoint(b),
                                     lambda msg, b=b: self._on_setpoint(b, msg), topics.ROUND_QOS,
                                     raw=True)
        self.get_logger().info(f"configured: case={self.case} mode={self.mode} plant={model} periods={self.n_periods}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = True
        self._start_timer = self.create_timer(0.05, self._try_start, clock=Clock(clock_type=ClockType.STEADY_TIME))
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        return TransitionCallbackReturn.SUCCESS

    # --- the case ----------------------------------------------------------------------------------
    def _try_start(self) -> None:
        """Start period 0 once every round topic has all its subscribers (controllers + recorder).

        The round topics are volatile: a message published before its subscriber matched is lost to
        it, so every topic of the round is checked, the controllers' too.
        """
        rec = int(self.get_parameter("expected_recorders").value)
        distributed = self.mode == "distributed"
        ok = all(p.get_subscription_count() >= int(distributed) + rec for p in self.zone_pubs.values())
        ok &= self.state_pub.get_subscription_count() >= (1 if self.mode == "centralized" else 0) + rec
        ok &= all(p.get_subscription_count() >= rec
                  for p in (self.summary_pub, self.voltage_pub, *self.battery_pubs.values()))
        if self.mode != "none":
            for b in self.bess_nodes:
                setpoint = self.resolve_topic_name(topics.setpoint(b))
                ok &= self.count_publishers(setpoint) >= 1 and self.count_subscribers(setpoint) >= 1 + rec
                if distributed:
                    ok &= (self.count_subscribers(self.resolve_topic_name(topics.multipliers(b)))
                           >= self.neighbour_count[b] + rec)
        if not ok:
            self._ready_since = None
            return
        # graph-level presence is not yet a DDS match everywhere: let discovery settle for a moment
        now = time.monotonic()
        self._ready_since = getattr(self, "_ready_since", None) or now
        if now - self._ready_since < START_SETTLE_S:
            return
        self._start_timer.cancel()
        self.destroy_timer(self._start_timer)
        self._start_case()

    def _stamp(self, k: int) -> float:
        return self.t * self.cfg.control.period_s + k * ITERATION_STAMP_S

    def _publish_clock(self, stamp_s: float) -> None:
        msg = ClockMsg()
        msg.clock = _time_msg(stamp_s)
        self.clock_pub.publish(msg)

    def _begin_period(self, t: int) -> None:
        self.t = t
        self.k = 0
        self.setpoints: dict[int, dict[int, Setpoint]] = {}
        self.last: tuple[np.ndarray, np.ndarray, PlantMeasurement] | None = None
        p_base, q_base = static_injections(self.cfg) if self.case == "static" else minute_injections(self.cfg, t)
        self.plant.set_operating_point(p_base, q_base)
        self.problem = period_problem(self.cfg, p_base, q_base, self.plant.energy_puh)
        stamp = self._stamp(0)
        self._publish_clock(stamp)
        k_units = len(self.bess_nodes)
        if self.mode == "centralized":
            self.k = 1
            msg = GridState(t, 0, stamp, list(range(2, self.cfg.buses.n_nodes + 1)), p_base, q_base,
                            self.bess_nodes, self.plant.energy_puh.copy())
            self.state_pub.publish(msg.to_cdr())
        elif self.mode == "distributed":
            self.k = 1
            self._publish_zones(0, stamp, self.plant.measure(np.zeros(k_units), np.zeros(k_units)))

    def _start_case(self) -> None:
        """Period 0. Without controllers, a steady-clock timer paces one period per tick (a loop in one
        callback would starve the executor and outrun the recorder's reliable history)."""
        self.wall_start = time.perf_counter()
        self.total_iterations = 0
        if self.mode == "none":
            self._next_uncontrolled = 0
            self._pace_timer = self.create_timer(UNCONTROLLED_PACE_S, self._uncontrolled_period,
                                                 clock=Clock(clock_type=ClockType.STEADY_TIME))
        else:
            self._begin_period(0)

    def _uncontrolled_period(self) -> None:
        """One period with zero BESS setpoints (mode ``none``)."""
        if self.done or not self.active:
            return
        zeros = np.zeros(len(self.bess_nodes))
        self._begin_period(self._next_uncontrolled)
        self._next_uncontrolled += 1
        self._end_period(0, zeros, zeros, self.plant.measure(zeros, zeros))
        if self.done:
            self._pace_timer.cancel()

    def _regulation_cost(self, p_applied: np.ndarray) -> float:
        """Eq. (23) for the period's problem and the applied active power."""
        return regulation_cost(self.problem, self.r_bb, p_applied)

    def _publish_zones(self, k: int, stamp: float, measurement: PlantMeasurement) -> None:
        voltage = measurement.voltage_pu
        p_base, q_base = self.plant.p_base, self.plant.q_base
        for z, b in enumerate(self.bess_nodes):
            nodes = self.zone_nodes[b]
            idx = self.zone_index[b]
            msg = ZoneMeasurement(self.t, k, stamp, nodes, voltage[idx + 1], p_base[idx], q_base[idx],
                                  float(self.plant.energy_puh[z]))
            self.zone_pubs[b].publish(msg.to_cdr())
        self._publish_bus_voltage(k, stamp, measurement)

    def _publish_bus_voltage(self, k: int, stamp: float, measurement: PlantMeasurement) -> None:
        """grid/bus_voltage: every node voltage and the losses of iteration ``k``."""
        voltage = measurement.voltage_pu
        flow = measurement.flow
        self.voltage_pub.publish(BusVoltage(self.t, k, stamp, self.all_nodes, voltage,
                                            flow.loss_eq13_pu, flow.loss_physical_pu,
                                            self._regulation_cost(measurement.applied.p_pu)).to_cdr())

    def _on_setpoint(self, bess_node: int, msg: bytes) -> None:
        topic = topics.setpoint(bess_node)
        try:
            sp = Setpoint.from_msg(msg, topic)
            if sp.iteration == 0:  # hold from a deactivated controller: valid at any time after configure
                self.held[bess_node] = (sp.p_setpoint_pu, sp.q_setpoint_pu)
                self.get_logger().warn(f"BESS {bess_node} held at P={sp.p_setpoint_pu} Q={sp.q_setpoint_pu}")
                self._try_round()
                return
            if not self.active or self.done or not hasattr(self, "t"):
                raise MessageRejected(topic, "plant is not running a period")
            check_fresh(topic, (sp.period, sp.iteration), (self.t, self.k))
            if sp.period != self.t:
                raise MessageRejected(topic, f"setpoint for future period {sp.period}")
        except MessageRejected as err:
            self.rejected += 1
            self.get_logger().warn(f"rejected: {err}")
            return
        self.held.pop(bess_node, None)
        self.setpoints.setdefault(sp.iteration, {})[bess_node] = sp
        self._try_round()

    def _try_round(self) -> None:
        if self.mode == "none" or self.done or not hasattr(self, "t"):
            return
        got = self.setpoints.get(self.k, {})
        if not all(b in got or b in self.held for b in self.bess_nodes):
            return
        k = self.k
        p = np.array([got[b].p_setpoint_pu if b in got else self.held[b][0] for b in self.bess_nodes])
        q = np.array([got[b].q_setpoint_pu if b in got else self.held[b][1] for b in self.bess_nodes])
        c = self.cfg.control
        if self.mode == "centralized":
            self._end_period(1, p, q, self.plant.measure(p, q))
            return
        if k > 1:
            conv = all(b in self.held or (got[b].max_voltage_change_pu < c.stop_voltage_change_pu
                                          and got[b].primal_residual_pu < c.stop_primal_residual_pu)
                       for b in self.bess_nodes)
            if conv or k - 1 >= c.max_iterations:
                assert self.last is not None
                self._end_period(k - 1, *self.last, converged=conv)
                return
        measurement = self.plant.measure(p, q)
        self.last = (p, q, measurement)
        stamp = self._stamp(k)
        self._publish_zones(k, stamp, measurement)
        self.setpoints.pop(k, None)
        self.k = k + 1

    def _end_period(self, iterations: int, p: np.ndarray, q: np.ndarray, measurement: PlantMeasurement,
                    converged: bool = True) -> None:
        cfg = self.cfg
        if self.mode != "distributed":  # distributed publishes every iteration's voltages in _publish_zones
            self._publish_bus_voltage(iterations, self._stamp(iterations), measurement)
        regulation = self._regulation_cost(measurement.applied.p_pu)
        self.plant.advance(measurement.applied)
        v = measurement.voltage_pu
        stamp = self._stamp(max(iterations, 0)) + ITERATION_STAMP_S / 2
        summary = PeriodSummary(self.t, 0, stamp, iterations, measurement.flow.loss_eq13_pu,
                                measurement.flow.loss_physical_pu, regulation, float(v.max()), float(v.min()),
                                self.bess_nodes, measurement.applied.p_pu, measurement.applied.q_pu, self.plant.soc)
        self.summary_pub.publish(summary.to_cdr())
        for z, b in enumerate(self.bess_nodes):
            bat = BatteryState()
            bat.header.stamp = _time_msg(stamp)
            bat.header.frame_id = f"bess_{b}"
            bat.percentage = float(self.plant.soc[z])
            bat.present = True
            bat.power_supply_status = (BatteryState.POWER_SUPPLY_STATUS_DISCHARGING if measurement.applied.p_pu[z] > 0
                                       else BatteryState.POWER_SUPPLY_STATUS_CHARGING)
            bat.location = f"node {b}"
            self.battery_pubs[b].publish(bat)
        self.total_iterations += iterations
        violations = int(np.sum((v > cfg.v_upper_pu + 1e-9) | (v < cfg.v_lower_pu - 1e-9)))
        clipped = int(np.sum(measurement.applied.clipped))
        level = OK if converged and not violations and not self.rejected else WARN
        if not converged:
            level = WARN
        self.diagnostics.publish(level, "period done", {
            "period": self.t, "iterations": iterations, "converged": converged, "voltage_violations": violations,
            "v_max_pu": float(v.max()), "v_min_pu": float(v.min()), "plant_clipped_units": clipped,
            "rejected_messages": self.rejected, "held_units": sorted(self.held)}, force=self.t + 1 >= self.n_periods)
        if self.t + 1 < self.n_periods:
            if self.mode != "none":  # mode none is paced by its timer
                self._begin_period(self.t + 1)
        else:
            self.done = True
            self._publish_clock(stamp)  # sim time reaches the end of the case
            seconds = time.perf_counter() - self.wall_start
            self.diagnostics.publish(OK, "case complete", {
                "periods": self.n_periods, "total_iterations": self.total_iterations, "seconds": seconds}, force=True)
            self.get_logger().info(f"case complete: {self.n_periods} periods in {seconds:.3f} s")


def _time_msg(stamp_s: float) -> TimeMsg:
    """builtin_interfaces/Time of a sim time in seconds."""
    ns = round(stamp_s * 1e9)
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def main() -> int:
    from bess_dist_ctrl.ros_common import run_node

    return run_node(GridSimNode)

