"""``python -m bess_dist_ctrl.study static|day --json``: the paper's studies in-process, no ROS.

Prints one JSON object on stdout (progress goes to stderr). ``--plant distflow`` runs the studies
on the nonlinear DistFlow plant; voltages and violations are then those of that plant.
``--variant stressed`` runs them with every PV at ``cases.stressed.pv_scale`` times its rating, where
the upper voltage limit binds around noon. ``day --k-sweep K ...`` runs the centralised day per SoC
weight; ``day --soc-target HOUR K`` the three modes with an end-of-day SoC target (K rising from HOUR to
K at midnight, set on every node as a live change). ``--out DIR`` writes the per-period (day) or
per-iteration (static) time series as CSV.

One name per quantity (the same as the bags' fields): ``loss_eq13`` is the paper's eq. (13),
``r P^2 + x Q^2`` on the plant's flows (the controllers' objective); ``loss_physical`` the real-power
loss of the plant model in use, ``r (P^2 + Q^2) / V^2`` on its flows; ``loss_distflow`` (static only)
the real-power loss of the nonlinear DistFlow solution for the same setpoints (equal to
``loss_physical`` on the DistFlow plant). Day energies: ``bess_net_energy_mwh`` is what the batteries
delivered into the feeder (discharge positive), ``substation_energy_mwh`` what the substation
supplied; with the net load they close the balance ``substation + BESS = net load + loss_physical``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bess_dist_ctrl.control.inprocess import AGENTS, KERNELS, DayRun, PeriodOutcome, run_day, run_static
from grid_sim_node.choices import (
    AS_CONFIGURED,
    CASES,
    CENTRALIZED,
    DISTRIBUTED,
    NONE,
    PAPER_EXACT,
    PLANT_MODELS,
    VARIANTS,
    with_variant,
)
from grid_sim_node.config import ConfigError, SystemConfig, load_system, retuned
from grid_sim_node.feeder import Feeder
from grid_sim_node.limits import outside_band, over_voltage, under_voltage
from grid_sim_node.numbering import reduced_index
from grid_sim_node.powerflow import distflow
from grid_sim_node.scenario import static_injections

# JSON entry name -> study mode (grid_sim_node.choices)
STATIC_MODES = {"no_control": NONE, CENTRALIZED: CENTRALIZED, DISTRIBUTED: DISTRIBUTED, PAPER_EXACT: PAPER_EXACT}
DAY_MODES = {"no_bess": NONE, CENTRALIZED: CENTRALIZED, DISTRIBUTED: DISTRIBUTED}


def _violation_fraction(cfg: SystemConfig, voltage: np.ndarray) -> float:
    return float(outside_band(voltage, cfg.v_lower_pu, cfg.v_upper_pu).mean())


def _distflow_loss(cfg: SystemConfig, feeder: Feeder, outcome: PeriodOutcome) -> float:
    """Loss r(P^2+Q^2)/V^2 of the nonlinear DistFlow solution for the static case and these setpoints."""
    p, q = static_injections(cfg)
    idx = reduced_index(cfg.bess.nodes)
    p[idx] += outcome.p_pu
    q[idx] += outcome.q_pu
    return distflow(feeder, p, q, cfg.source_voltage_pu).loss_physical_pu


def static_study(cfg: SystemConfig, plant_model: str, out: Path | None = None, kernel: str = AGENTS) -> dict[str, Any]:
    """Run the four static scenarios and return the JSON-ready summary (``kernel``: inprocess.mode_runner)."""
    feeder = Feeder(cfg.buses)
    outcomes = {name: run_static(cfg, mode, plant_model, kernel=kernel) for name, mode in STATIC_MODES.items()}
    central = outcomes["centralized"]
    summary: dict[str, Any] = {"case": "static", "plant": plant_model}
    for name, o in outcomes.items():
        v = o.measurement.voltage_pu
        entry: dict[str, Any] = {
            "loss_eq13_pu": o.loss_eq13_pu,
            "loss_physical_pu": o.measurement.flow.loss_physical_pu,
            "loss_distflow_pu": _distflow_loss(cfg, feeder, o),
            "total_cost_pu": o.total_cost_pu,
            "ratio": o.total_cost_pu / o.loss_eq13_pu,
            "vmax_pu": float(v.max()),
            "vmin_pu": float(v.min()),
            "violation_fraction": _violation_fraction(cfg, v),
        }
        if name in ("distributed", "paper_exact"):
            entry["iterations"] = o.iterations
            entry["converged"] = o.converged
            entry["max_setpoint_gap_pu"] = float(max(np.abs(o.p_pu - central.p_pu).max(),
                                                     np.abs(o.q_pu - central.q_pu).max()))
            entry["ploss_gap_vs_centralized"] = o.loss_eq13_pu / central.loss_eq13_pu - 1.0
        if name == "centralized":
            entry["solve_ms"] = o.solve_ms
        summary[name] = entry
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for name in ("distributed", "paper_exact"):
            with open(out / f"static_{name}_iterations.csv", "w") as f:
                f.write("iteration,v_max_pu,v_min_pu,loss_eq13_pu,max_voltage_change_pu,primal_residual_pu\n")
                for r in outcomes[name].history:
                    f.write(f"{r.iteration},{r.v_max_pu:.10g},{r.v_min_pu:.10g},{r.loss_eq13_pu:.10g},"
                            f"{r.max_voltage_change_pu:.6g},{r.primal_residual_pu:.6g}\n")
        with open(out / "static_node_voltages.csv", "w") as f:
            f.write("node,ieee_bus," + ",".join(STATIC_MODES) + "\n")
            for i, bus in enumerate(cfg.buses.ieee_bus):
                row = ",".join(f"{outcomes[n].measurement.voltage_pu[i]:.10g}" for n in STATIC_MODES)
                f.write(f"{i + 1},{bus},{row}\n")
    return summary


def _day_entry(cfg: SystemConfig, run: DayRun) -> dict[str, Any]:
    minutes_per_period = cfg.control.period_s / 60.0
    to_mwh = cfg.control.period_h * cfg.base_mva
    bess_mwh = run.p_pu.sum(axis=0) * to_mwh  # injection positive: energy delivered into the feeder
    return {
        "energy_loss_eq13_mwh": float(run.loss_eq13_pu.sum() * to_mwh),
        "energy_loss_physical_mwh": float(run.loss_physical_pu.sum() * to_mwh),
        "max_loss_eq13_pu": float(run.loss_eq13_pu.max()),
        "bess_net_energy_mwh": float(bess_mwh.sum()),
        "bess_net_energy_by_bess_mwh": bess_mwh.tolist(),
        "soc_start": run.soc[0].tolist(),
        "soc_end": run.soc[-1].tolist(),
        "substation_energy_mwh": float(run.substation_p_pu.sum() * to_mwh),
        "overvoltage_minutes": float(over_voltage(run.v_max_pu, cfg.v_upper_pu).sum() * minutes_per_period),
        "undervoltage_minutes": float(under_voltage(run.v_min_pu, cfg.v_lower_pu).sum() * minutes_per_period),
        "soc_min": float(run.soc.min()),
        "soc_max": float(run.soc.max()),
        "seconds": run.seconds,
    }


def end_of_day_weights(cfg: SystemConfig, from_hour: float, k_end: float) -> Callable[[int], float]:
    """An end-of-day SoC target as a schedule of K (eq. 23): the system file's K until ``from_hour``, then rising
    linearly to ``k_end`` at the day's last period, so that the batteries may cycle during the day and are
    pulled back to their reference SoC by midnight. ConfigError naming the option if out of range."""
    if not 0.0 <= from_hour < 24.0:
        raise ConfigError("--soc-target", "from_hour", f"expected an hour in [0, 24), got {from_hour}")
    retuned(cfg, {"soc_weight_k": k_end})  # the system file's rule for K
    k0, periods = cfg.soc_weight_k, cfg.periods_per_day
    first = min(round(from_hour * 3600.0 / cfg.control.period_s), periods - 1)

    def weight(t: int) -> float:
        return k0 if t < first else k0 + (k_end - k0) * (t - first + 1) / (periods - first)

    return weight


def day_study(cfg: SystemConfig, plant_model: str, out: Path | None = None, progress: bool = True,
              periods: int | None = None, kernel: str = AGENTS,
              soc_target: tuple[float, float] | None = None) -> dict[str, Any]:
    """Run the 24-hour case (or its first ``periods``) for the three modes and return the JSON-ready summary
    (``kernel``: inprocess.mode_runner; ``soc_target``: (from hour, final K) of :func:`end_of_day_weights`,
    set on every node as live changes of K)."""
    weights = None if soc_target is None else end_of_day_weights(cfg, *soc_target)
    runs = {name: run_day(cfg, mode, plant_model, progress=progress, periods=periods, kernel=kernel,
                          soc_weight_k=weights)
            for name, mode in DAY_MODES.items()}
    summary: dict[str, Any] = {"case": "day", "plant": plant_model, "periods": len(runs["no_bess"].v_max_pu)}
    if soc_target is not None:
        summary["soc_target"] = {"from_hour": soc_target[0], "soc_weight_k_from": cfg.soc_weight_k,
                                 "soc_weight_k_end": soc_target[1], "soc_reference": cfg.bess.soc_reference.tolist()}
    for name, run in runs.items():
        summary[name] = _day_entry(cfg, run)
    dist = runs["distributed"]
    summary["distributed"].update({
        "mean_iterations": float(dist.iterations.mean()),
        "max_iterations": int(dist.iterations.max()),
        "unconverged_periods": int((~dist.converged).sum()),
        "max_soc_gap_vs_centralized": float(np.abs(dist.soc - runs["centralized"].soc).max()),
    })
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for name, run in runs.items():
            _write_day_csv(cfg, run, out / f"day_{name}.csv")
    return summary


def k_sweep_study(cfg: SystemConfig, plant_model: str, weights: list[float], periods: int | None = None,
                  kernel: str = AGENTS) -> dict[str, Any]:
    """The day for each SoC weight K in ``weights`` (centralised: the optimum the distributed mode reaches),
    beside the day without BESS: loss against the energy the batteries delivered and their end-of-day SoC."""
    if not weights:
        raise ConfigError("--k-sweep", "cost.soc_weight_k", "expected at least one weight")
    # every weight checked by the system file's rule (config.LIVE_PARAMETERS) before any day runs
    weighted = [(k, retuned(cfg, {"soc_weight_k": k})) for k in weights]
    no_bess = run_day(cfg, NONE, plant_model, periods=periods, kernel=kernel)
    rows = []
    for k, cfg_k in weighted:
        run = run_day(cfg_k, CENTRALIZED, plant_model, periods=periods, kernel=kernel)
        entry = _day_entry(cfg, run)
        rows.append({"soc_weight_k": k, **entry, "soc_end_mean": float(np.mean(entry["soc_end"]))})
    return {"case": "day", "plant": plant_model, "periods": len(no_bess.v_max_pu), "mode": CENTRALIZED,
            "soc_reference": cfg.bess.soc_reference.tolist(), "no_bess": _day_entry(cfg, no_bess), "k_sweep": rows}


def _write_day_csv(cfg: SystemConfig, run: DayRun, path: Path) -> None:
    nodes = cfg.bess.nodes
    head = ["minute", "v_max_pu", "v_min_pu", "loss_eq13_pu", "loss_physical_pu", "regulation_cost_pu", "iterations"]
    head += [f"p_setpoint_pu_{n}" for n in nodes] + [f"q_setpoint_pu_{n}" for n in nodes]
    head += [f"soc_{n}" for n in nodes]
    with open(path, "w") as f:
        f.write(",".join(head) + "\n")
        for t in range(len(run.v_max_pu)):
            vals = [run.v_max_pu[t], run.v_min_pu[t], run.loss_eq13_pu[t], run.loss_physical_pu[t],
                    run.regulation_cost_pu[t]]
            row = [str(t)] + [f"{v:.10g}" for v in vals] + [str(run.iterations[t])]
            row += [f"{v:.10g}" for v in run.p_pu[t]] + [f"{v:.10g}" for v in run.q_pu[t]]
            row += [f"{v:.10g}" for v in run.soc[t + 1]]
            f.write(",".join(row) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bess_dist_ctrl.study", description=__doc__.splitlines()[0])
    parser.add_argument("case", choices=CASES, help="static (the paper's sec. 5.1) or day (24 h, sec. 5.2)")
    parser.add_argument("--json", action="store_true",
                        help="print the summary as one JSON object (default: a line of figures per mode)")
    parser.add_argument("--plant", choices=PLANT_MODELS, default="lindistflow",
                        help="the plant's power flow (default lindistflow)")
    parser.add_argument("--variant", choices=VARIANTS, default=AS_CONFIGURED,
                        help="stressed: every PV at cases.stressed.pv_scale times its rating")
    parser.add_argument("--config", type=Path, default=None, help="system.yaml to use (default: config/system.yaml)")
    parser.add_argument("--out", type=Path, default=None, help="directory for CSV time series")
    parser.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    parser.add_argument("--periods", type=int, default=None, help="day: only the first N control periods")
    parser.add_argument("--k-sweep", type=float, nargs="+", default=None, metavar="K",
                        help="day: instead of the three modes, the centralised day for each SoC weight K (loss "
                             "against the batteries' net energy and end-of-day SoC), beside the day without BESS")
    parser.add_argument("--soc-target", type=float, nargs=2, default=None, metavar=("HOUR", "K"),
                        help="day: an end-of-day SoC target, K rising linearly from the system file's value at HOUR "
                             "to K at midnight (set on every node as a live change), so the batteries end the day "
                             "near their reference SoC")
    parser.add_argument("--kernel", choices=KERNELS, default=AGENTS,
                        help="batched: the zone agents stepped together over flat arrays (same results to rounding)")
    args = parser.parse_args(argv)
    try:
        cfg = load_system(args.config) if args.config else load_system()
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cfg = with_variant(cfg, args.variant)
    for option, value in (("--k-sweep", args.k_sweep), ("--soc-target", args.soc_target)):
        if value is not None and args.case != "day":
            print(f"error: {option} is a day study", file=sys.stderr)
            return 2
    if args.k_sweep is not None and args.soc_target is not None:
        print("error: --k-sweep and --soc-target are two different studies; give one", file=sys.stderr)
        return 2
    try:
        if args.case == "static":
            summary = static_study(cfg, args.plant, args.out, kernel=args.kernel)
        elif args.k_sweep is not None:
            summary = k_sweep_study(cfg, args.plant, args.k_sweep, args.periods, args.kernel)
        else:
            summary = day_study(cfg, args.plant, args.out, progress=not args.quiet, periods=args.periods,
                                kernel=args.kernel, soc_target=None if args.soc_target is None
                                else tuple(args.soc_target))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    summary["variant"] = args.variant
    print(json.dumps(summary) if args.json else _readable(summary))
    return 0


def _readable(summary: dict[str, object]) -> str:
    """The summary as text: one line per mode (its scalar figures), then the remaining fields."""
    lines = []
    for key, value in summary.items():
        if isinstance(value, dict):
            figures = " ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}" for k, v in value.items()
                               if isinstance(v, int | float | str))
            lines.append(f"{key}: {figures}")
        else:
            lines.append(f"{key}: {value}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
