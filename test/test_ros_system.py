"""The ROS 2 system as real processes: bringup runs, bags, equivalence with the in-process study, graph checks.

Every test uses its own ROS_DOMAIN_ID and localhost-only discovery; bags go to tmp_path.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from ros_helpers import (
    ROOT,
    Probe,
    child_pids,
    read_bag,
    ros_env,
    run_bringup,
    start_bringup,
    still_running,
    stop_bringup,
    wait_active,
)

from bess_dist_ctrl.analysis.progress import PERIOD_PROGRESS
from bess_dist_ctrl.control.inprocess import run_day, run_static
from bess_msgs_py.messages import PeriodSummary, Setpoint
from grid_sim_node.battery import active_power_bounds
from grid_sim_node.config import load_system, stressed_variant

TOL = 1e-9


@pytest.fixture(scope="module")
def cfg():
    return load_system()


def setpoints_by_iteration(bag_msgs: dict, prefix: str, bess_nodes) -> dict[int, dict[int, Setpoint]]:
    """iteration -> BESS node -> setpoint of period 0."""
    out: dict[int, dict[int, Setpoint]] = {}
    for b in bess_nodes:
        for msg in bag_msgs[f"{prefix}/bess/node_{b}/setpoint"]:
            sp = Setpoint.from_msg(msg, "bag")
            out.setdefault(sp.iteration, {})[b] = sp
    return out


def check_limits(cfg, bag_msgs: dict, prefix: str) -> None:
    """No setpoint that left a controller exceeds the BESS limits of the static case."""
    energy = cfg.static.soc_initial * cfg.bess.energy_capacity_puh
    lower, upper = active_power_bounds(cfg.bess, energy, cfg.control.period_h)
    for z, b in enumerate(cfg.bess.nodes):
        for msg in bag_msgs[f"{prefix}/bess/node_{b}/setpoint"]:
            sp = Setpoint.from_msg(msg, "bag")
            assert lower[z] - 1e-12 <= sp.p_setpoint_pu <= upper[z] + 1e-12
            assert abs(sp.q_setpoint_pu) <= cfg.bess.q_max_pu[z] + 1e-12


def check_static_bag(cfg, bag, mode: str, prefix: str = "") -> None:
    assert (bag / "metadata.yaml").is_file()
    msgs = read_bag(bag)
    for topic in (f"{prefix}/clock", f"{prefix}/diagnostics", f"{prefix}/grid/period_summary",
                  f"{prefix}/grid/bus_voltage" if mode == "distributed" else f"{prefix}/grid/state"):
        assert msgs.get(topic), f"{topic} missing from the bag"
    ref = run_static(cfg, mode, record=True)
    (summary_msg,) = msgs[f"{prefix}/grid/period_summary"]
    summary = PeriodSummary.from_msg(summary_msg, "bag")
    assert summary.iterations == ref.iterations
    np.testing.assert_allclose(summary.p_applied_pu, ref.p_pu, rtol=0, atol=TOL)
    np.testing.assert_allclose(summary.q_applied_pu, ref.q_pu, rtol=0, atol=TOL)
    by_it = setpoints_by_iteration(msgs, prefix, cfg.bess.nodes)
    last = by_it[ref.iterations]
    np.testing.assert_allclose([last[b].p_setpoint_pu for b in cfg.bess.nodes], ref.p_pu, rtol=0, atol=TOL)
    np.testing.assert_allclose([last[b].q_setpoint_pu for b in cfg.bess.nodes], ref.q_pu, rtol=0, atol=TOL)
    if mode == "distributed":  # every iteration, not only the last, matches the in-process loop
        for rec in ref.history:
            got = by_it[rec.iteration]
            np.testing.assert_allclose([got[b].p_setpoint_pu for b in cfg.bess.nodes], rec.p_setpoint_pu,
                                       rtol=0, atol=TOL)
            np.testing.assert_allclose([got[b].q_setpoint_pu for b in cfg.bess.nodes], rec.q_setpoint_pu,
                                       rtol=0, atol=TOL)
        # the figures carried by the setpoints after the last update meet the stop rule at every controller
        after = by_it[ref.iterations + 1]
        c = cfg.control
        assert all(after[b].max_voltage_change_pu < c.stop_voltage_change_pu
                   and after[b].primal_residual_pu < c.stop_primal_residual_pu for b in cfg.bess.nodes)
    check_limits(cfg, msgs, prefix)
    for b in cfg.bess.nodes:  # bringup took the controllers down through their lifecycle: a hold came last
        assert Setpoint.from_msg(msgs[f"{prefix}/bess/node_{b}/setpoint"][-1], "bag").iteration == 0
    clock_s = [m.clock.sec + m.clock.nanosec * 1e-9 for m in msgs[f"{prefix}/clock"]]
    assert clock_s == sorted(clock_s) and clock_s[0] == 0.0


@pytest.mark.parametrize("mode", ["distributed", "centralized"])
def test_static_case_matches_in_process_study(cfg, tmp_path, mode):
    bag = tmp_path / f"static_{mode}"
    summary = run_bringup(bag, mode)
    assert summary["periods"] == 1
    assert all(code == 0 for code in summary["exit_codes"].values()), summary
    check_static_bag(cfg, bag, mode)


def test_two_feeders_in_one_graph_do_not_cross_talk(cfg, tmp_path):
    env = ros_env()
    bag_a, bag_b = tmp_path / "a", tmp_path / "b"
    proc_a = start_bringup(bag_a, "distributed", env=env, extra=["--namespace", "/feeder_a"])
    proc_b = start_bringup(bag_b, "centralized", env=env, extra=["--namespace", "/feeder_b"])
    for proc in (proc_a, proc_b):
        _, err = proc.communicate(timeout=150)
        assert proc.returncode == 0, err[-3000:]
    check_static_bag(cfg, bag_a, "distributed", "/feeder_a")
    check_static_bag(cfg, bag_b, "centralized", "/feeder_b")
    topics_a = set(read_bag(bag_a))
    assert all(t.startswith("/feeder_a/") for t in topics_a), topics_a
    # the clocks are separate: feeder A's bag holds exactly its own two ticks (period 0 and the end of the case)
    assert len(read_bag(bag_a)["/feeder_a/clock"]) == 2


def test_controller_subscribes_only_to_its_zone_and_neighbours_and_holds_safely(cfg):
    """Live graph: bess_ctrl_9's subscriptions; a bad bess_node fails configure; deactivate holds a safe setpoint."""
    from lifecycle_msgs.msg import Transition
    from std_msgs.msg import Float64MultiArray

    from bess_dist_ctrl.ros.bringup import node_command
    from bess_msgs_py import topics
    from grid_sim_node.feeder import Feeder
    from grid_sim_node.ros.common import ROUND_QOS
    from grid_sim_node.zones import build_zone_models

    env = ros_env()
    # no plant, neighbours or recorder: the probe stands in for them (expected_recorders 0)
    good = subprocess.Popen(node_command("bess_dist_ctrl", "bess_ctrl_9", "",
                                         {"bess_node": 9, "expected_recorders": 0, "match_timeout_s": 1.0,
                                          "authentication": "false"},
                                         "controller.yaml"),
                            env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    bad = subprocess.Popen(node_command("bess_dist_ctrl", "bess_ctrl_bad", "", {"bess_node": 99}, "controller.yaml"),
                           env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    probe = Probe(env)
    held: list[Setpoint] = []
    probe.node.create_subscription(Float64MultiArray, "/" + topics.setpoint(9),
                                   lambda m: held.append(Setpoint.from_msg(m, "t")), ROUND_QOS)
    try:
        assert probe.change_state("/bess_ctrl_9", Transition.TRANSITION_CONFIGURE)
        assert not probe.change_state("/bess_ctrl_bad", Transition.TRANSITION_CONFIGURE)
        model = build_zone_models(cfg, Feeder(cfg.buses))[cfg.bess.nodes.index(9)]
        expected = {"/" + topics.zone_measurement(9)} | {"/" + topics.multipliers(cfg.bess.nodes[z])
                                                         for z in model.neighbour_zones}
        infrastructure = {"/clock", "/parameter_events"}
        end = time.monotonic() + 20
        subs: set[str] = set()
        while time.monotonic() < end:
            subs = {n for n, _ in probe.node.get_subscriber_names_and_types_by_node("bess_ctrl_9", "/")}
            if expected <= subs:
                break
            probe.spin()
        assert subs - infrastructure == expected
        # nobody listens to its multipliers yet: activating would lose the first rounds, so it refuses
        assert not probe.change_state("/bess_ctrl_9", Transition.TRANSITION_ACTIVATE)
        for _ in model.neighbour_zones:  # the probe plays the neighbours
            probe.node.create_subscription(Float64MultiArray, "/" + topics.multipliers(9), lambda m: None,
                                           ROUND_QOS)
        assert probe.change_state("/bess_ctrl_9", Transition.TRANSITION_ACTIVATE)
        assert probe.change_state("/bess_ctrl_9", Transition.TRANSITION_DEACTIVATE)
        end = time.monotonic() + 10
        while not held and time.monotonic() < end:
            probe.spin()
        assert held and held[-1].iteration == 0 and held[-1].p_setpoint_pu == 0.0 and held[-1].q_setpoint_pu == 0.0
    finally:
        probe.close()
        for proc in (good, bad):
            proc.send_signal(2)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
    assert "bess_node" in bad.stderr.read()


def test_deactivated_controller_holds_its_bess_while_the_rest_carries_on(cfg, tmp_path):
    import shutil

    from lifecycle_msgs.msg import Transition

    from grid_sim_node.config import CONFIG_DIR

    # without BESS 27 the other zones cannot meet the stop rule: cap the iterations so the run stays short
    cfg_dir = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, cfg_dir, ignore=shutil.ignore_patterns("ros", "tools"))
    system = cfg_dir / "system.yaml"
    system.write_text(system.read_text().replace("max_iterations: 300", "max_iterations: 20"))
    assert "max_iterations: 20" in system.read_text()
    env = ros_env()
    bag = tmp_path / "deactivate"
    periods = 200
    proc = start_bringup(bag, "distributed", case="day", env=env,
                         extra=["--periods", str(periods), "--config", str(system)])
    probe = Probe(env)
    try:
        assert wait_active(probe, "/bess_ctrl_27"), "bess_ctrl_27 never became active"
        time.sleep(0.5)  # let the case get under way (200 periods take well over 5 s)
        ok = probe.change_state("/bess_ctrl_27", Transition.TRANSITION_DEACTIVATE)
        assert ok, "could not deactivate bess_ctrl_27"
    finally:
        probe.close()
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        stop_bringup(proc)
        raise
    assert proc.returncode == 0, err[-3000:]
    msgs = read_bag(bag)
    summaries = sorted((PeriodSummary.from_msg(m, "bag") for m in msgs["/grid/period_summary"]),
                       key=lambda s: s.period)
    assert [s.period for s in summaries] == list(range(periods))
    z = cfg.bess.nodes.index(27)
    assert summaries[-1].p_applied_pu[z] == 0.0 and summaries[-1].q_applied_pu[z] == 0.0
    diag_text = " ".join(st.message for m in msgs["/diagnostics"] for st in m.status)
    assert "missing neighbour" in diag_text and "deactivated" in diag_text


def test_bringup_rejects_existing_bag(tmp_path):
    bag = tmp_path / "exists"
    bag.mkdir()
    proc = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.bringup", "--mode", "none", "--case", "static",
                           "--bag", str(bag)], env=ros_env(), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "exists" in proc.stderr


