"""The per-agent zone code and the batched kernel set up side by side, for the tests that compare them.

``ZoneAgent`` is the reference (what the ROS nodes run); ``BatchedZones`` must give its iterates to 1e-12.
"""

from __future__ import annotations

import numpy as np

from bess_dist_ctrl.control.batched import BatchedZones
from bess_dist_ctrl.control.dual_ascent import ZoneAgent, ZoneLimits
from bess_dist_ctrl.control.inprocess import step_rule
from bess_dist_ctrl.control.problem import period_problem
from bess_dist_ctrl.control.rounds import DualBounds, zone_period_data
from grid_sim_node.config import SystemConfig
from grid_sim_node.feeder import Feeder
from grid_sim_node.zones import build_zone_models


def agents_and_kernel(cfg: SystemConfig, feeder: Feeder, mode: str = "distributed", bounds: DualBounds | None = None,
                      **kernel_options: object) -> tuple[list[ZoneAgent], BatchedZones]:
    """One ZoneAgent per zone and the batched kernel over the same zones, with the same step rule and dual box (the
    config's unless ``bounds``); ``kernel_options`` go to ``BatchedZones`` (e.g. ``dense_below``)."""
    models = build_zone_models(cfg, feeder)
    rule = step_rule(cfg, mode)
    bounds = bounds or DualBounds.from_config(cfg, feeder)
    agents = []
    for model in models:
        agent = ZoneAgent(model, rule)
        agent.set_dual_box(bounds.theta, bounds.nu, bounds.rho, bounds.kappa)
        agents.append(agent)
    kernel = BatchedZones(models, rule, [ZoneLimits.from_config(m, cfg) for m in models], bounds, **kernel_options)
    return agents, kernel


def begin_period(cfg: SystemConfig, agents: list[ZoneAgent], kernel: BatchedZones, p_base: np.ndarray,
                 q_base: np.ndarray, energy_puh: np.ndarray) -> None:
    """Begin the same period (base injections, BESS energies) in every agent and in the kernel."""
    problem = period_problem(cfg, p_base, q_base, energy_puh)
    for agent in agents:
        agent.begin_period(zone_period_data(agent.model, problem))
    kernel.begin_period(p_base, q_base, energy_puh)
