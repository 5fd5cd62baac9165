"""The simulated plant: feeder power flow plus the BESS fleet, stepped one control period at a time."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bess_msgs_py.errors import ConfigError
from grid_sim_node.battery import (
    LimitedSetpoints,
    advance_energy,
    fallback_setpoints,
    limit_setpoints,
    regulation_cost_pu,
)
from grid_sim_node.choices import PLANT_MODELS
from grid_sim_node.config import SystemConfig
from grid_sim_node.feeder import Feeder
from grid_sim_node.numbering import reduced_index
from grid_sim_node.powerflow import SOLVERS, PowerFlowResult


@dataclass(frozen=True)
class PlantMeasurement:
    """What the plant reports for one set of BESS setpoints."""

    flow: PowerFlowResult
    applied: LimitedSetpoints

    @property
    def voltage_pu(self) -> np.ndarray:
        return self.flow.voltage_pu


class Plant:
    """Feeder + BESS fleet. ``measure`` is a power flow for given setpoints; ``advance`` ends a period."""

    def __init__(self, cfg: SystemConfig, feeder: Feeder, model: str = "lindistflow", soc_initial: float = 0.5) -> None:
        if model not in SOLVERS:
            raise ConfigError("plant", "plant_model", f"expected one of {PLANT_MODELS}, got {model!r}")
        self.cfg = cfg
        self.feeder = feeder
        self.model = model
        self.soc_weight_k = cfg.soc_weight_k  # K of eq. (23); the plant round changes it when an operator does
        self._solve = SOLVERS[model]
        self.bess_index = reduced_index(cfg.bess.nodes)
        self.r_bb = feeder.r_block(self.bess_index)
        self.energy_puh = soc_initial * cfg.bess.energy_capacity_puh
        self.p_base = np.zeros(feeder.m)
        self.q_base = np.zeros(feeder.m)

    @property
    def soc(self) -> np.ndarray:
        return self.energy_puh / self.cfg.bess.energy_capacity_puh

    def set_operating_point(self, p_base: np.ndarray, q_base: np.ndarray) -> None:
        """PV and load of the current period (net injections without BESS)."""
        self.p_base = np.asarray(p_base, dtype=float)
        self.q_base = np.asarray(q_base, dtype=float)

    def measure(self, p_cmd_pu: np.ndarray, q_cmd_pu: np.ndarray) -> PlantMeasurement:
        """Apply setpoints through the inverter limits and solve the power flow."""
        applied = limit_setpoints(self.cfg.bess, self.energy_puh, p_cmd_pu, q_cmd_pu, self.cfg.control.period_h)
        p = self.p_base.copy()
        q = self.q_base.copy()
        np.add.at(p, self.bess_index, applied.p_pu)
        np.add.at(q, self.bess_index, applied.q_pu)
        return PlantMeasurement(self._solve(self.feeder, p, q, self.cfg.source_voltage_pu), applied)

    def fallback(self, voltage_pu: np.ndarray) -> LimitedSetpoints:
        """Every inverter's autonomous volt-var setpoint for the node voltages ``voltage_pu`` (all nodes)."""
        return fallback_setpoints(self.cfg.bess, self.energy_puh, voltage_pu[self.bess_index + 1],
                                  self.cfg.fallback_volt_var, self.cfg.control.period_h)

    def safe(self) -> LimitedSetpoints:
        """P = Q = 0 through the limits: the setpoint a controller that steps out leaves (a hold)."""
        zeros = np.zeros(len(self.bess_index))
        return limit_setpoints(self.cfg.bess, self.energy_puh, zeros, zeros, self.cfg.control.period_h)

    def within_ratings(self, p_pu: float, q_pu: float, unit: int) -> bool:
        """True if a setpoint is within the converter ratings of BESS ``unit`` (|P| <= P_max, |Q| <= S_max)."""
        spec, tol = self.cfg.bess, 1e-9
        return abs(p_pu) <= spec.p_max_pu[unit] + tol and abs(q_pu) <= spec.s_max_pu[unit] + tol

    def regulation_cost_pu(self, p_applied_pu: np.ndarray) -> float:
        """Eq. (23) for the current period (BESS energies at its start) and the applied active power."""
        spec = self.cfg.bess
        gap = spec.soc_reference * spec.energy_capacity_puh - self.energy_puh
        return regulation_cost_pu(self.soc_weight_k, gap, self.cfg.control.period_h, self.r_bb, p_applied_pu)

    def objective_pu(self, measurement: PlantMeasurement) -> float:
        """What the controllers minimise, for ``measurement`` of the current period: the eq. (13) loss plus
        the regulation cost of eq. (23), p.u."""
        return measurement.flow.loss_eq13_pu + self.regulation_cost_pu(measurement.applied.p_pu)

    def advance(self, applied: LimitedSetpoints) -> None:
        """End the period: integrate the BESS energy with the applied active power (eq. 15)."""
        self.energy_puh = advance_energy(self.energy_puh, applied.p_pu, self.cfg.control.period_h)
