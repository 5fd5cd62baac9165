"""The wall cost of authentication on the 24-hour day, with and without tags run at the same time (issue 10).

``bench_ros.py`` times days one after the other (ABBA), and on a shared host the speed of the same work drifts
by ±20 % from one minute to the next (one 240-period stretch took 20.3 to 28.3 s in eight runs of one session),
more than the few per cent the tags cost. Here the two feeders of a pair run **at once**, each on its own ROS
domain, so that whatever slows the host slows both:

* both start together and run the whole day; bringup notes when each period's summary reaches it on the
  machine's steady clock, the same clock for both;
* the span compared runs from period ``--from-period`` (after start-up) to the last period the slower feeder
  had closed when the faster one finished (so both were running throughout), each feeder's time over the
  same periods;
* the pair's figure is the ratio of the two spans; the pairs alternate which feeder is started first, and
  control pairs run the same configuration twice (their ratio is the method's own noise: it should read 1).

Both feeders share 2 cores, so each runs at a half to a third of its speed alone; the ratio is that of their
costs under the same contention (which may make the tags' share larger than on a feeder alone). Prints one
JSON object: per pair the wall and CPU figures, their means, the controls' largest deviation.
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
from ros_helpers import ros_env, run_bringup

PLAIN = ["--no-authentication"]


def period_times(summary: dict) -> tuple[np.ndarray, np.ndarray]:
    """(period, steady-clock time in s) of every period of a bringup run as its JSON summary gives them
    (``period_done_s``: when the period's summary reached bringup, after ``activated_at_s``), by period."""
    points = {int(period): summary["activated_at_s"] + seconds for period, seconds in summary["period_done_s"]}
    if len(points) < 2:
        raise RuntimeError("fewer than two periods closed")
    periods = np.array(sorted(points))
    return periods, np.array([points[p] for p in periods])


def common_span(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray],
                from_period: int) -> tuple[float, float, float, float]:
    """Both feeders' seconds over the same periods while both ran: from ``from_period`` to the period the slower
    one had reached when the faster one reported its last period. Returns (seconds of a, seconds of b, first
    period, last period)."""
    end = min(a[1][-1], b[1][-1])  # the faster feeder's last period: from then on the other one runs alone
    reached = min(float(np.interp(end, t, p)) for p, t in (a, b))
    last = float(np.floor(reached))
    if last <= from_period + 1:
        raise ValueError(f"no common span: the slower feeder had reached period {reached:.1f} when the faster one "
                         f"ended, not beyond period {from_period}")
    spans = [float(np.interp(last, p, t) - np.interp(from_period, p, t)) for p, t in (a, b)]
    return spans[0], spans[1], float(from_period), last


def _run_together(runs: list[tuple[Path, list[str], dict[str, str]]], periods: int,
                  timeout_s: float) -> list[dict]:
    """Start every (bag, flags, env) bringup of the day at once; their JSON summaries once all have ended (a run
    that fails or times out raises, as ``run_bringup`` does)."""
    with ThreadPoolExecutor(max_workers=len(runs)) as pool:
        futures = [pool.submit(run_bringup, bag, "distributed", "day", env,
                               ["--periods", str(periods), "--quiet", *flags], timeout_s) for bag, flags, env in runs]
        return [f.result() for f in futures]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=4, help="pairs with and without authentication (default 4)")
    ap.add_argument("--controls", type=int, default=1,
                    help="control pairs, the same configuration twice: without, then with authentication (default 1)")
    ap.add_argument("--periods", type=int, default=1440, help="periods of the day case (1440 = 24 h)")
    ap.add_argument("--from-period", type=int, default=20, help="first period of the span compared (after start-up)")
    ap.add_argument("--out", default="", help="keep the bags here (default: a temporary directory)")
    args = ap.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_auth_"))
    out.mkdir(parents=True, exist_ok=True)
    domains = random.sample(range(1, 102), 2)
    plan = [("pair", i) for i in range(args.pairs)] + [("control", i) for i in range(args.controls)]
    pairs, controls = [], []
    for kind, i in plan:
        if kind == "pair":  # which one starts first alternates (A first, then B first, ...)
            flags = [(PLAIN, "without"), ([], "with")] if i % 2 == 0 else [([], "with"), (PLAIN, "without")]
        else:  # without authentication both, then with it both
            flags = [(PLAIN, "without"), (PLAIN, "without")] if i % 2 == 0 else [([], "with"), ([], "with")]
        runs = [(out / f"{kind}{i}_{k}_{name}", f, ros_env(domains[k])) for k, (f, name) in enumerate(flags)]
        summaries = _run_together(runs, args.periods, timeout_s=7200)
        times = [period_times(x) for x in summaries]
        first_s, second_s, p0, p1 = common_span(times[0], times[1], args.from_period)
        row = {"started": [name for _, name in flags], "periods": [p0, p1], "span_s": [round(first_s, 3),
               round(second_s, 3)], "run_s": [s["run_s"] for s in summaries],
               "cpu_s": [round(sum(s["cpu_s"].values()), 2) for s in summaries]}
        if kind == "pair":
            with_s, without_s = (second_s, first_s) if flags[0][1] == "without" else (first_s, second_s)
            row["overhead"] = round(with_s / without_s - 1.0, 4)
            cpu_with, cpu_without = row["cpu_s"][::-1] if flags[0][1] == "without" else row["cpu_s"]
            row["cpu_overhead"] = round(cpu_with / cpu_without - 1.0, 4)  # whole runs: their lone tails included
            pairs.append(row)
        else:
            row["second_over_first"] = round(second_s / first_s - 1.0, 4)
            controls.append(row)
        print(json.dumps({kind: row}), file=sys.stderr, flush=True)
    overheads = np.array([r["overhead"] for r in pairs])
    result = {
        "pairs": pairs, "controls": controls,
        "authentication_overhead_mean": round(float(overheads.mean()), 4) if len(overheads) else None,
        "authentication_overhead_se": (round(float(overheads.std(ddof=1) / np.sqrt(len(overheads))), 4)
                                       if len(overheads) > 1 else None),
        "authentication_cpu_overhead_mean": (round(float(np.mean([r["cpu_overhead"] for r in pairs])), 4)
                                             if pairs else None),
        "control_deviation_max": (round(max(abs(r["second_over_first"]) for r in controls), 4) if controls else None),
    }
    print(json.dumps(result))
    if not args.out:
        shutil.rmtree(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
