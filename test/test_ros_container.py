"""``bringup --container``: every zone controller a node of one process on one executor, with the same nodes,
topics and lifecycle as one process per BESS, and the same bag (the in-process study's iterates)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from ros_helpers import ROOT, read_bag, ros_env, run_bringup
from test_ros_system import check_static_bag

from bess_dist_ctrl.control.inprocess import run_day
from bess_msgs_py.messages import PeriodSummary

PERIODS = 30


def test_static_case_in_one_container_process_matches_in_process_study(cfg, tmp_path):
    bag = tmp_path / "static_container"
    summary = run_bringup(bag, "distributed", extra=["--container"])
    # one process holds the seven controllers (its CPU is one figure), and it exited by itself with 0 after
    # bringup took every node down through its lifecycle
    assert set(summary["exit_codes"]) == {"bess_ctrl_container", "grid_sim", "recorder"}, summary["exit_codes"]
    assert all(code == 0 for code in summary["exit_codes"].values()), summary
    check_static_bag(cfg, bag, "distributed")  # iterates, limits, the hold at deactivate, per node


def test_day_stretch_in_a_container_equals_the_in_process_day(cfg, tmp_path):
    bag = tmp_path / "day_container"
    run_bringup(bag, "distributed", case="day", extra=["--container", "--periods", str(PERIODS)], timeout_s=240)
    got = sorted((PeriodSummary.from_msg(m, "bag") for m in read_bag(bag)["/grid/period_summary"]),
                 key=lambda s: s.period)
    ref = run_day(cfg, "distributed", periods=PERIODS)
    assert [s.iterations for s in got] == list(ref.iterations)
    np.testing.assert_array_equal(np.array([s.p_applied_pu for s in got]), ref.p_pu)
    np.testing.assert_array_equal(np.array([s.q_applied_pu for s in got]), ref.q_pu)


def test_container_refuses_a_bess_the_feeder_does_not_have():
    out = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.container", "--bess-nodes", "9", "8"], cwd=ROOT,
                         env=ros_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--bess-nodes [9, 8]" in out.stderr, out.stderr
