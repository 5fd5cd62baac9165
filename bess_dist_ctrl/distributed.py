"""In-process driver of the zone agents: the same agents and message order as the ROS system.

Each iteration: every agent publishes its boundary multipliers; every agent computes its
Lagrangian minimiser from its own state and its neighbours' packets and sends its BESS setpoint;
the plant answers with measured voltages; every agent takes its dual step. The period ends when
the stop rule holds at every agent (max |dV| and primal residual) or at the iteration cap.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bess_dist_ctrl.dual_ascent import StepRule, ZoneAgent, ZonePeriodData
from bess_dist_ctrl.problem import PeriodProblem
from bess_dist_ctrl.zones import ZoneModel
from grid_sim_node.plant import PlantMeasurement


@dataclass(frozen=True)
class IterationRecord:
    """One iteration as a study or bag records it."""

    iteration: int
    v_max_pu: float
    v_min_pu: float
    loss_eq13_pu: float
    p_setpoint_pu: np.ndarray
    q_setpoint_pu: np.ndarray
    max_voltage_change_pu: float
    primal_residual_pu: float


@dataclass(frozen=True)
class PeriodResult:
    p_pu: np.ndarray
    q_pu: np.ndarray
    iterations: int
    converged: bool
    measurement: PlantMeasurement
    history: list[IterationRecord]


def zone_period_data(model: ZoneModel, problem: PeriodProblem) -> ZonePeriodData:
    """Slice the period problem down to what one zone agent may know."""
    z = model.zone_id
    return ZonePeriodData(
        p_base=problem.p_base[model.nodes],
        q_base=problem.q_base[model.nodes],
        energy_puh=float(problem.energy_puh[z]),
        energy_ref_puh=float(problem.energy_ref[z]),
        energy_min_puh=float(problem.energy_min[z]),
        energy_max_puh=float(problem.energy_max[z]),
        p_max=float(problem.p_max[z]),
        q_max=float(problem.q_max[z]),
        v_lower=problem.v_lower,
        v_upper=problem.v_upper,
        k_weight=problem.k_weight,
        period_h=problem.period_h,
    )


def neighbour_packets(agents: list[ZoneAgent]) -> dict[int, tuple[list[int], np.ndarray]]:
    """Every agent's boundary packet, keyed by zone id: (boundary node numbers, values (2, nb))."""
    return {a.model.zone_id: (a.model.boundary_node_numbers, a.boundary_multipliers()) for a in agents}


class DistributedController:
    """All zone agents of a feeder, run in one process."""

    def __init__(self, models: list[ZoneModel], rule: StepRule) -> None:
        self.agents = [ZoneAgent(m, rule) for m in models]

    def reset(self) -> None:
        for agent in self.agents:
            agent.reset()

    def solve_period(self, problem: PeriodProblem, measure: Callable[[np.ndarray, np.ndarray], PlantMeasurement],
                     max_iterations: int, stop_voltage_change_pu: float, stop_primal_residual_pu: float,
                     record: bool = False) -> PeriodResult:
        """Iterate one control period against the plant's ``measure`` until the stop rule holds."""
        for agent in self.agents:
            agent.begin_period(zone_period_data(agent.model, problem))
        history: list[IterationRecord] = []
        k = len(self.agents)
        p_sp = np.zeros(k)
        q_sp = np.zeros(k)
        converged = False
        measurement: PlantMeasurement | None = None
        iteration = 0
        for iteration in range(1, max_iterations + 1):
            packets = neighbour_packets(self.agents)
            for agent in self.agents:
                it = agent.compute_setpoint(agent.remote_from_packets(packets))
                p_sp[agent.model.zone_id] = it.p_setpoint_pu
                q_sp[agent.model.zone_id] = it.q_setpoint_pu
            measurement = measure(p_sp, q_sp)
            voltage = measurement.voltage_pu
            dv_max = 0.0
            res_max = 0.0
            for agent in self.agents:
                dv, res = agent.update(voltage[agent.model.nodes + 1])
                dv_max = max(dv_max, dv)
                res_max = max(res_max, res)
            if record:
                history.append(IterationRecord(iteration, float(voltage.max()), float(voltage.min()),
                                               measurement.flow.loss_eq13_pu, p_sp.copy(), q_sp.copy(),
                                               dv_max, res_max))
            if dv_max < stop_voltage_change_pu and res_max < stop_primal_residual_pu:
                converged = True
                break
        assert measurement is not None
        return PeriodResult(p_sp.copy(), q_sp.copy(), iteration, converged, measurement, history)
