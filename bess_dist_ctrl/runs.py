"""Run the static and 24-hour cases in-process (no ROS): the reference the ROS runs must reproduce.

Modes: ``none`` (no BESS action), ``centralized`` (exact QP), ``distributed`` (zone agents,
accelerated step rule) and ``paper_exact`` (zone agents, the paper's plain step rule).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np

from bess_dist_ctrl.central_qp import CentralizedSolver
from bess_dist_ctrl.distributed import DistributedController, IterationRecord
from bess_dist_ctrl.dual_ascent import ACCELERATED, PAPER_EXACT, StepRule
from bess_dist_ctrl.problem import PeriodProblem, period_problem, regulation_cost
from bess_dist_ctrl.zones import build_zone_models
from grid_sim_node.config import MINUTES_PER_DAY, SystemConfig
from grid_sim_node.feeder import Feeder
from grid_sim_node.plant import Plant, PlantMeasurement
from grid_sim_node.scenario import minute_injections, static_injections

MODES = ("none", "centralized", "distributed", "paper_exact")


def step_rule(cfg: SystemConfig, mode: str) -> StepRule:
    """The step rule of a distributed mode, from the configuration."""
    c = cfg.control
    return StepRule(mode=PAPER_EXACT if mode == "paper_exact" else ACCELERATED, scale=c.step_scale,
                    momentum_across_periods=c.momentum_across_periods,
                    paper_theta=c.paper_step_theta, paper_eta=c.paper_step_eta,
                    paper_mu=c.paper_step_mu, paper_kappa=c.paper_step_kappa)


@dataclass
class PeriodOutcome:
    """One control period of one mode, after the last iteration."""

    p_pu: np.ndarray
    q_pu: np.ndarray
    measurement: PlantMeasurement
    iterations: int
    converged: bool
    regulation_cost_pu: float
    solve_ms: float = 0.0
    history: list[IterationRecord] = field(default_factory=list)

    @property
    def loss_eq13_pu(self) -> float:
        return self.measurement.flow.loss_eq13_pu

    @property
    def total_cost_pu(self) -> float:
        return self.loss_eq13_pu + self.regulation_cost_pu


class ModeRunner:
    """Drive one mode period by period against its own plant."""

    def __init__(self, cfg: SystemConfig, feeder: Feeder, mode: str, plant_model: str, soc_initial: float) -> None:
        if mode not in MODES:
            raise ValueError(f"mode '{mode}' unknown; expected one of {MODES}")
        self.cfg = cfg
        self.mode = mode
        self.plant = Plant(cfg, feeder, plant_model, soc_initial)
        bess_index = np.asarray(cfg.bess.nodes) - 2
        self.r_bb = feeder.r_block(bess_index)  # for the regulation cost of eq. (23), every mode
        self.central = (CentralizedSolver(feeder, bess_index, cfg.soc_weight_k, cfg.control.period_h)
                        if mode == "centralized" else None)
        self.distributed = (DistributedController(build_zone_models(cfg, feeder), step_rule(cfg, mode))
                            if mode in ("distributed", "paper_exact") else None)

    def run_period(self, p_base: np.ndarray, q_base: np.ndarray, record: bool = False) -> PeriodOutcome:
        """Run one period: set PV/load, iterate the controller, then advance the BESS energy."""
        plant = self.plant
        plant.set_operating_point(p_base, q_base)
        problem: PeriodProblem = period_problem(self.cfg, p_base, q_base, plant.energy_puh)
        k = len(self.cfg.bess.nodes)
        ms = 0.0
        history: list[IterationRecord] = []
        if self.mode == "none":
            p, q, iterations, converged = np.zeros(k), np.zeros(k), 0, True
            measurement = plant.measure(p, q)
        elif self.mode == "centralized":
            assert self.central is not None
            sol = self.central.solve(problem)
            measurement = plant.measure(sol.p_pu, sol.q_pu)
            p, q, iterations, converged, ms = sol.p_pu, sol.q_pu, 1, not sol.elastic, sol.solve_ms
        else:
            assert self.distributed is not None
            c = self.cfg.control
            res = self.distributed.solve_period(problem, plant.measure, c.max_iterations, c.stop_voltage_change_pu,
                                                c.stop_primal_residual_pu, record=record)
            p, q, iterations, converged, measurement, history = (res.p_pu, res.q_pu, res.iterations, res.converged,
                                                                  res.measurement, res.history)
        regulation = regulation_cost(problem, self.r_bb, measurement.applied.p_pu)
        plant.advance(measurement.applied)
        return PeriodOutcome(measurement.applied.p_pu.copy(), measurement.applied.q_pu.copy(), measurement,
                             iterations, converged, regulation, ms, history)


def run_static(cfg: SystemConfig, mode: str, plant_model: str = "lindistflow", record: bool = True) -> PeriodOutcome:
    """The static case (paper sec. 5.1) from a cold start."""
    runner = ModeRunner(cfg, Feeder(cfg.buses), mode, plant_model, cfg.static.soc_initial)
    p_base, q_base = static_injections(cfg)
    return runner.run_period(p_base, q_base, record=record)


@dataclass
class DayRun:
    """One mode over the 24-hour case; arrays are per period (1440) and per BESS."""

    mode: str
    p_pu: np.ndarray  # (T, k) applied BESS active power
    q_pu: np.ndarray
    soc: np.ndarray  # (T + 1, k): SoC at the start of each period and after the last
    v_max_pu: np.ndarray  # (T,)
    v_min_pu: np.ndarray
    loss_eq13_pu: np.ndarray
    loss_physical_pu: np.ndarray
    regulation_cost_pu: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    voltage_pu: np.ndarray  # (T, n) every node voltage
    seconds: float


def run_day(cfg: SystemConfig, mode: str, plant_model: str = "lindistflow", progress: bool = False,
            periods: int = MINUTES_PER_DAY) -> DayRun:
    """The 24-hour case (paper sec. 5.2), one period per minute, warm-started from period to period."""
    feeder = Feeder(cfg.buses)
    runner = ModeRunner(cfg, feeder, mode, plant_model, cfg.day_soc_initial)
    k = len(cfg.bess.nodes)
    out = {name: np.zeros((periods, k)) for name in ("p", "q")}
    soc = np.zeros((periods + 1, k))
    scalars = {name: np.zeros(periods) for name in ("vmax", "vmin", "loss", "phys", "reg", "its", "conv")}
    voltage = np.zeros((periods, cfg.buses.n_nodes))
    start = time.perf_counter()
    for t in range(periods):
        soc[t] = runner.plant.soc
        outcome = runner.run_period(*minute_injections(cfg, t))
        v = outcome.measurement.voltage_pu
        out["p"][t], out["q"][t], voltage[t] = outcome.p_pu, outcome.q_pu, v
        for name, value in (("vmax", v.max()), ("vmin", v.min()), ("loss", outcome.loss_eq13_pu),
                            ("phys", outcome.measurement.flow.loss_physical_pu), ("reg", outcome.regulation_cost_pu),
                            ("its", outcome.iterations), ("conv", outcome.converged)):
            scalars[name][t] = value
        if progress and (t % 30 == 29 or t == periods - 1):
            done = (t + 1) / periods
            bar = "#" * int(40 * done)
            print(f"\r{mode:>12} [{bar:<40}] {t + 1}/{periods} min", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    soc[periods] = runner.plant.soc
    return DayRun(mode, out["p"], out["q"], soc, scalars["vmax"], scalars["vmin"], scalars["loss"], scalars["phys"],
                  scalars["reg"], scalars["its"].astype(int), scalars["conv"].astype(bool), voltage,
                  time.perf_counter() - start)
