"""Real-time paced mode over ROS: a period lasts period_s / F of wall time (generous tolerance: the pacing is
dominated by sleeping, not CPU)."""

from __future__ import annotations

from ros_helpers import run_bringup
from rosbags.highlevel import AnyReader

from bess_dist_ctrl.analysis.bags import TYPESTORE
from bess_msgs_py.messages import PeriodSummary

FACTOR, PERIODS = 300.0, 6  # 60 s periods in 0.2 s each


def test_periods_follow_the_wall_clock_at_the_real_time_factor(cfg, tmp_path):
    bag = tmp_path / "paced"
    summary = run_bringup(bag, "distributed", case="day", timeout_s=180,
                extra=["--first-period", "700", "--periods", str(PERIODS), "--real-time-factor", str(FACTOR)])
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        conns = [c for c in reader.connections if c.topic == "/grid/period_summary"]
        got = [(t, PeriodSummary.from_msg(reader.deserialize(raw, c.msgtype), "bag"))
               for c, t, raw in reader.messages(connections=conns)]
        clocks = [c for c in reader.connections if c.topic == "/clock"]
        sim_s = [(m := reader.deserialize(raw, c.msgtype)).clock.sec + m.clock.nanosec * 1e-9
                 for c, _, raw in reader.messages(connections=clocks)]
    # /clock advances with wall time times the factor, not only at period starts, and never goes back
    assert sim_s == sorted(sim_s) and any(s % cfg.control.period_s > 1.0 for s in sim_s), sim_s[:20]
    assert [s.period for _, s in got] == list(range(PERIODS))
    span_s = (got[-1][0] - got[0][0]) * 1e-9
    expected_s = (PERIODS - 1) * cfg.control.period_s / FACTOR
    assert 0.7 * expected_s < span_s < 2.0 * expected_s, (span_s, expected_s)
    # within its 0.2 s a period iterates as far as it gets: each one applied at least one round; one that ran out
    # of time says so (not converged) and stopped below the iteration cap
    cap = cfg.control.stop_rule.max_iterations
    assert all(s.iterations >= 1 and (s.converged or s.iterations < cap) for _, s in got), [
        (s.iterations, s.converged) for _, s in got]
    # the reference central_ctrl (on by default in real time) gave the summaries their gap to the optimum: never
    # below it on the linear plant beyond rounding, small for a converged period (the stop rule met has left up
    # to 4e-4 of the optimum here), and the run's JSON reports it
    gaps = {s.period: (s.objective_gap_pu, s.converged) for _, s in got if s.objective_gap_pu is not None}
    assert len(gaps) >= PERIODS - 1, gaps  # the first period may close before its optimum comes
    assert all(g > -1e-9 for g, _ in gaps.values()), gaps
    optimum = {s.period: s.optimum_objective_pu for _, s in got}
    assert all(g < 1e-3 * optimum[t] for t, (g, converged) in gaps.items() if converged), gaps
    assert summary["reference_periods"] == len(gaps) and summary["objective_gap_pu_max"] == max(
        g for g, _ in gaps.values())
