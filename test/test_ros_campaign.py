"""The fault campaign over DDS, a few scenarios of it (the whole campaign is a bench: README, faults).

Real processes: a controller SIGKILLed and started again, a fault relay dropping a tenth of the round
messages, and a partition between two network namespaces (root only: without it the campaign says
so and this test fails, it is not skipped)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from ros_helpers import ROOT, child_pids, ros_env, still_running

SCENARIOS = ("controller_kill_restart", "drop_10pct", "partition_heal")
PERIODS = 15


@pytest.fixture(scope="module")
def rows() -> dict[str, dict]:
    out = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.faults", "--transport", "ros", "--scenario",
                          *SCENARIOS, "--periods", str(PERIODS), "--json"], cwd=ROOT, env=ros_env(),
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-4000:]
    return {r["name"]: r for r in json.loads(out.stdout)["scenarios"]}


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_goal_of_the_campaign_is_met_over_dds(rows, name):
    r = rows[name]
    assert r["transport"] == "ros" and r["periods"] == PERIODS and not r["stalled"], r
    assert r["setpoints_beyond_ratings"] == 0, r
    assert r["overvoltage_minutes"] <= r["fallback_overvoltage_minutes"], r
    assert r["fallback_overvoltage_minutes"] > 0, r  # the stretch needs the controllers: fallback alone fails
    assert r["rejoin_periods"] is None or r["rejoin_periods"] <= 1, r
    assert r["messages_lost_in_bag"] == 0, r


def test_the_faults_did_happen(rows):
    kill, drop, part = (rows[n] for n in SCENARIOS)
    assert kill["fallback_bess_periods"] > 0 and kill["rejoin_periods"] is not None  # it was dead, it came back
    assert drop["relay"]["dropped"] > 100 and drop["fallback_bess_periods"] == 0  # repeats, not fallback
    assert part["fallback_bess_periods"] >= 7 and part["rejoin_periods"] is not None  # all cut off, all back


def test_a_scenario_stopped_by_sigterm_takes_its_processes_down(tmp_path):
    """A scenario's process SIGTERMed mid-run (a supervisor, or a CI timeout) stops like bringup: exit 143, every
    process it started (the relay, recorder, plant and controllers) gone; before, they outlived it."""
    import os
    import signal
    import time

    log = tmp_path / "scenario.log"
    with log.open("w") as out:  # a file, not a pipe: a process that outlives the scenario cannot block the test
        proc = subprocess.Popen([sys.executable, "-m", "bess_dist_ctrl.ros.campaign", "delay_50ms", "--periods",
                                 "200", "--work", str(tmp_path / "work")], cwd=ROOT, env=ros_env(), stdout=out,
                                stderr=out)
    children: list[int] = []
    try:
        end = time.monotonic() + 90
        while not list(tmp_path.rglob("*.mcap")) and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.2)
        time.sleep(5.0)  # into the stretch
        children = child_pids(proc.pid)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=90)
        text = log.read_text()
        assert proc.returncode == 143, text[-3000:]
        assert "interrupted by SIGTERM" in text
        assert len(children) >= 10, children  # relay, recorder, plant, seven controllers
        assert not still_running(children), "a process outlived the scenario"
    finally:  # never leave a run behind, whatever failed
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in children:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
