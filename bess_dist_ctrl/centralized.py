"""The centralised controller as a managed ROS 2 node (``central_ctrl``): one exact QP per period.

Subscribes to ``grid/state`` (t, 0), solves ``CentralizedSolver`` on ``period_problem`` and publishes
one ``bess/node_<N>/setpoint`` (t, 1) per BESS, clipped by the inverter limits (``limit_setpoints``)
so nothing out of limits leaves. The convergence fields of those setpoints are 0 (one-shot solve).

Run: ``python -m bess_dist_ctrl.centralized --ros-args --params-file config/ros/centralized.yaml``.
"""

from __future__ import annotations

import sys

import numpy as np
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from std_msgs.msg import Float64MultiArray

from bess_dist_ctrl.central_qp import CentralizedSolver
from bess_dist_ctrl.problem import period_problem
from bess_dist_ctrl.ros_common import (
    OK,
    WARN,
    DiagnosticsPublisher,
    activate_when_matched,
    declare_common,
    load_config,
    run_node,
)
from bess_msgs_py import topics
from bess_msgs_py.messages import GridState, MessageRejected, Setpoint
from grid_sim_node.battery import limit_setpoints
from grid_sim_node.config import ConfigError
from grid_sim_node.feeder import Feeder


class CentralControllerNode(LifecycleNode):
    """Managed centralised controller."""

    def __init__(self) -> None:
        super().__init__("central_ctrl")
        declare_common(self)
        self.active = False
        self.rejected = 0
        self.last_period = -1

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.cfg = load_config(self)
        except ConfigError as err:
            self.get_logger().error(str(err))
            return TransitionCallbackReturn.FAILURE
        cfg = self.cfg
        self.bess_nodes = list(cfg.bess.nodes)
        self.solver = CentralizedSolver(Feeder(cfg.buses), np.asarray(cfg.bess.nodes) - 2, cfg.soc_weight_k,
                                        cfg.control.period_h)
        self.sp_pubs = {b: self.create_publisher(Float64MultiArray, topics.setpoint(b), topics.ROUND_QOS)
                        for b in self.bess_nodes}
        self.diagnostics = DiagnosticsPublisher(self)
        self.create_subscription(Float64MultiArray, topics.GRID_STATE, self._on_state, topics.ROUND_QOS,
                                 raw=True)
        self.expected_nodes = list(range(2, cfg.buses.n_nodes + 1))
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Answer periods once the plant and the recorder are matched on every setpoint topic."""
        return activate_when_matched(self, dict.fromkeys(self.sp_pubs.values(), 1))

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Hold every BESS at P = Q = 0 (always within the limits) and stop answering."""
        self.active = False
        for pub in self.sp_pubs.values():
            pub.publish(Setpoint(max(self.last_period, 0), 0, 0.0, 0.0, 0.0, 0.0, 0.0).to_cdr())
        return TransitionCallbackReturn.SUCCESS

    def _on_state(self, msg: bytes) -> None:
        if not self.active:
            return
        try:
            st = GridState.from_msg(msg, topics.GRID_STATE, set(self.expected_nodes), set(self.bess_nodes))
            if st.state_nodes != self.expected_nodes or st.bess_nodes != self.bess_nodes:
                raise MessageRejected(topics.GRID_STATE, "node or BESS list differs from the configuration")
            if st.period <= self.last_period:
                raise MessageRejected(topics.GRID_STATE, f"stale: period {st.period} already solved")
        except MessageRejected as err:
            self.rejected += 1
            self.get_logger().warn(f"rejected: {err}")
            return
        cfg = self.cfg
        sol = self.solver.solve(period_problem(cfg, st.p_base_pu, st.q_base_pu, st.energy_puh))
        lim = limit_setpoints(cfg.bess, st.energy_puh, sol.p_pu, sol.q_pu, cfg.control.period_h)
        for z, b in enumerate(self.bess_nodes):
            self.sp_pubs[b].publish(Setpoint(st.period, 1, st.stamp_s, float(lim.p_pu[z]), float(lim.q_pu[z]),
                                             0.0, 0.0).to_cdr())
        self.last_period = st.period
        level = WARN if sol.elastic or lim.clipped.any() or self.rejected else OK
        self.diagnostics.publish(level, "period solved", {
            "period": st.period, "status": sol.status, "elastic": sol.elastic, "solve_ms": sol.solve_ms,
            "clipped_units": int(lim.clipped.sum()), "rejected_messages": self.rejected})


def main() -> int:
    return run_node(CentralControllerNode)


if __name__ == "__main__":
    sys.exit(main())
