"""Benchmark of the real-time paced mode: the same stretch of the day over ROS at several real-time factors.

For each factor F (0 = lock-step, as fast as the rounds go) one bringup of the distributed day case
over ``--periods`` periods from ``--first-period`` (default 11:30, the PV peak); prints one JSON
object with, per factor: the wall time of the case, iterations per period (mean, max), the share of
periods that converged before their time was up, the energy lost (loss_physical, MWh), minutes above
1.05 p.u., the largest difference of the applied setpoints from the lock-step run (p.u.), and the gap
to the centralised optimum (every run has the reference central_ctrl, ``--reference``): the periods whose
optimum came in time, the mean and largest gap (p.u.) and the summed gap over the summed optimum objective
(``bringup.gap_report``).

    PYTHONPATH=. .venv/bin/python bench/bench_realtime.py [--factors 0 6000 600 60] [--periods 60]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
from ros_helpers import read_bag, ros_env, run_bringup

from bess_dist_ctrl.ros.bringup import gap_report
from bess_msgs_py.messages import PeriodSummary
from grid_sim_node.config import load_system
from grid_sim_node.limits import over_voltage


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--factors", type=float, nargs="+", default=[0.0, 6000.0, 600.0, 60.0],
                    help="real-time factors to run (0 = lock-step, the reference; default 0 6000 600 60)")
    ap.add_argument("--periods", type=int, default=60, help="periods of the stretch (default 60)")
    ap.add_argument("--first-period", type=int, default=690, help="first period of the day (default 690, 11:30)")
    args = ap.parse_args()
    cfg = load_system()
    out = Path(tempfile.mkdtemp(prefix="bench_rt_"))
    env = ros_env()
    rows, reference = [], None
    factors = [0.0, *[f for f in args.factors if f != 0.0]]
    for factor in factors:
        bag = out / f"rt_{factor:g}"
        run = run_bringup(bag, "distributed", case="day", env=env, timeout_s=7200,
                          extra=["--first-period", str(args.first_period), "--periods", str(args.periods),
                                 "--real-time-factor", str(factor), "--reference", "--quiet"])
        s = sorted((PeriodSummary.from_msg(m, "bag") for m in read_bag(bag)["/grid/period_summary"]),
                   key=lambda x: x.period)
        p = np.array([x.p_applied_pu for x in s])
        q = np.array([x.q_applied_pu for x in s])
        if reference is None:
            reference = (p, q)
        its = np.array([x.iterations for x in s])
        rows.append({
            "real_time_factor": factor, "periods": len(s), "run_s": run["run_s"],
            "period_wall_s": cfg.control.period_s / factor if factor else None,
            "iterations_mean": round(float(its.mean()), 2), "iterations_max": int(its.max()),
            "converged_share": round(float(np.mean([x.converged for x in s])), 3),
            "energy_lost_mwh": round(float(sum(x.loss_physical_pu for x in s)) * cfg.base_mva * cfg.control.period_h,
                                     6),
            "minutes_above_upper": float(over_voltage(np.array([x.v_max_pu for x in s]), cfg.v_upper_pu).sum()
                                         * cfg.control.period_s / 60.0),
            "max_setpoint_diff_from_lockstep_pu": float(max(np.abs(p - reference[0]).max(),
                                                            np.abs(q - reference[1]).max())),
            **gap_report(s),
        })
    print(json.dumps({"first_period": args.first_period, "periods": args.periods, "runs": rows}))
    shutil.rmtree(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
