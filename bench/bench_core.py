"""Benchmark of the numerical core (prints measured figures; asserts nothing about time).

- time per distributed iteration on the IEEE 37 feeder (the plant's and all 7 zones' round machines,
  one power flow),
- time per centralised solve (OSQP, warm-started),
- their ratio, the paper's MATLAB figure (0.70 s / 100 iterations) for reference,
- time per distributed iteration on synthetic radial feeders of 100, 1,000 and 10,000 buses
  with zones of about 25 buses, to show that the cost per iteration grows linearly.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from bess_dist_ctrl.control.central_qp import CentralizedSolver
from bess_dist_ctrl.control.inprocess import ModeRunner
from bess_dist_ctrl.control.problem import period_problem
from grid_sim_node.config import BessSpec, SystemConfig, load_system
from grid_sim_node.feeder import Feeder, synthetic_buses
from grid_sim_node.numbering import node_number, node_numbers
from grid_sim_node.scenario import injections, static_injections


def fixed_iterations(cfg: SystemConfig, iterations: int) -> SystemConfig:
    """``cfg`` with a stop rule that never holds, so that every period runs exactly ``iterations``."""
    control = dataclasses.replace(cfg.control, stop_voltage_change_pu=0.0, stop_primal_residual_pu=0.0,
                                  max_iterations=iterations)
    return dataclasses.replace(cfg, control=control)


def per_iteration_s(runner: ModeRunner, iterations: int) -> float:
    """Wall time of one period of ``iterations`` iterations (plant round, zone rounds, power flows), per iteration."""
    start = time.perf_counter()
    out = runner.run_period()
    assert out.iterations == iterations
    return (time.perf_counter() - start) / iterations


def synthetic(cfg: SystemConfig, n: int, iterations: int, zone_size: int = 25) -> ModeRunner:
    """A synthetic radial feeder of ``n`` buses cut into connected zones of ``zone_size``, one BESS each."""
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
            bess.append(node_number(k))
    z = len(sizes)
    spec = BessSpec(nodes=tuple(bess), p_max_pu=np.full(z, 0.05), s_max_pu=np.full(z, np.hypot(0.05, 0.03)),
                    energy_capacity_puh=np.ones(z), soc_min=np.full(z, 0.1), soc_max=np.ones(z))
    zones = {b: tuple(node_numbers(np.flatnonzero(owner == i))) for i, b in enumerate(bess)}
    syn = dataclasses.replace(fixed_iterations(cfg, iterations), buses=buses, bess=spec, zones=zones, pv_nodes=(),
                              source_voltage_pu=1.0)
    # a fifth of the synthetic peak load: the 10,000-bus feeder at full load sags below 0.5 p.u. (LinDistFlow),
    # which the zones reject as no distribution feeder's voltage
    return ModeRunner(syn, feeder, "distributed", "lindistflow", 0.5, lambda t: injections(syn, 0.0, 0.2))


def main() -> None:
    cfg = load_system()
    feeder = Feeder(cfg.buses)
    p_base, q_base = static_injections(cfg)
    problem = period_problem(cfg, p_base, q_base, cfg.static.soc_initial * cfg.bess.energy_capacity_puh)
    fixed = fixed_iterations(cfg, 200)
    runner = ModeRunner(fixed, feeder, "distributed", "lindistflow", cfg.static.soc_initial,
                        lambda t: (p_base, q_base))
    per_it = min(per_iteration_s(runner, 200) for _ in range(3))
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
        iters = 20 if n >= 10_000 else 50
        runner_n = synthetic(cfg, n, iters)
        t = min(per_iteration_s(runner_n, iters) for _ in range(2))
        base = base or t / n
        print(f"  {n:>6} buses {len(runner_n.zones):>4} agents  {t * 1e3:9.3f} ms/iteration"
              f"  {t / n * 1e6:7.2f} us per bus (x{t / n / base:.2f} of the 100-bus figure)")


if __name__ == "__main__":
    main()
