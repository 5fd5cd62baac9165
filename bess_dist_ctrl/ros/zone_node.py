"""One BESS zone controller as a managed ROS 2 node (``bess_ctrl_<N>``): DDS in and out of
:class:`bess_dist_ctrl.control.rounds.ZoneRound`.

Subscribes only to ``grid/zone_<N>/measurement`` and the neighbour zones' ``bess/node_<M>/multipliers``;
publishes ``bess/node_<N>/multipliers``, ``bess/node_<N>/setpoint`` and ``diagnostics``. The node
holds no protocol logic: it decodes messages into events for the machine (with the steady clock's
time), turns a steady-clock timer into deadline events, and publishes the machine's actions.

Lifecycle, as in the ros2 lifecycle demos: configure creates the machine and every publisher,
subscription and timer; activate answers rounds once the plant, the neighbours and the recorders
are matched; deactivate holds the BESS at a safe setpoint; cleanup destroys what configure created;
shutdown does the same from any state.
"""

from __future__ import annotations

import time

from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from bess_dist_ctrl.control.dual_ascent import ZoneLimits
from bess_dist_ctrl.control.inprocess import step_rule
from bess_dist_ctrl.control.rounds import (
    DualBounds,
    NeighboursMissing,
    PlantLost,
    ZonePeriodReport,
    ZoneRound,
)
from bess_msgs_py import topics
from bess_msgs_py.errors import ConfigError, MessageRejected
from bess_msgs_py.messages import Multipliers, ZoneMeasurement
from grid_sim_node.choices import DISTRIBUTED, ZONE_MODES
from grid_sim_node.config import SystemConfig
from grid_sim_node.feeder import Feeder
from grid_sim_node.ros import timing
from grid_sim_node.ros.common import (
    ERROR,
    OK,
    ROUND_QOS,
    WARN,
    DiagnosticsPublisher,
    LiveParameters,
    ManagedNode,
    RejectionLog,
    Wire,
    activate_when_matched,
    choice_parameter,
    declare_number,
    integer_parameter,
    load_config,
    param_arguments,
    run_node,
    seconds_parameter,
)
from grid_sim_node.rounds import Rejected, Send
from grid_sim_node.zones import build_zone_models


