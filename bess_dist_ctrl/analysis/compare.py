"""Compare recorded runs from their bags alone: Table 2, the paper's figures and an HTML report.

    python -m bess_dist_ctrl.compare BAG [BAG ...] --out DIR [--config config/system.yaml]

Nothing is re-simulated: every number comes from the bags; only the feeder drawing and the
PV/load profiles come from the (static) configuration files.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bess_dist_ctrl.analysis import figures, report
from bess_dist_ctrl.analysis.bags import BUS_VOLTAGE, SUMMARY, BagError, PeriodSeries, RunData, read_run
from bess_dist_ctrl.analysis.report import Table
from grid_sim_node.choices import CENTRALIZED, DISTRIBUTED, NONE, PAPER_EXACT
from grid_sim_node.config import DEFAULT_SYSTEM_FILE, ConfigError, SystemConfig, load_system
from grid_sim_node.limits import over_voltage, under_voltage

COLUMNS = ("run", "case", "mode", "ploss_pu", "total_loss_pu", "ratio_total_over_ploss", "energy_lost_mwh",
           "peak_loss_pu", "minutes_above_upper", "minutes_below_lower", "soc_min", "soc_max",
           "iterations_mean", "iterations_max", "bess_net_energy_mwh", "soc_start_min", "soc_start_max",
           "soc_end_min", "soc_end_max")
SKIPPED_BY_TOPIC = {SUMMARY: "its Table 2 row and Figs 7-13", BUS_VOLTAGE: "Figs 3-5"}
DASH = "\u2014"  # a table cell that has no meaning for the run (Total Loss and its ratio without BESS)
SAME_SOC = 5e-4  # SoCs closer than this print as one number, else as the fleet's range
CONTROL_NAMES = {NONE: "no BESS", CENTRALIZED: "centralised QP", DISTRIBUTED: "distributed dual ascent",
                 PAPER_EXACT: "distributed, paper's steps"}


def soc_start(summary: PeriodSeries, cfg: SystemConfig) -> np.ndarray:
    """Each BESS's SoC before the first recorded period, from the bag alone: the first summary's SoC with
    that period's applied power put back (the inverse of :func:`grid_sim_node.battery.advance_energy`)."""
    capacity = cfg.bess.energy_capacity_puh
    energy_after = summary.soc[0] * capacity
    return (energy_after + cfg.control.period_h * summary.p_applied_pu[0]) / capacity


def table_row(run: RunData, cfg: SystemConfig) -> dict[str, float | int | str]:
    """One Table 2 row of a run with a period summary (static: losses; 24-hour: daily figures), with the
    energy the batteries delivered (MWh, discharge positive) and each BESS's SoC before and after the run."""
    s = run.summary
    assert s is not None
    row: dict[str, float | int | str] = {"run": run.name, "mode": run.mode}
    if run.is_static:
        loss = float(s.loss_eq13_pu[0])
        row.update(case="static", ploss_pu=loss)
        if run.mode != NONE:  # without BESS there is no regulation cost to add (the paper's table has none)
            total = loss + float(s.regulation_cost_pu[0])
            row.update(total_loss_pu=total, ratio_total_over_ploss=total / loss if loss else "")
    else:
        period_h = cfg.control.period_h
        minutes_per_period = cfg.control.period_s / 60.0
        row.update(case="day", energy_lost_mwh=float(np.sum(s.loss_eq13_pu)) * cfg.base_mva * period_h,
                   peak_loss_pu=float(np.max(s.loss_eq13_pu)),
                   minutes_above_upper=float(np.sum(over_voltage(s.v_max_pu, cfg.v_upper_pu)) * minutes_per_period),
                   minutes_below_lower=float(np.sum(under_voltage(s.v_min_pu, cfg.v_lower_pu)) * minutes_per_period))
    start = soc_start(s, cfg)
    row.update(soc_min=float(np.min(s.soc)), soc_max=float(np.max(s.soc)),
               iterations_mean=float(np.mean(s.iterations)), iterations_max=int(np.max(s.iterations)),
               bess_net_energy_mwh=float(np.sum(s.p_applied_pu)) * cfg.control.period_h * cfg.base_mva,
               soc_start_min=float(np.min(start)), soc_start_max=float(np.max(start)),
               soc_end_min=float(np.min(s.soc[-1])), soc_end_max=float(np.max(s.soc[-1])))
    return row


def _num(value: float | int | str, digits: int) -> str:
    if value == "" or value is None:
        return DASH
    if isinstance(value, float) and digits:
        return f"{value:.{digits}g}"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _soc_range(low: float | int | str, high: float | int | str) -> str:
    lo, hi = float(low), float(high)
    return f"{lo:.3f}" if hi - lo < SAME_SOC else f"{lo:.3f}\u2013{hi:.3f}"


def _soc_path(row: dict[str, float | int | str]) -> str:
    return f"{_soc_range(row['soc_start_min'], row['soc_start_max'])} \u2192 " \
           f"{_soc_range(row['soc_end_min'], row['soc_end_max'])}"


def _control(row: dict[str, float | int | str]) -> str:
    return CONTROL_NAMES.get(str(row["mode"]), str(row["mode"]))