@pytest.mark.parametrize(("sig", "sigint_ignored"), [(signal.SIGINT, False), (signal.SIGTERM, False),
                                                     (signal.SIGINT, True)],
                         ids=["ctrl_c", "sigterm", "ctrl_c_after_background_start"])
def test_a_stop_signal_stops_every_process_and_leaves_a_readable_bag(cfg, tmp_path, sig, sigint_ignored):
    """Ctrl-C, a supervisor's SIGTERM, and SIGINT to a bringup its shell started with SIGINT ignored (``&``)
    all take the run down cleanly: exit 128 + the signal's number, every child gone, the bag readable."""
    bag = tmp_path / "interrupted"
    proc = start_bringup(bag, "distributed", case="day", sigint_ignored=sigint_ignored)
    # well into the day case: bringup's first progress line (a tenth of the day done), not a fixed sleep, which a
    # slow host's start-up could outlast with no period closed yet
    lines: list[str] = []
    progressed = threading.Event()

    def read_stderr() -> None:
        for line in proc.stderr:
            lines.append(line)
            if line.startswith(PERIOD_PROGRESS):
                progressed.set()

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    if not progressed.wait(timeout=180):
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
        reader.join(timeout=10)
        pytest.fail(f"no period progress from bringup in 180 s (exit {proc.returncode}):\n{''.join(lines)[-4000:]}")
    children = child_pids(proc.pid)
    proc.send_signal(sig)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        # let it end what it is doing (at the latest with the day), so that the next test starts on a quiet machine,
        # and show what bringup was doing meanwhile
        proc.wait(timeout=300)
        reader.join(timeout=10)
        log = "".join(line for line in lines if "periods/s" not in line)  # without the progress lines
        pytest.fail(f"bringup took more than 60 s to stop after {sig.name} (exit {proc.returncode}):\n{log[-4000:]}")
    reader.join(timeout=10)
    proc.stdout.close()
    err = "".join(lines)
    assert proc.returncode == 128 + sig, err[-3000:]
    assert f"interrupted by {sig.name}" in err
    assert len(children) >= 9, children  # recorder, plant, seven controllers
    assert not still_running(children), "a child outlived bringup"
    assert (bag / "metadata.yaml").is_file()
    msgs = read_bag(bag)
    summaries = [PeriodSummary.from_msg(m, "bag") for m in msgs["/grid/period_summary"]]
    assert msgs["/clock"] and summaries, "the interrupted run recorded nothing"
    assert len(summaries) < 1440


