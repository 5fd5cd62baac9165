"""Benchmark of the ROS 2 system as real processes (localhost, its own ROS_DOMAIN_ID).

Prints: the tags' cost per packet (``bench_tags.py``, a tight loop), the 24-hour run with
and without authentication (``--pairs`` of each, in ABBA order; the day figures are means, the overhead
that of the summed times; per day the rounds the plant had to open again), the static distributed case
after start-up (period 0 to the end, as the plant measured it), the 24-hour distributed run time, the
mean wall time of one dual-ascent iteration over DDS (plant -> 7 controllers -> multipliers ->
setpoints -> plant) minus the in-process time of the same iteration (the DDS round-trip overhead), the
same day with every controller in one process (``--container``), the floor of the bare message pattern
(``floor.py``) in both layouts, with and without a recorder, each day against its recorded floor plus
the in-process maths, and the 24-hour equivalence with ``run_day`` (max |setpoint difference|).

    PYTHONPATH=. .venv/bin/python bench/bench_ros.py [--periods 1440] [--out bags/bench]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
from bench_tags import measure as measure_tags
from floor import floor_iteration_ms, floor_key
from ros_helpers import read_bag, ros_env, run_bringup

from bess_dist_ctrl.control.inprocess import run_day, run_static
from bess_msgs_py.messages import PeriodSummary
from grid_sim_node.config import load_system


def plant_report(bag: Path) -> dict[str, float]:
    """What the plant's diagnostics in ``bag`` say of the case: ``case_s``, the wall seconds from the start of
    period 0 to the end of the case as the plant measured them ("case complete": the case after start-up,
    without discovery or its settle), and ``resent_rounds``, the rounds whose opening it had to send again
    (the last "period done": a message late by ``resend_after_s``, which costs a day that much wall time)."""
    last: dict[str, dict[str, str]] = {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages(connections=[c for c in reader.connections if c.topic == "/diagnostics"]):
            for status in reader.deserialize(raw, conn.msgtype).status:
                if status.message in ("case complete", "period done"):
                    last[status.message] = {kv.key: kv.value for kv in status.values}
    if "case complete" not in last or "period done" not in last:
        raise RuntimeError(f"{bag}: no 'case complete' or 'period done' diagnostic from the plant")
    return {"case_s": float(last["case complete"]["seconds"]),
            "resent_rounds": int(last["period done"]["resent_rounds"])}


def cpu_by_role(cpu: dict[str, float]) -> dict[str, float]:
    """CPU seconds per process, the controllers summed into one figure."""
    out = {n: c for n, c in cpu.items() if not n.startswith("bess_ctrl_")}
    out["controllers"] = round(sum(c for n, c in cpu.items() if n.startswith("bess_ctrl_")), 2)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=1440, help="periods of the day case (1440 = 24 h)")
    ap.add_argument("--out", default="", help="keep the bags here (default: a temporary directory)")
    ap.add_argument("--auth-first", action="store_true", help="start with the authenticated day (default: without)")
    ap.add_argument("--pairs", type=int, default=2,
                    help="days with and without authentication, alternating ABBA... (default 2: four days)")
    args = ap.parse_args()
    cfg = load_system()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_ros_"))
    out.mkdir(parents=True, exist_ok=True)
    env = ros_env()

    static = run_bringup(out / "static_distributed", "distributed", env=env, timeout_s=300)
    static_case_s = plant_report(out / "static_distributed")["case_s"]
    t0 = time.perf_counter()
    ref_static = run_static(cfg, "distributed", record=False)
    in_process_s = time.perf_counter() - t0
    per_iter_ros_ms = 1e3 * static_case_s / static["iterations_total"]
    per_iter_local_ms = 1e3 * in_process_s / ref_static.iterations

    # the days with and without authentication in one run, ordered ABBA (BAAB with --auth-first) so that
    # neither a machine getting slower or faster during the run nor running first or second passes for the
    # cost of authentication; the overhead is that of the summed times of each kind
    runs = [("day_distributed_no_auth", ["--no-authentication"]), ("day_distributed", [])]
    if args.auth_first:
        runs = runs[::-1]
    order = [runs[(i + i // 2) % 2] for i in range(2 * max(args.pairs, 1))]  # A B B A A B B A ...
    done: dict[str, list[dict]] = {name: [] for name, _ in runs}
    resent: dict[str, list[int]] = {name: [] for name, _ in runs}
    for i, (name, extra) in enumerate(order):
        done[name].append(run_bringup(out / f"{name}_{i}", "distributed", case="day", env=env,
                                      extra=["--periods", str(args.periods), *extra], timeout_s=7200))
        resent[name].append(plant_report(out / f"{name}_{i}")["resent_rounds"])
    container = run_bringup(out / "day_container", "distributed", case="day", env=env,
                            extra=["--periods", str(args.periods), "--container"], timeout_s=7200)
    # the bare pattern in both layouts, without and with a process subscribed to every topic as the recorder is
    floors = {floor_key(c, r): floor_iteration_ms(env=env, container=c, recorder=r)
              for c in (False, True) for r in (False, True)}
    floor_ms = floors[floor_key(False, False)]
    day, day_plain = done["day_distributed"][-1], done["day_distributed_no_auth"][-1]
    auth_s = [r["run_s"] for r in done["day_distributed"]]
    plain_s = [r["run_s"] for r in done["day_distributed_no_auth"]]
    auth_cpu = [sum(r["cpu_s"].values()) for r in done["day_distributed"]]
    plain_cpu = [sum(r["cpu_s"].values()) for r in done["day_distributed_no_auth"]]
    ref_day = run_day(cfg, "distributed", periods=args.periods)
    msgs = read_bag(out / f"day_distributed_{max(i for i, (n, _) in enumerate(order) if n == 'day_distributed')}")
    summaries = sorted((PeriodSummary.from_msg(m, "bag") for m in msgs["/grid/period_summary"]),
                       key=lambda s: s.period)
    p = np.array([s.p_applied_pu for s in summaries])
    q = np.array([s.q_applied_pu for s in summaries])
    its = np.array([s.iterations for s in summaries])
    # a period of K iterations is K + 1 rounds (the last carries the figures that close it, docs/rounds.md): what
    # the day costs if its nodes added nothing to the bare pattern's rounds (floor.py, this run; recorded, as every
    # run is) but the maths of the in-process day (all of it serial: in the container the zones share one thread,
    # and the plant and the zones take turns within a round; one process per BESS can overlap its zones' maths on
    # 2 cores, so for that layout it is no bound)
    day_rounds = day["iterations_total"] + day["periods"]
    floor_plus_maths_s = {layout: day_rounds * floors[floor_key(container, True)] / 1e3 + ref_day.seconds
                          for layout, container in (("distributed", False), ("container", True))}
    result = {
        "static_case_s": round(static_case_s, 3), "static_from_activation_s": static["run_s"],
        "static_startup_s": static["startup_s"],
        "static_iterations": static["iterations_total"],
        "day_periods": day["periods"], "day_distributed_s": round(sum(auth_s) / len(auth_s), 3),
        "day_iterations": day["iterations_total"],
        "day_in_process_s": round(ref_day.seconds, 3),
        # every zone controller a node of one process (bringup --container), authenticated, same run
        "day_container_s": container["run_s"], "day_container_cpu_s": cpu_by_role(container["cpu_s"]),
        "day_container_over_in_process": round(container["run_s"] / ref_day.seconds, 2),
        "day_container_resent_rounds": plant_report(out / "day_container")["resent_rounds"],
        "day_without_authentication_s": round(sum(plain_s) / len(plain_s), 3),
        "day_order": [name for name, _ in order],
        "day_distributed_runs_s": auth_s, "day_without_authentication_runs_s": plain_s,
        # rounds the plant had to open again in each of those days (a loss-free run should have none)
        "day_distributed_resent_rounds": resent["day_distributed"],
        "day_without_authentication_resent_rounds": resent["day_distributed_no_auth"],
        "authentication_overhead": round(sum(auth_s) / sum(plain_s) - 1.0, 4),
        "authentication_overhead_per_pair": [round(a / b - 1.0, 4) for a, b in zip(auth_s, plain_s, strict=True)],
        "authentication_overhead_median_pair": round(float(np.median(np.array(auth_s) / np.array(plain_s))) - 1.0, 4),
        # the CPU of all processes, summed over the days of each kind (start-up included)
        "authentication_cpu_overhead": round(sum(auth_cpu) / sum(plain_cpu) - 1.0, 4),
        "authentication_cpu_overhead_per_pair": [round(a / b - 1.0, 4) for a, b in zip(auth_cpu, plain_cpu,
                                                                                       strict=True)],
        # CPU seconds of every process over the whole run (start-up included), to see where a cost lands
        "day_cpu_s": cpu_by_role(day["cpu_s"]), "day_without_authentication_cpu_s": cpu_by_role(day_plain["cpu_s"]),
        # per packet, a tight loop (bench_tags.py): a setpoint (one tag), multipliers (three tags)
        "tag_cost_us": measure_tags(20000),
        "iteration_ros_ms": round(per_iter_ros_ms, 3), "iteration_in_process_ms": round(per_iter_local_ms, 3),
        "dds_round_trip_ms": round(per_iter_ros_ms - per_iter_local_ms, 3),
        # the bare message pattern of one iteration (bench/floor.py), this run: what DDS alone costs
        "floor_iteration_ms": round(floor_ms, 3),
        "iteration_over_floor_plus_maths": round(per_iter_ros_ms / (floor_ms + per_iter_local_ms), 2),
        # the same pattern with the seven zones as nodes of one process (bringup --container), each layout also
        # recorded; per layout the day at the recorded floor plus the in-process maths, and the measured day over it
        **{k: round(v, 3) for k, v in floors.items() if k != floor_key(False, False)},
        "day_rounds": day_rounds,
        "day_recorded_floor_plus_maths_s": round(floor_plus_maths_s["distributed"], 2),
        "day_over_recorded_floor_plus_maths": round(sum(auth_s) / len(auth_s) / floor_plus_maths_s["distributed"], 2),
        "day_container_recorded_floor_plus_maths_s": round(floor_plus_maths_s["container"], 2),
        "day_container_over_recorded_floor_plus_maths": round(container["run_s"] / floor_plus_maths_s["container"], 2),
        "day_max_abs_p_diff_pu": float(np.max(np.abs(p - ref_day.p_pu))),
        "day_max_abs_q_diff_pu": float(np.max(np.abs(q - ref_day.q_pu))),
        "day_iterations_equal": bool(np.array_equal(its, ref_day.iterations)),
    }
    print(json.dumps(result))
    if not args.out:
        shutil.rmtree(out)
    ok = result["day_max_abs_p_diff_pu"] < 1e-9 and result["day_max_abs_q_diff_pu"] < 1e-9
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
