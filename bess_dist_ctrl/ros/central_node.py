"""The centralised controller as a managed ROS 2 node (``central_ctrl``): DDS in and out of
:class:`bess_dist_ctrl.control.rounds.CentralRound`.

Subscribes to ``grid/state`` (t, 0) and publishes one ``bess/node_<N>/setpoint`` (t, 1) per BESS,
clipped by the inverter limits so nothing out of limits leaves; their convergence fields are 0
(one-shot solve). Lifecycle as the zone controller's: configure creates, cleanup destroys,
deactivate holds every BESS at P = Q = 0.

With ``role:=reference`` it commands nothing: beside the zone controllers (the plant run with
``publish_grid_state:=true``) it answers each period with the same exact solve on
``central/period_optimum`` (t, 0), which gives every period summary its gap to the optimum.

Run: ``python -m bess_dist_ctrl.centralized --ros-args --params-file config/ros/centralized.yaml``.
"""

from __future__ import annotations

import time

from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from std_msgs.msg import Float64MultiArray

from bess_dist_ctrl.control.rounds import CentralReport, CentralRound, PlantLost
from bess_msgs_py import topics
from bess_msgs_py.errors import ConfigError
from bess_msgs_py.messages import GridState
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
    load_config,
    run_node,
    seconds_parameter,
)
from grid_sim_node.rounds import Rejected, Send

CONTROLLER, REFERENCE = "controller", "reference"
ROLES = (CONTROLLER, REFERENCE)


class CentralControllerNode(ManagedNode):
    """Managed centralised controller."""

    def __init__(self) -> None:
        super().__init__(topics.CENTRAL_NODE)
        declare_number(self, "plant_timeout_s", timing.PLANT_TIMEOUT_S,
                       "steady s without grid/state before the plant is reported lost (ERROR)")
        self.declare_parameter("role", CONTROLLER)  # controller: sets the BESS; reference: the optimum only
        self.round: CentralRound | None = None
        self.live = LiveParameters(self, {"plant_timeout_s": True}, self._retune)

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            cfg = self.live.resolve(load_config(self))
            plant_timeout_s = seconds_parameter(self, "plant_timeout_s", positive=True)
            reference = choice_parameter(self, "role", ROLES) == REFERENCE
        except ConfigError as err:
            self.get_logger().error(str(err))
            return TransitionCallbackReturn.FAILURE
        self.round = CentralRound(cfg, Feeder(cfg.buses), reference)
        self.round.active = False
        e = self.entities
        sent = [topics.PERIOD_OPTIMUM] if reference else [topics.setpoint(b) for b in cfg.bess.nodes]
        self.pubs = {t: e.publisher(Float64MultiArray, t, ROUND_QOS) for t in sent}
        self.diagnostics = DiagnosticsPublisher(self, e)
        e.subscription(Float64MultiArray, topics.GRID_STATE, self._on_state, ROUND_QOS, raw=True)
        self.round.plant_timeout_s = plant_timeout_s
        e.timer(timing.NEIGHBOUR_CHECK_S, self._tick)
        self.rejections = RejectionLog(self)
        try:
            self.wire = Wire(self, {t: [topics.PLANT_NODE] for t in sent}, {topics.GRID_STATE: topics.PLANT_NODE})
        except ConfigError as err:
            self.get_logger().error(str(err))
            self.entities.destroy()
            self.round = None
            return TransitionCallbackReturn.FAILURE
        self.report_authentication(self.wire, "steer this controller")
        self.get_logger().info(f"configured: role={REFERENCE if reference else CONTROLLER}")
        self.valid_nodes, self.valid_bess = set(range(2, cfg.buses.n_nodes + 1)), set(cfg.bess.nodes)
        return TransitionCallbackReturn.SUCCESS

    def _retune(self, cfg: SystemConfig, seconds: dict[str, float]) -> None:
        """A live change (LiveParameters): the QP uses it from the next period on."""
        if self.round is not None:
            self.round.retune(cfg)
            self.round.plant_timeout_s = seconds["plant_timeout_s"]

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Answer periods once the plant and the recorder are matched on every topic it publishes."""
        result = activate_when_matched(self, dict.fromkeys(self.pubs.values(), 1))
        if result == TransitionCallbackReturn.SUCCESS:
            self._run(self.round.activate())
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Hold every BESS at P = Q = 0 (always within the limits) and stop answering."""
        self._run(self.round.deactivate(self.get_clock().now().nanoseconds * 1e-9))
        return TransitionCallbackReturn.SUCCESS

    def _on_state(self, msg: bytes) -> None:
        if self.round is None or not self.round.active:
            return
        st = self.receive(topics.GRID_STATE, msg, GridState, self.valid_nodes, self.valid_bess)
        if st is not None:
            self._run(self.round.on_state(st, time.monotonic()))

    def _tick(self) -> None:
        """Deadline checks; a tick the executor still delivers after cleanup destroyed the timer finds no
        round machine and does nothing (it used to raise and end the process)."""
        if self.round is not None:
            self._run(self.round.on_tick(time.monotonic()))

    def _run(self, actions: list) -> None:
        for action in actions:
            if isinstance(action, Send):
                self.pubs[action.topic].publish(self.wire.encode(action.topic, action.message))
            elif isinstance(action, CentralReport):
                level = WARN if action.elastic or action.clipped_units or action.rejected_messages else OK
                retuned = self.round.retuned_at == action.period
                extra = ({"retuned_at_period": action.period, "v_lower_pu": self.round.cfg.v_lower_pu,
                          "v_upper_pu": self.round.cfg.v_upper_pu, "soc_weight_k": self.round.cfg.soc_weight_k}
                         if retuned else {})
                self.diagnostics.publish(level, "rounds", "period solved", {
                    "period": action.period, "status": action.status, "elastic": action.elastic,
                    "solve_ms": action.solve_ms, "clipped_units": action.clipped_units,
                    "rejected_messages": action.rejected_messages, **extra}, force=retuned)
            elif isinstance(action, PlantLost):
                self.diagnostics.publish(ERROR, "plant watchdog",
                                         "plant lost: no grid/state; nothing sent can be applied fresh",
                                         {"silent_s": round(action.silent_s, 3)})
            elif isinstance(action, Rejected):
                self.rejections(action.topic, action.reason)


def main() -> int:
    """Entry point of ``python -m bess_dist_ctrl.centralized``."""
    return run_node(CentralControllerNode)