class ZoneControllerNode(ManagedNode):
    """Managed controller of one BESS zone."""

    def __init__(self, name: str = "bess_ctrl", bess_node: int | None = None) -> None:
        """``bess_node``: set by a container holding several zones (else the ``bess_node`` parameter)."""
        options = {} if bess_node is None else {"parameter_overrides": [Parameter("bess_node", value=bess_node)]}
        super().__init__(name, **options)
        declare_number(self, "bess_node", 0, "node number of this controller's BESS (required)")
        self.declare_parameter("mode", DISTRIBUTED)
        declare_number(self, "neighbour_timeout_s", timing.NEIGHBOUR_TIMEOUT_S,
                       "steady s before a silent neighbour's last packet stands in (below the plant's deadline)")
        declare_number(self, "plant_timeout_s", timing.PLANT_TIMEOUT_S,
                       "steady s without a measurement before the plant is reported lost (ERROR)")
        declare_number(self, "catch_up_s", timing.CATCH_UP_S,
                       "steady s a zone collects measurements of a plant heard again after it was lost, then "
                       "follows the newest (a backlog after a partition is skipped)")
        self.round: ZoneRound | None = None
        self.live = LiveParameters(self, {"neighbour_timeout_s": True, "plant_timeout_s": True}, self._retune)

    # --- lifecycle ---------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            cfg = self.live.resolve(load_config(self))
            bess_node = integer_parameter(self, "bess_node")
            if bess_node not in cfg.bess.nodes:
                raise ConfigError("parameter", "bess_node", f"expected one of {list(cfg.bess.nodes)}, got {bess_node}")
            mode = choice_parameter(self, "mode", ZONE_MODES)
            timeout_s = seconds_parameter(self, "neighbour_timeout_s", positive=True)
            plant_timeout_s = seconds_parameter(self, "plant_timeout_s", positive=True)
            catch_up_s = seconds_parameter(self, "catch_up_s")
        except ConfigError as err:
            self.get_logger().error(str(err))
            return TransitionCallbackReturn.FAILURE
        model = build_zone_models(cfg, Feeder(cfg.buses))[cfg.bess.nodes.index(bess_node)]
        feeder = Feeder(cfg.buses)
        self.round = ZoneRound(model, step_rule(cfg, mode), ZoneLimits.from_config(model, cfg), cfg.bess.nodes,
                               cfg.control.stop_rule, timeout_s, active=False,
                               bounds=DualBounds.from_config(cfg, feeder), plant_timeout_s=plant_timeout_s,
                               catch_up_s=catch_up_s)
        self.rejections = RejectionLog(self)
        try:
            neighbours = self.round.neighbours
            self.wire = Wire(self, {topics.setpoint(bess_node): [topics.PLANT_NODE],
                                    topics.multipliers(bess_node): [topics.zone_node(nb) for nb in neighbours]},
                             {topics.zone_measurement(bess_node): topics.PLANT_NODE,
                              **{topics.multipliers(nb): topics.zone_node(nb) for nb in neighbours}})
        except ConfigError as err:
            self.get_logger().error(str(err))
            self.entities.destroy()
            self.round = None
            return TransitionCallbackReturn.FAILURE
        self.round.authenticated = self.wire.authenticated
        e = self.entities
        # hardware_id: the BESS, as the frame_id of its BatteryState
        self.diagnostics = DiagnosticsPublisher(self, e, hardware_id=f"bess_{bess_node}")
        self.pubs = {t: e.publisher(Float64MultiArray, t, ROUND_QOS)
                     for t in (topics.multipliers(bess_node), topics.setpoint(bess_node))}
        e.subscription(Float64MultiArray, topics.zone_measurement(bess_node), self._on_measurement, ROUND_QOS,
                       raw=True)
        for nb in self.round.neighbours:
            e.subscription(Float64MultiArray, topics.multipliers(nb), lambda msg, nb=nb: self._on_multipliers(nb, msg),
                           ROUND_QOS, raw=True)
        e.timer(timing.NEIGHBOUR_CHECK_S, self._tick)
        self.valid_nodes = set(range(1, cfg.buses.n_nodes + 1))
        self.report_authentication(self.wire, "steer this controller")
        self.get_logger().info(f"configured: BESS {bess_node}, zone nodes {model.node_numbers}, "
                               f"neighbours {self.round.neighbours}, authentication={self.wire.authenticated}")
        return TransitionCallbackReturn.SUCCESS

    def _retune(self, cfg: SystemConfig, seconds: dict[str, float]) -> None:
        """A live change (LiveParameters): the round machine uses it from the next period on."""
        if self.round is not None:
            self.round.retune(cfg, seconds["neighbour_timeout_s"], seconds["plant_timeout_s"])

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Answer rounds once the plant, the neighbours and the recorder are matched on both topics."""
        b = self.round.bess_node
        result = activate_when_matched(self, {self.pubs[topics.multipliers(b)]: len(self.round.neighbours),
                                              self.pubs[topics.setpoint(b)]: 1})
        if result == TransitionCallbackReturn.SUCCESS:
            self._run(self.round.activate())
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Leave the BESS at a safe setpoint: P = Q = 0, clipped into the limits of the current period."""
        actions = self.round.deactivate(self.get_clock().now().nanoseconds * 1e-9)
        self._run(actions)
        hold = actions[0].message
        self.diagnostics.publish(WARN, "lifecycle", "deactivated: holding safe setpoint",
                                 {"p_setpoint_pu": hold.p_setpoint_pu, "q_setpoint_pu": hold.q_setpoint_pu})
        return TransitionCallbackReturn.SUCCESS

    def last_words(self) -> None:
        """The account of the period under way."""
        if self.round.period >= 0:
            self._period_diagnostics(self.round.period_report(), force=True)

    # --- DDS -> events -----------------------------------------------------------------------------
    def _on_measurement(self, msg: bytes) -> None:
        if self.round is None or not self.round.active:
            return
        m = self.receive(topics.zone_measurement(self.round.bess_node), msg, ZoneMeasurement, self.valid_nodes)
        if m is not None:
            self._run(self.round.on_measurement(m, time.monotonic()))

    def _on_multipliers(self, neighbour: int, msg: bytes) -> None:
        mm = self.receive(topics.multipliers(neighbour), msg, Multipliers, self.valid_nodes)
        if mm is not None:
            self._run(self.round.on_multipliers(neighbour, mm, time.monotonic()))

    def rejected(self, err: MessageRejected) -> None:
        """Counted in this period's report too (``rejected_this_period``)."""
        super().rejected(err)
        self.round.stats["rejected_this_period"] += 1

    # --- actions -> DDS ----------------------------------------------------------------------------
    def _tick(self) -> None:
        """Deadline checks; a tick the executor still delivers after cleanup destroyed the timer finds no
        round machine and does nothing (it used to raise and end the process)."""
        if self.round is not None:
            self._run(self.round.on_tick(time.monotonic()))

    def _run(self, actions: list) -> None:
        for action in actions:
            if isinstance(action, Send):
                self.pubs[action.topic].publish(self.wire.encode(action.topic, action.message))
            elif isinstance(action, ZonePeriodReport):
                self._period_diagnostics(action)
            elif isinstance(action, NeighboursMissing):
                self.diagnostics.publish(WARN, "neighbours", "missing neighbour multipliers; using last known", {
                    "period": action.period, "iteration": action.iteration, "missing": list(action.missing)})
            elif isinstance(action, PlantLost):
                self.diagnostics.publish(ERROR, "plant watchdog",
                                         "plant lost: no measurement; nothing sent can be applied fresh",
                                         {"period": action.period, "silent_s": round(action.silent_s, 3)})
            elif isinstance(action, Rejected):
                self.rejections(action.topic, action.reason)

    def _period_diagnostics(self, r: ZonePeriodReport, force: bool = False) -> None:
        s = r.stats
        level = OK if r.converged and not s["missing_neighbour_events"] and not s["rejected_this_period"] else WARN
        self.diagnostics.publish(level, "rounds", "period done", {
            "period": r.period, "converged": r.converged, "max_voltage_change_pu": r.max_voltage_change_pu,
            "primal_residual_pu": r.primal_residual_pu, "rejected_messages": r.rejected_messages,
            "step_backoffs": self.round.agent.backoffs, **s, **self._retune_report(r.period)},
            force=force or self.round.retuned_at == r.period)

    def _retune_report(self, period: int) -> dict[str, object]:
        """The settings in force, in the report of the period a live change took effect in."""
        z = self.round
        if z.retuned_at != period:
            return {}
        return {"retuned_at_period": period, "v_lower_pu": z.limits.v_lower, "v_upper_pu": z.limits.v_upper,
                "soc_weight_k": z.limits.k_weight, "neighbour_timeout_s": z.neighbour_timeout_s,
                "plant_timeout_s": z.plant_timeout_s}

    def close(self) -> None:
        """Last diagnostics on process exit."""
        if self.round is not None:
            self.last_words()


def default_name(argv: list[str]) -> str:
    """``bess_ctrl_<N>`` from a ``-p bess_node:=N`` among the ROS arguments, so that controllers started by
    hand without a name remap are distinct nodes; ``bess_ctrl`` if no BESS node is given there."""
    value = next((v for v in param_arguments(argv, "bess_node") if v.isdigit()), None)
    return topics.zone_node(int(value)) if value is not None else "bess_ctrl"


def main() -> int:
    """Entry point of ``python -m bess_dist_ctrl``."""
    import sys

    name = default_name(sys.argv)
    return run_node(lambda: ZoneControllerNode(name))
