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
from bess_dist_ctrl.analysis.bags import BUS_VOLTAGE, SUMMARY, BagError, RunData, read_run
from grid_sim_node.config import DEFAULT_SYSTEM_FILE, ConfigError, SystemConfig, load_system
from grid_sim_node.limits import over_voltage, under_voltage

COLUMNS = ("run", "case", "mode", "ploss_pu", "total_loss_pu", "ratio_total_over_ploss", "energy_lost_mwh",
           "peak_loss_pu", "minutes_above_upper", "minutes_below_lower", "soc_min", "soc_max",
           "iterations_mean", "iterations_max")
SKIPPED_BY_TOPIC = {SUMMARY: "its Table 2 row and Figs 7-13", BUS_VOLTAGE: "Figs 3-5"}


def table_row(run: RunData, cfg: SystemConfig) -> dict[str, float | int | str]:
    """One Table 2 row of a run with a period summary (static: losses; 24-hour: daily figures)."""
    s = run.summary
    assert s is not None
    row: dict[str, float | int | str] = {"run": run.name, "mode": run.mode}
    if run.is_static:
        loss = float(s.loss_eq13_pu[0])
        total = loss + float(s.regulation_cost_pu[0])
        row.update(case="static", ploss_pu=loss, total_loss_pu=total,
                   ratio_total_over_ploss=total / loss if loss else "")
    else:
        period_h = cfg.control.period_h
        minutes_per_period = cfg.control.period_s / 60.0
        row.update(case="day", energy_lost_mwh=float(np.sum(s.loss_eq13_pu)) * cfg.base_mva * period_h,
                   peak_loss_pu=float(np.max(s.loss_eq13_pu)),
                   minutes_above_upper=float(np.sum(over_voltage(s.v_max_pu, cfg.v_upper_pu)) * minutes_per_period),
                   minutes_below_lower=float(np.sum(under_voltage(s.v_min_pu, cfg.v_lower_pu)) * minutes_per_period))
    row.update(soc_min=float(np.min(s.soc)), soc_max=float(np.max(s.soc)),
               iterations_mean=float(np.mean(s.iterations)), iterations_max=int(np.max(s.iterations)))
    return row


def _fmt(value: float | int | str) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def write_tables(rows: Sequence[dict[str, float | int | str]], out: Path) -> str:
    """Write table2.csv (full precision) and table2.md; return the markdown."""
    with (out / "table2.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({c: repr(row[c]) if isinstance(row.get(c), float) else row.get(c, "") for c in COLUMNS})
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(_fmt(row.get(c, "")) for c in COLUMNS) + " |" for row in rows]
    markdown = ("Table 2: static case Ploss = loss of eq. (13), Total Loss = Ploss + regulation cost (p.u. on "
                "the system base); 24-hour runs: energy lost (MWh), peak loss, minutes outside the voltage "
                "limits, SoC range, iterations per period.\n\n" + "\n".join(lines) + "\n")
    (out / "table2.md").write_text(markdown)
    return markdown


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
    markdown = write_tables([table_row(r, cfg) for r in runs if r.summary is not None], out)
    figs, skipped = figures.make_all(runs, cfg, out)
    messages += skipped
    metadata = {"config": str(Path(config).resolve()), "bags": ", ".join(str(Path(b).resolve()) for b in bags)}
    report.write_report(out / "report.html", markdown, figs, messages, metadata)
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
