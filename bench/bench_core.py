"""Benchmark of the numerical core (prints measured figures from one run; asserts nothing about time).

For the per-agent reference (``agents``: every zone its own round machine and ZoneAgent, as the ROS
nodes run them) and the batched kernel (``batched``: control/batched.py, every zone in one vectorised
step), side by side:

- time per distributed iteration on the IEEE 37 feeder (the plant's power flow and all 7 zones),
- time per centralised solve (OSQP, warm-started), and the ratio; the paper's MATLAB figure
  (0.70 s / 100 iterations) for reference,
- the static case's iterations from a cold start,
- time per distributed iteration on synthetic radial feeders of 100, 1,000 and 10,000 buses with
  zones of about 25 buses, to show that the cost per iteration grows linearly,
- the 24-hour case: the three modes (no BESS, centralised, distributed) and the distributed day on the
  DistFlow plant (``--no-days`` skips them).

``--json`` prints one JSON object instead of the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bess_dist_ctrl.control.central_qp import CentralizedSolver
from bess_dist_ctrl.control.inprocess import AGENTS, BATCHED, KERNELS, mode_runner, run_day, run_static
from bess_dist_ctrl.control.problem import period_problem
from grid_sim_node.config import SystemConfig, load_system
from grid_sim_node.feeder import Feeder, synthetic_system
from grid_sim_node.scenario import injections, static_injections

Injections = Callable[[int], tuple[np.ndarray, np.ndarray]]


def fixed_iterations(cfg: SystemConfig, iterations: int) -> SystemConfig:
    """``cfg`` with a stop rule that never holds, so that every period runs exactly ``iterations``."""
    control = dataclasses.replace(cfg.control, stop_voltage_change_pu=0.0, stop_primal_residual_pu=0.0,
                                  max_iterations=iterations)
    return dataclasses.replace(cfg, control=control)


def per_iteration_s(runner: Any, iterations: int) -> float:
    """Wall time of one period of ``iterations`` iterations (plant, zones, power flows), per iteration."""
    start = time.perf_counter()
    out = runner.run_period()
    assert out.iterations == iterations
    return (time.perf_counter() - start) / iterations


def synthetic(cfg: SystemConfig, n: int, iterations: int,
              zone_size: int = 25) -> tuple[SystemConfig, Feeder, Injections]:
    """A synthetic radial feeder of ``n`` buses cut into connected zones of ``zone_size``, one BESS each."""
    syn, feeder = synthetic_system(fixed_iterations(cfg, iterations), n, zone_size)
    # a fifth of the synthetic peak load: the 10,000-bus feeder at full load sags below 0.5 p.u. (LinDistFlow),
    # which the zones reject as no distribution feeder's voltage
    return syn, feeder, lambda t: injections(syn, 0.0, 0.2)


def ieee37(cfg: SystemConfig) -> dict[str, Any]:
    """Per iteration on IEEE 37 for both kernels, the centralised solve, the static case's iterations."""
    feeder = Feeder(cfg.buses)
    p_base, q_base = static_injections(cfg)
    fixed = fixed_iterations(cfg, 200)
    out: dict[str, Any] = {}
    for kernel, suffix, repeats in ((AGENTS, "", 3), (BATCHED, "_batched", 5)):
        runner = mode_runner(fixed, feeder, "distributed", "lindistflow", cfg.static.soc_initial,
                             lambda t: (p_base, q_base), kernel=kernel)
        out["iteration_ms" + suffix] = min(per_iteration_s(runner, 200) for _ in range(repeats)) * 1e3
        start = time.perf_counter()
        static = run_static(cfg, "distributed", record=False, kernel=kernel)
        out["static_s" + suffix] = time.perf_counter() - start
        out["iterations_static" + suffix] = static.iterations
    problem = period_problem(cfg, p_base, q_base, cfg.static.soc_initial * cfg.bess.energy_capacity_puh)
    solver = CentralizedSolver(feeder, problem.bess_index, cfg.soc_weight_k, cfg.control.period_h)
    solver.solve(problem)
    times = []
    for _ in range(200):
        t = time.perf_counter()
        solver.solve(problem)
        times.append(time.perf_counter() - t)
    out["central_solve_ms"] = float(np.median(times)) * 1e3
    out["ratio_iteration_to_solve"] = out["iteration_ms"] / out["central_solve_ms"]
    out["ratio_iteration_to_solve_batched"] = out["iteration_ms_batched"] / out["central_solve_ms"]
    out["speedup_iteration"] = out["iteration_ms"] / out["iteration_ms_batched"]
    return out


def synthetic_rows(cfg: SystemConfig, sizes: tuple[int, ...]) -> list[dict[str, Any]]:
    """Per iteration on synthetic feeders for both kernels."""
    rows = []
    for n in sizes:
        iters = 20 if n >= 10_000 else 50
        syn, feeder, inj = synthetic(cfg, n, iters)
        row: dict[str, Any] = {"buses": n, "agents": len(syn.bess.nodes), "iterations": iters}
        for kernel, suffix, repeats in ((AGENTS, "", 2), (BATCHED, "_batched", 3)):
            start = time.perf_counter()
            runner = mode_runner(syn, feeder, "distributed", "lindistflow", 0.5, inj, kernel=kernel)
            row["build_s" + suffix] = time.perf_counter() - start
            t = min(per_iteration_s(runner, iters) for _ in range(repeats))
            row["iteration_ms" + suffix] = t * 1e3
            row["us_per_bus" + suffix] = t / n * 1e6
        row["speedup_iteration"] = row["iteration_ms"] / row["iteration_ms_batched"]
        rows.append(row)
    return rows