def test_none_mode_runs_without_controllers(cfg, tmp_path):
    bag = tmp_path / "none"
    summary = run_bringup(bag, "none", extra=["--plant", "distflow"])
    assert set(summary["exit_codes"]) == {"grid_sim", "recorder"}
    (msg,) = read_bag(bag)["/grid/period_summary"]
    s = PeriodSummary.from_msg(msg, "bag")
    ref = run_static(cfg, "none", plant_model="distflow")
    assert s.iterations == 0 and not s.p_applied_pu.any()
    assert s.v_max_pu == pytest.approx(float(ref.measurement.voltage_pu.max()), abs=1e-12)


def test_none_mode_runs_the_whole_day_and_records_every_period(cfg, tmp_path):
    """Regression: the uncontrolled day once chained 1440 periods recursively and overflowed the stack."""
    bag = tmp_path / "day_none"
    summary = run_bringup(bag, "none", case="day", timeout_s=180)
    assert summary["periods"] == 1440
    # when each period closed, as bringup heard it (bench/bench_auth.py compares runs side by side with these)
    done = summary["period_done_s"]
    assert sorted(p for p, _ in done) == list(range(1440))
    seconds = [s for _, s in done]
    # run_s is rounded to 1 ms
    assert seconds == sorted(seconds) and 0.0 <= seconds[0] and seconds[-1] <= summary["run_s"] + 5e-4
    assert summary["activated_at_s"] > 0.0
    summaries = [PeriodSummary.from_msg(m, "bag") for m in read_bag(bag)["/grid/period_summary"]]
    assert sorted(s.period for s in summaries) == list(range(1440))
    ref = run_day(cfg, "none")
    np.testing.assert_allclose([s.v_max_pu for s in sorted(summaries, key=lambda s: s.period)], ref.v_max_pu,
                               atol=1e-12)


@pytest.mark.parametrize("mode", ["distributed", "centralized"])
def test_stressed_static_case_over_ros_holds_the_upper_limit(cfg, tmp_path, mode):
    """bringup --variant stressed: the plant's PV at cases.stressed.pv_scale times its rating, where the upper
    limit binds; the bag equals the in-process study of the stressed variant, and V max sits at 1.05 p.u."""
    stressed = stressed_variant(cfg)
    bag = tmp_path / f"stressed_static_{mode}"
    summary = run_bringup(bag, mode, extra=["--variant", "stressed"])
    assert summary["periods"] == 1 and set(summary["exit_codes"].values()) == {0}, summary
    check_static_bag(stressed, bag, mode)
    (msg,) = read_bag(bag)["/grid/period_summary"]
    v_max = PeriodSummary.from_msg(msg, "bag").v_max_pu
    assert cfg.v_upper_pu - 1e-4 < v_max < cfg.v_upper_pu + 1e-4  # binding, to the distributed stop tolerance
