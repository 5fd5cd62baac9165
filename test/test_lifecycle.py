"""Lifecycle as in the ros2 lifecycle demos: cleanup destroys what configure created, every transition can
repeat, shutdown works from any state. Checked on the live graph of real processes."""

from __future__ import annotations

import subprocess
import time
from collections import Counter

import numpy as np
from ros_helpers import ROOT, Probe, keystore, ros_env

from bess_dist_ctrl.control.inprocess import run_static
from bess_dist_ctrl.ros.bringup import CENTRAL_MODULE, PLANT_MODULE, ZONE_MODULE, node_command
from bess_msgs_py import topics
from bess_msgs_py.messages import PeriodSummary

CONFIGURE, CLEANUP, ACTIVATE = 1, 2, 3
INACTIVE_SHUTDOWN, UNCONFIGURED_SHUTDOWN = 6, 5


def _endpoints(probe: Probe, node: str, own_topics: list[str]) -> tuple[Counter, Counter]:
    """How many publishers and subscriptions ``node`` has on each of ``own_topics`` (live graph, DDS level)."""
    pubs, subs = Counter(), Counter()
    for topic in own_topics:
        pubs[topic] = sum(1 for e in probe.node.get_publishers_info_by_topic(topic) if e.node_name == node)
        subs[topic] = sum(1 for e in probe.node.get_subscriptions_info_by_topic(topic) if e.node_name == node)
    return pubs, subs


def _wait_for(probe: Probe, done, timeout_s: float = 20.0) -> bool:
    end = time.monotonic() + timeout_s
    while not done() and time.monotonic() < end:
        probe.spin(0.05)
    return done()


def test_configure_cleanup_configure_activate_runs_a_case_with_one_endpoint_per_topic(cfg, tmp_path):
    """configure -> cleanup -> configure -> activate on every node, then the static case, as if never cycled."""
    from std_msgs.msg import Float64MultiArray

    from grid_sim_node.ros.common import ROUND_QOS

    env = ros_env()
    keys = keystore(tmp_path / "keys")
    names = [f"bess_ctrl_{b}" for b in cfg.bess.nodes]
    procs = [subprocess.Popen(node_command(ZONE_MODULE, name, "", {"bess_node": b, "expected_recorders": 0, **keys},
                                           "controller.yaml"), env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True) for name, b in zip(names, cfg.bess.nodes, strict=True)]
    procs.append(subprocess.Popen(node_command(PLANT_MODULE, "grid_sim", "", {"expected_recorders": 0, **keys},
                                               "grid_sim.yaml"), env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True))
    probe = Probe(env)
    summaries: list[PeriodSummary] = []
    probe.node.create_subscription(Float64MultiArray, "/" + topics.PERIOD_SUMMARY,
                                   lambda m: summaries.append(PeriodSummary.from_msg(m, "t")), ROUND_QOS)
    managed = [*names, "grid_sim"]
    published: dict[str, list[str]] = {}  # node -> topics it publishes; it subscribes to the others of own[node]
    own: dict[str, list[str]] = {}
    for b in cfg.bess.nodes:
        published[f"bess_ctrl_{b}"] = ["/" + topics.setpoint(b), "/" + topics.multipliers(b), "/diagnostics"]
        own[f"bess_ctrl_{b}"] = [*published[f"bess_ctrl_{b}"], "/" + topics.zone_measurement(b)]
    published["grid_sim"] = ["/" + topics.zone_measurement(b) for b in cfg.bess.nodes] + [
        "/" + topics.PERIOD_SUMMARY, "/diagnostics"]
    own["grid_sim"] = [*published["grid_sim"], *("/" + topics.setpoint(b) for b in cfg.bess.nodes)]
    try:
        for transition in (CONFIGURE, CLEANUP):
            for name in managed:
                assert probe.change_state("/" + name, transition), f"{name}: transition {transition} failed"
        # after cleanup nothing configure made is left on the graph
        assert _wait_for(probe, lambda: all(sum(_endpoints(probe, n, own[n])[0].values()) == 0 for n in managed))
        for name in managed:
            assert probe.change_state("/" + name, CONFIGURE), f"{name}: second configure failed"
        def one_each() -> bool:
            for n in managed:
                pubs, _ = _endpoints(probe, n, own[n])
                if any(pubs[t] != 1 for t in published[n]):
                    return False
            return True

        assert _wait_for(probe, one_each), {n: _endpoints(probe, n, own[n]) for n in managed}
        for name in managed:
            pubs, subs = _endpoints(probe, name, own[name])
            for t in own[name]:
                assert (pubs[t], subs[t]) == ((1, 0) if t in published[name] else (0, 1)), (name, t, pubs, subs)
        for name in managed:  # controllers first; activating the plant starts the case
            assert probe.change_state("/" + name, ACTIVATE), f"{name}: activate failed"
        assert _wait_for(probe, lambda: bool(summaries), timeout_s=60.0), "the case did not complete"
    finally:
        probe.close()
        for proc in procs:
            proc.send_signal(2)
        for proc in procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
    ref = run_static(cfg, "distributed", record=False)
    (s,) = summaries
    assert s.iterations == ref.iterations
    np.testing.assert_allclose(s.p_applied_pu, ref.p_pu, rtol=0, atol=1e-9)
    errors = "".join(p.stderr.read() for p in procs)
    assert "rejected" not in errors, errors[-3000:]  # no duplicate subscription saw its own messages twice


def test_shutdown_works_from_unconfigured_and_from_inactive_and_the_process_then_exits(cfg):
    env = ros_env()
    procs = {name: subprocess.Popen(node_command(CENTRAL_MODULE, name, "", {"expected_recorders": 0,
                                                                            "authentication": "false"},
                                                 "centralized.yaml"), env=env, cwd=ROOT,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for name in ("central_a", "central_b")}
    probe = Probe(env)
    setpoint = "/" + topics.setpoint(cfg.bess.nodes[0])
    try:
        assert probe.change_state("/central_a", UNCONFIGURED_SHUTDOWN)
        assert probe.change_state("/central_b", CONFIGURE)
        assert _wait_for(probe, lambda: _endpoints(probe, "central_b", [setpoint])[0][setpoint] == 1)
        assert probe.change_state("/central_b", INACTIVE_SHUTDOWN)
        assert _wait_for(probe, lambda: _endpoints(probe, "central_b", [setpoint])[0][setpoint] == 0)
        # a finalized node has nothing left to do: its process ends by itself, cleanly (no signal needed)
        assert [procs[n].wait(timeout=15) for n in ("central_a", "central_b")] == [0, 0]
    finally:
        probe.close()
        for proc in procs.values():
            proc.send_signal(2)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
