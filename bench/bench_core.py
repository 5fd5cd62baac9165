"""Benchmark of the numerical core (prints measured figures; asserts nothing about time).

- time per distributed iteration on the IEEE 37 feeder (all 7 agents + one plant power flow),
- time per centralised solve (OSQP, warm-started),
- their ratio, the paper's MATLAB figure (0.70 s / 100 iterations) for reference,
- time per distributed iteration on synthetic radial feeders of 100, 1,000 and 10,000 buses
  with zones of about 25 buses, to show that the cost per iteration grows linearly.
"""

from __future__ import annotations

import time

import numpy as np

from bess_dist_ctrl.central_qp import CentralizedSolver
from bess_dist_ctrl.distributed import DistributedController
from bess_dist_ctrl.dual_ascent import StepRule
from bess_dist_ctrl.problem import PeriodProblem, period_problem
from bess_dist_ctrl.zones import build_zone_models, cut_zones
from grid_sim_node.config import load_system
from grid_sim_node.feeder import Feeder, synthetic_buses
from grid_sim_node.plant import Plant
from grid_sim_node.powerflow import lindistflow
from grid_sim_node.scenario import static_injections


def per_iteration_s(dc: DistributedController, problem: PeriodProblem, measure, iterations: int) -> float:
    start = time.perf_counter()
    dc.solve_period(problem, measure, iterations, 0.0, 0.0)
    return (time.perf_counter() - start) / iterations


def synthetic(n: int, zone_size: int = 25) -> tuple[DistributedController, PeriodProblem, object]:
    buses = synthetic_buses(n, seed=n)
    feeder = Feeder(buses)
    owner = np.zeros(feeder.m, dtype=np.int64)
    # zones: grow connected pieces in topological order (a child joins its parent's zone until full)
    sizes: list[int] = []
    bess = []
    for k in range(feeder.m):
        parent = feeder.parent_reduced[k]
        if parent >= 0 and sizes[owner[parent]] < zone_size:
            owner[k] = owner[parent]
            sizes[owner[k]] += 1
        else:
            owner[k] = len(sizes)
            sizes.append(1)
            bess.append(k + 2)
    zones = len(sizes)
    problem = PeriodProblem(
        p_base=-buses.p_load_peak_pu[1:], q_base=-buses.q_load_peak_pu[1:],
        energy_puh=np.full(zones, 0.5), v0=1.0, v_lower=0.95, v_upper=1.05,
        bess_index=np.asarray(bess) - 2, p_max=np.full(zones, 0.05), q_max=np.full(zones, 0.03),
        energy_min=np.full(zones, 0.1), energy_max=np.full(zones, 1.0), energy_ref=np.full(zones, 0.55),
        k_weight=0.6, period_h=1 / 60)
    dc = DistributedController(cut_zones(feeder, owner, bess), StepRule())

    def measure(p, q):
        pi, qi = problem.p_base.copy(), problem.q_base.copy()
        pi[problem.bess_index] += p
        qi[problem.bess_index] += q
        return _Measurement(lindistflow(feeder, pi, qi, 1.0))

    return dc, problem, measure


class _Measurement:
    def __init__(self, flow):
        self.flow = flow
        self.voltage_pu = flow.voltage_pu


def main() -> None:
    cfg = load_system()
    feeder = Feeder(cfg.buses)
    p_base, q_base = static_injections(cfg)
    plant = Plant(cfg, feeder, soc_initial=cfg.static.soc_initial)
    plant.set_operating_point(p_base, q_base)
    problem = period_problem(cfg, p_base, q_base, plant.energy_puh)
    dc = DistributedController(build_zone_models(cfg, feeder), StepRule(scale=cfg.control.step_scale))
    per_it = min(per_iteration_s(dc, problem, plant.measure, 200) for _ in range(3))
    solver = CentralizedSolver(feeder, problem.bess_index, cfg.soc_weight_k, cfg.control.period_h)
    solver.solve(problem)
    times = []
    for _ in range(200):
        t = time.perf_counter()
        solver.solve(problem)
        times.append(time.perf_counter() - t)
    central = float(np.median(times))
    print("IEEE 37 (7 zone agents + plant LinDistFlow per iteration)")
    print(f"  distributed iteration        {per_it * 1e3:8.3f} ms   (100 iterations: {per_it * 100 * 1e3:.1f} ms;"
          f" the paper reports 700 ms in MATLAB)")
    print(f"  centralised solve (warm)     {central * 1e3:8.3f} ms")
    print(f"  ratio iteration / solve      {per_it / central:8.3f}")
    print("synthetic radial feeders, zones of ~25 buses")
    base = None
    for n in (100, 1_000, 10_000):
        dc_n, prob_n, measure_n = synthetic(n)
        iters = 20 if n >= 10_000 else 50
        t = min(per_iteration_s(dc_n, prob_n, measure_n, iters) for _ in range(2))
        base = base or t / n
        print(f"  {n:>6} buses {len(dc_n.agents):>4} agents  {t * 1e3:9.3f} ms/iteration"
              f"  {t / n * 1e6:7.2f} us per bus (x{t / n / base:.2f} of the 100-bus figure)")


if __name__ == "__main__":
    main()
