"""Derive the project's balanced single-phase IEEE 37-node feeder from the IEEE source data.

Reads ``../shared/feeders/ieee37/`` (or ``--source DIR``) and writes ``config/feeder_ieee37.csv``:
one row per bus, numbered 1..37 depth-first from the substation bus 799 (children visited
in ascending IEEE name order), with the per-unit impedance of the branch that feeds the bus
from its parent and the bus's spot load at 100 % of peak.

Modelling choices (documented in docs/feeder.md):
- positive-sequence impedance of a transposed section: z1 = mean(Zaa,Zbb,Zcc) - mean(Zab,Zbc,Zca);
  shunt capacitance is dropped (LinDistFlow has none);
- the voltage regulator 799-799r is dropped; 799 is the slack bus at V0;
- XFM1 (709-775, 500 kVA, R = 2 x 0.045 %, X = 1.81 % on its own base) is a series branch,
  re-based to the system base; 775 carries no load;
- spot loads: the sum of all phase pairs at a bus, treated as constant PQ (the ZIP code is
  recorded in the source but LinDistFlow has no voltage dependence);
- base: 4.8 kV line-to-line, 1 MVA, so Z_base = 23.04 ohm.
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from pathlib import Path

BASE_KV = 4.8
BASE_MVA = 1.0
ROOT = "799"


def positive_sequence(row: dict[str, str]) -> float:
    """Positive-sequence value of a lower-triangular phase matrix row (aa, ab, bb, ac, bc, cc)."""
    self_terms = (float(row["aa"]) + float(row["bb"]) + float(row["cc"])) / 3.0
    mutual_terms = (float(row["ab"]) + float(row["bc"]) + float(row["ac"])) / 3.0
    return self_terms - mutual_terms


def derive(source: Path) -> list[dict[str, object]]:
    """Return the bus table rows, ordered by node number."""
    z_base = BASE_KV**2 / BASE_MVA
    codes: dict[str, dict[str, float]] = defaultdict(dict)
    with open(source / "linecodes.csv", newline="") as f:
        for row in csv.DictReader(f):
            codes[row["linecode"]][row["quantity"]] = positive_sequence(row)

    branches: dict[str, list[tuple[str, float, float, str]]] = defaultdict(list)
    with open(source / "lines.csv", newline="") as f:
        for row in csv.DictReader(f):
            code = codes[row["linecode"]]
            length = float(row["length_kft"])
            r_pu = code["r_ohm_per_kft"] * length / z_base
            x_pu = code["x_ohm_per_kft"] * length / z_base
            a, b = row["from_bus"], row["to_bus"]
            branches[a].append((b, r_pu, x_pu, row["name"]))
            branches[b].append((a, r_pu, x_pu, row["name"]))
    with open(source / "transformers.csv", newline="") as f:
        for row in csv.DictReader(f):
            if row["bus_hv"] == "sourcebus":
                continue  # the substation transformer sits behind the slack bus
            rebase = BASE_MVA / (float(row["kva"]) / 1000.0)
            r_pu = 2.0 * float(row["r_percent_per_winding"]) / 100.0 * rebase
            x_pu = float(row["xhl_percent"]) / 100.0 * rebase
            a, b = row["bus_hv"], row["bus_lv"]
            branches[a].append((b, r_pu, x_pu, row["name"]))
            branches[b].append((a, r_pu, x_pu, row["name"]))

    load_kw: dict[str, float] = defaultdict(float)
    load_kvar: dict[str, float] = defaultdict(float)
    with open(source / "spot_loads.csv", newline="") as f:
        for row in csv.DictReader(f):
            load_kw[row["bus"]] += float(row["kW"])
            load_kvar[row["bus"]] += float(row["kVAR"])

    rows: list[dict[str, object]] = []
    number: dict[str, int] = {}
    stack: list[tuple[str, str | None, float, float, str]] = [(ROOT, None, 0.0, 0.0, "")]
    while stack:
        bus, parent, r_pu, x_pu, name = stack.pop()
        number[bus] = len(number) + 1
        rows.append(
            {
                "node": number[bus],
                "ieee_bus": bus,
                "parent_node": 0 if parent is None else number[parent],
                "branch": name,
                "r_pu": r_pu,
                "x_pu": x_pu,
                "p_load_peak_mw": load_kw[bus] / 1000.0,
                "q_load_peak_mvar": load_kvar[bus] / 1000.0,
            }
        )
        children = sorted(c for c in branches[bus] if c[0] != parent)
        for child, r, x, nm in reversed(children):  # reversed so the smallest name is visited first
            stack.append((child, bus, r, x, nm))
    if len(rows) != 37:
        raise SystemExit(f"expected 37 buses, derived {len(rows)}")
    return rows


def main() -> None:
    here = Path(__file__).resolve().parents[1]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, default=here.parent.parent / "shared" / "feeders" / "ieee37")
    parser.add_argument("--out", type=Path, default=here / "feeder_ieee37.csv")
    args = parser.parse_args()
    rows = derive(args.source)
    with open(args.out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.10g}" if isinstance(v, float) else v) for k, v in row.items()})
    print(f"wrote {args.out} ({len(rows)} buses)")


if __name__ == "__main__":
    main()