def days(cfg: SystemConfig) -> dict[str, Any]:
    """The 24-hour case: each mode once (no BESS and centralised run the same code for both kernels), the
    distributed day with each kernel on both plants, and how far the kernels' days differ."""
    out: dict[str, Any] = {}
    for mode in ("none", "centralized"):
        start = time.perf_counter()
        run_day(cfg, mode)
        out[f"day_{mode}_s"] = time.perf_counter() - start
    for plant in ("lindistflow", "distflow"):
        name = "day_distributed" if plant == "lindistflow" else "day_distflow_distributed"
        runs = {}
        for kernel, suffix in ((AGENTS, ""), (BATCHED, "_batched")):
            start = time.perf_counter()
            runs[kernel] = run_day(cfg, "distributed", plant, kernel=kernel)
            out[name + "_s" + suffix] = time.perf_counter() - start
        a, b = runs[AGENTS], runs[BATCHED]
        out[name + "_iterations_equal"] = bool(np.array_equal(a.iterations, b.iterations))
        out[name + "_max_setpoint_gap_pu"] = float(max(np.abs(a.p_pu - b.p_pu).max(), np.abs(a.q_pu - b.q_pu).max()))
        out[name + "_mean_iterations"] = float(b.iterations.mean())
    for suffix in ("", "_batched"):
        out["day_three_modes_s" + suffix] = (out["day_none_s"] + out["day_centralized_s"]
                                             + out["day_distributed_s" + suffix])
    out["speedup_day_distributed"] = out["day_distributed_s"] / out["day_distributed_s_batched"]
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--no-days", action="store_true", help="skip the 24-hour runs (about a minute)")
    ap.add_argument("--sizes", type=int, nargs="*", default=[100, 1_000, 10_000], help="synthetic feeder sizes")
    args = ap.parse_args(argv)
    cfg = load_system()
    result: dict[str, Any] = {"kernels": list(KERNELS), "cpus": os.cpu_count(),
                              "load_average_start": os.getloadavg()[0]}
    result.update(ieee37(cfg))
    result["synthetic"] = synthetic_rows(cfg, tuple(args.sizes))
    if not args.no_days:
        result.update(days(cfg))
    result["load_average_end"] = os.getloadavg()[0]
    if args.json:
        print(json.dumps(result))
        return
    r = result
    print(f"IEEE 37 (7 zones + plant LinDistFlow per iteration); load average {r['load_average_start']:.1f} on "
          f"{r['cpus']} CPUs at the start")
    print(f"  distributed iteration, agents  {r['iteration_ms']:8.3f} ms   (100 iterations: "
          f"{r['iteration_ms'] * 100:.1f} ms; the paper reports 700 ms in MATLAB)")
    print(f"  distributed iteration, batched {r['iteration_ms_batched']:8.3f} ms   (100 iterations: "
          f"{r['iteration_ms_batched'] * 100:.2f} ms; x{r['speedup_iteration']:.1f})")
    print(f"  centralised solve (warm)       {r['central_solve_ms']:8.3f} ms")
    print(f"  ratio iteration / solve        {r['ratio_iteration_to_solve']:8.3f} agents, "
          f"{r['ratio_iteration_to_solve_batched']:.3f} batched")
    print(f"  static case, cold start        {r['iterations_static']} iterations (batched "
          f"{r['iterations_static_batched']}), {r['static_s'] * 1e3:.1f} ms agents, "
          f"{r['static_s_batched'] * 1e3:.1f} ms batched")
    print("synthetic radial feeders, zones of ~25 buses (ms per iteration)")
    base = None
    for row in r["synthetic"]:
        base = base or row["us_per_bus_batched"]
        print(f"  {row['buses']:>6} buses {row['agents']:>5} agents  agents {row['iteration_ms']:9.3f}  batched "
              f"{row['iteration_ms_batched']:8.3f}  ({row['us_per_bus_batched']:.3f} us per bus, "
              f"x{row['us_per_bus_batched'] / base:.2f} of the smallest; x{row['speedup_iteration']:.1f} faster)")
    if "day_three_modes_s" in r:
        print("24-hour case (s)")
        print(f"  three modes                    agents {r['day_three_modes_s']:7.2f}  batched "
              f"{r['day_three_modes_s_batched']:7.2f}  (no BESS {r['day_none_s']:.2f}, centralised "
              f"{r['day_centralized_s']:.2f})")
        print(f"  distributed                    agents {r['day_distributed_s']:7.2f}  batched "
              f"{r['day_distributed_s_batched']:7.2f}  (iterations equal: {r['day_distributed_iterations_equal']}, "
              f"setpoint gap {r['day_distributed_max_setpoint_gap_pu']:.1e} p.u.)")
        print(f"  distributed on DistFlow        agents {r['day_distflow_distributed_s']:7.2f}  batched "
              f"{r['day_distflow_distributed_s_batched']:7.2f}  (iterations equal: "
              f"{r['day_distflow_distributed_iterations_equal']})")
    print(f"load average at the end {r['load_average_end']:.1f}")


if __name__ == "__main__":
    main()