def _iterations(row: dict[str, float | int | str], static: bool) -> str:
    if row["mode"] == NONE:
        return DASH
    if static:
        return str(row["iterations_max"])
    return f"{float(row['iterations_mean']):.2f} / {row['iterations_max']}"


def tables(rows: Sequence[dict[str, float | int | str]], cfg: SystemConfig) -> list[Table]:
    """Table 2 as the reader sees it: one table for the static runs and one for the 24-hour runs, each with
    only its own columns, headers in words with units, and a dash where a figure means nothing (no Total
    Loss or ratio for a run without BESS)."""
    out: list[Table] = []
    static = [r for r in rows if r["case"] == "static"]
    day = [r for r in rows if r["case"] == "day"]
    kwh = 1000.0
    if static:
        out.append(Table(
            "Table 2a: static case (one period). Ploss is the loss of eq. (13); Total Loss adds the BESS "
            "regulation cost EF of eq. (23); both in p.u. on the system base "
            f"({cfg.base_mva:g} MVA). Energy delivered by the batteries is positive when they discharge.",
            ("run", "control", "Ploss, eq. (13) (p.u.)", "Total Loss = Ploss + EF (p.u.)", "Total / Ploss (-)",
             "iterations", "BESS energy delivered (kWh)", "SoC start \u2192 end"),
            tuple((str(r["run"]), _control(r), _num(r["ploss_pu"], 5), _num(r.get("total_loss_pu", ""), 5),
                   _num(r.get("ratio_total_over_ploss", ""), 4), _iterations(r, True),
                   f"{float(r['bess_net_energy_mwh']) * kwh:.3g}", _soc_path(r)) for r in static)))
    if day:
        out.append(Table(
            f"Table 2b: 24-hour runs ({cfg.control.period_s:g} s periods). Energy lost integrates eq. (13); "
            "the batteries' net energy delivered is positive when they discharge over the run. Read the "
            "losses with it: a run that empties its batteries saves loss with their energy.",
            ("run", "control", "energy lost, eq. (13) (MWh)", "peak loss (kW)",
             f"minutes above {cfg.v_upper_pu:g} p.u.", f"minutes below {cfg.v_lower_pu:g} p.u.",
             "SoC range during the run", "iterations per period, mean / max",
             "BESS net energy delivered (MWh)", "SoC start \u2192 end"),
            tuple((str(r["run"]), _control(r), f"{float(r['energy_lost_mwh']):.4f}",
                   f"{float(r['peak_loss_pu']) * cfg.base_mva * kwh:.4g}", _num(r["minutes_above_upper"], 0),
                   _num(r["minutes_below_lower"], 0), _soc_range(r["soc_min"], r["soc_max"]), _iterations(r, False),
                   f"{float(r['bess_net_energy_mwh']):.3f}", _soc_path(r)) for r in day)))
    return out


def write_tables(rows: Sequence[dict[str, float | int | str]], out: Path, cfg: SystemConfig) -> list[Table]:
    """Write table2.csv (machine names, full precision) and table2.md (the reader's tables); return them."""
    with (out / "table2.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({c: repr(row[c]) if isinstance(row.get(c), float) else row.get(c, "") for c in COLUMNS})
    made = tables(rows, cfg)
    (out / "table2.md").write_text("\n".join(t.markdown() for t in made) or "Table 2: no run with a period summary.\n")
    return made


def missing_messages(run: RunData) -> list[str]:
    """One message per topic the run lacks, naming the outputs skipped for it."""
    messages = []
    for topic in run.missing:
        if topic == BUS_VOLTAGE and run.summary is not None and not run.is_static:
            continue  # day runs do not need per-iteration voltages
        if topic in SKIPPED_BY_TOPIC:
            messages.append(f"run {run.name}: no messages on topic {topic} in bag {run.path}; "
                            f"skipped {SKIPPED_BY_TOPIC[topic]}")
    return messages


def compare(bags: Sequence[Path], out: Path, config: Path = DEFAULT_SYSTEM_FILE) -> list[str]:
    """Read the bags, write table2.{md,csv}, the figures and report.html into ``out``; return the messages."""
    cfg = load_system(config)
    runs = [read_run(b) for b in bags]
    out.mkdir(parents=True, exist_ok=True)
    messages = [m for r in runs for m in missing_messages(r)]
    made = write_tables([table_row(r, cfg) for r in runs if r.summary is not None], out, cfg)
    figs, skipped = figures.make_all(runs, cfg, out)
    messages += skipped
    metadata = {"config": str(Path(config).resolve()), "bags": ", ".join(str(Path(b).resolve()) for b in bags)}
    report.write_report(out / "report.html", made, figs, messages, metadata)
    return messages


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bess_dist_ctrl.compare", description=__doc__.splitlines()[0])
    parser.add_argument("bags", nargs="+", type=Path, help="rosbag2 bag directories (sqlite3 or mcap)")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--config", type=Path, default=DEFAULT_SYSTEM_FILE, help="system.yaml of the runs")
    args = parser.parse_args(argv)
    try:
        messages = compare(args.bags, args.out, args.config)
    except (BagError, ConfigError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for message in messages:
        print(f"note: {message}", file=sys.stderr)
    print(f"wrote {args.out / 'table2.md'}, {args.out / 'table2.csv'}, figures and {args.out / 'report.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
