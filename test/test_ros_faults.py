"""Faults over DDS, with real processes: a controller killed with SIGKILL and started again, bad parameters."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from lifecycle_msgs.msg import State
from ros_helpers import (
    ROOT,
    Probe,
    bringup_failed,
    keystore,
    read_bag,
    ros_env,
    start_bringup,
    stop_bringup,
    wait_active,
    wait_state,
)

from bess_dist_ctrl.ros.bringup import ZONE_MODULE, node_command
from bess_msgs_py.messages import PeriodSummary
from bess_msgs_py.protocol import FALLBACK, OPTIMISED

CONFIGURE, ACTIVATE = 1, 3


def _pid_of(node_name: str, domain_id: str) -> int:
    """The pid of the process running ``node_name`` on ROS domain ``domain_id`` (Linux /proc)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
            environ = (entry / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"__node:={node_name}".encode() in cmdline and f"ROS_DOMAIN_ID={domain_id}".encode() in environ:
            return int(entry.name)
    raise AssertionError(f"no process runs {node_name} on domain {domain_id}")


def test_a_controller_killed_with_sigkill_and_started_again_rejoins_and_the_feeder_never_stalls(cfg, tmp_path):
    import shutil

    from grid_sim_node.config import CONFIG_DIR

    # every period runs its 30-iteration cap (~0.2 s): the case outlasts the kill, the restart and the rejoin
    cfg_dir = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, cfg_dir, ignore=shutil.ignore_patterns("ros", "tools"))
    system = cfg_dir / "system.yaml"
    text = system.read_text().replace("max_iterations: 300", "max_iterations: 30")
    system.write_text(text.replace("stop_voltage_change_pu: 1.0e-5", "stop_voltage_change_pu: 1.0e-12"))
    env = ros_env()
    bag = tmp_path / "kill"
    periods = 150
    keys = keystore(tmp_path / "keys")
    proc = start_bringup(bag, "distributed", case="day", env=env,
                         extra=["--periods", str(periods), "--config", str(system), "--keystore", keys["keystore"]])
    probe = Probe(env)
    fresh = None
    try:
        assert wait_active(probe, "/grid_sim"), bringup_failed(proc, "the plant never became active")
        time.sleep(3.0)  # into the case
        os.kill(_pid_of("bess_ctrl_21", env["ROS_DOMAIN_ID"]), signal.SIGKILL)
        time.sleep(4.0)  # dead for a while: its BESS must fall back and the periods must go on
        params = {"bess_node": 21, "config_file": system, **keys}
        fresh = subprocess.Popen(node_command(ZONE_MODULE, "bess_ctrl_21", "", params,
                                              "controller.yaml"),
                                 env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        # the dead process's service may still be in the graph (until its DDS lease runs out): a request sent
        # before the new server is matched reaches nobody, so wait until the new process answers, unconfigured
        # (5 s of spinning instead lost the transition once under a full make test's load)
        assert wait_state(probe, "/bess_ctrl_21", State.PRIMARY_STATE_UNCONFIGURED, 60.0), \
            "the restarted controller never answered get_state"
        ok = probe.change_state("/bess_ctrl_21", CONFIGURE, timeout_s=60.0)
        if not ok or not probe.change_state("/bess_ctrl_21", ACTIVATE, timeout_s=60.0):
            fresh.send_signal(signal.SIGINT)
            raise AssertionError(f"the restarted controller could not join: {fresh.communicate(timeout=30)[1][-3000:]}")
        _out, err = proc.communicate(timeout=240)
    finally:
        probe.close()
        stop_bringup(proc)
        if fresh is not None:
            fresh.send_signal(signal.SIGINT)
            fresh.wait(timeout=30)
    assert "bess_ctrl_21 exited with code -9" in err, err[-3000:]
    summaries = sorted((PeriodSummary.from_msg(m, "bag") for m in read_bag(bag)["/grid/period_summary"]),
                       key=lambda s: s.period)
    assert [s.period for s in summaries] == list(range(periods)), "periods missing: the feeder stalled"
    z = cfg.bess.nodes.index(21)
    modes = [int(s.bess_mode[z]) for s in summaries]
    assert FALLBACK in modes, "the dead controller's BESS never went to local fallback"
    last_fallback = max(t for t, m in enumerate(modes) if m == FALLBACK)
    assert modes[-1] == OPTIMISED and last_fallback < periods - 1, modes  # it rejoined
    assert all(m == OPTIMISED for m in modes[last_fallback + 1:])
    for s in summaries:  # nothing beyond the ratings was ever applied
        assert np.all(np.abs(s.p_applied_pu) <= cfg.bess.p_max_pu + 1e-9)
        assert np.all(np.hypot(s.p_applied_pu, s.q_applied_pu) <= cfg.bess.s_max_pu + 1e-9)


def test_bad_numeric_parameters_fail_configure_with_the_name_and_unique_default_names(cfg):
    env = ros_env()
    cmd_neg = [*node_command(ZONE_MODULE, "bess_ctrl_neg", "", {"bess_node": 9, "neighbour_timeout_s": -1},
                             "controller.yaml")]
    neg = subprocess.Popen(cmd_neg, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    plain = subprocess.Popen([sys.executable, "-m", "bess_dist_ctrl", "--ros-args", "-p", "bess_node:=16"], env=env,
                             cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    probe = Probe(env)
    try:
        assert not probe.change_state("/bess_ctrl_neg", CONFIGURE)  # an int where seconds are due: no crash
        end = time.monotonic() + 20
        names: list[str] = []
        while time.monotonic() < end and "bess_ctrl_16" not in names:
            names = probe.node.get_node_names()
            probe.spin()
        assert "bess_ctrl_16" in names, names
    finally:
        probe.close()
        for p in (neg, plain):
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
    err = neg.stderr.read()
    assert "neighbour_timeout_s" in err and "-1" in err, err[-2000:]
    assert neg.returncode == 0  # configure failed cleanly; the process did not crash


def test_a_recorder_killed_with_sigkill_leaves_a_bag_the_recover_command_makes_readable(cfg, tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    env = ros_env()
    bag = tmp_path / "killed"
    proc = start_bringup(bag, "distributed", case="day", env=env)
    probe = Probe(env)
    try:
        assert wait_active(probe, "/grid_sim"), bringup_failed(proc, "the plant never became active")
        time.sleep(6.0)  # well past two flush intervals (recorder.yaml: flush_interval_s 2.0)
        killed_at_ns = time.time_ns()
        os.kill(_pid_of("recorder", env["ROS_DOMAIN_ID"]), signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        probe.close()
        stop_bringup(proc)
    assert proc.returncode != 0 and "recorder exited early" in err, err[-2000:]
    assert not (bag / "metadata.yaml").exists() and list(bag.glob("*.mcap"))
    with pytest.raises(Exception):  # noqa: B017 - whatever rosbags raises: it cannot open the bag as it is
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)):
            pass
    out = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.recover", str(bag)], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    recovered = bag.with_name(bag.name + "_recovered")
    with AnyReader([recovered], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        stamps = [t for _, t, _ in reader.messages()]
        topics_in = {c.topic for c in reader.connections}
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert "/grid/period_summary" in topics_in and len(stamps) > 1000
    lost_s = (killed_at_ns - max(stamps)) * 1e-9
    assert lost_s < 2.0 + 1.0, f"{lost_s:.1f} s of the run before the kill were lost"  # the flush bound
    assert qos["/grid/period_summary"] and qos["/grid/period_summary"][0].depth == 1000  # the offered QoS kept


def test_forged_unsigned_replayed_and_impersonating_packets_over_dds_are_rejected_and_change_nothing(cfg, tmp_path):
    from std_msgs.msg import Float64MultiArray

    from bess_dist_ctrl.control.inprocess import run_day
    from bess_dist_ctrl.ros.keys import create
    from bess_msgs_py import topics
    from bess_msgs_py.auth import Authenticator
    from bess_msgs_py.messages import Multipliers, Setpoint
    from grid_sim_node.ros.common import ROUND_QOS

    env = ros_env()
    keys = keystore(tmp_path / "keys")
    earlier, stranger = tmp_path / "earlier", tmp_path / "stranger"
    create(earlier, cfg)
    create(stranger, cfg, run_id=keys["run_id"])
    periods = 60
    bag = tmp_path / "forged"
    proc = start_bringup(bag, "distributed", case="day", env=env,
                         extra=["--periods", str(periods), "--keystore", keys["keystore"]])
    probe = Probe(env)
    pubs = {t: probe.node.create_publisher(Float64MultiArray, "/" + t, ROUND_QOS)
            for t in (topics.setpoint(25), topics.setpoint(27), topics.setpoint(33), topics.setpoint(21),
                      topics.multipliers(21))}

    def signed(directory, node, topic, message, receiver):
        return Authenticator.load(directory, node).sign(topic, *message.dims_and_data(), [receiver])

    try:
        assert wait_active(probe, "/grid_sim"), bringup_failed(proc, "the plant never became active")
        end = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < end:
            sp = Setpoint(0, 1, 0.0, 0.2, 0.05, 0.0, 0.0)
            pubs[topics.setpoint(25)].publish(sp.to_cdr())  # unsigned
            pubs[topics.setpoint(27)].publish(signed(stranger, "bess_ctrl_27", topics.setpoint(27), sp, "grid_sim"))
            pubs[topics.setpoint(33)].publish(signed(earlier, "bess_ctrl_33", topics.setpoint(33), sp, "grid_sim"))
            pubs[topics.setpoint(21)].publish(  # bess_ctrl_16 posing as 21, with its own genuine key
                signed(keys["keystore"], "bess_ctrl_16", topics.setpoint(21), sp, "grid_sim"))
            pubs[topics.multipliers(21)].publish(Multipliers(0, 1, 0.0, [19], np.full(1, 0.05), np.zeros(1)).to_cdr())
            probe.spin(0.1)
        _, err = proc.communicate(timeout=120)
    finally:
        probe.close()
        stop_bringup(proc)
    assert proc.returncode == 0, err[-3000:]
    for topic, reason in ((topics.setpoint(25), "no tag"), (topics.setpoint(27), "does not verify"),
                          (topics.setpoint(33), "from run"), (topics.setpoint(21), "does not verify"),
                          (topics.multipliers(21), "no tag")):
        assert f"rejected: {topic}: " in err and reason in err.split(f"rejected: {topic}: ", 1)[1].splitlines()[0], (
            topic, err[-3000:])
    summaries = sorted((PeriodSummary.from_msg(m, "bag") for m in read_bag(bag)["/grid/period_summary"]),
                       key=lambda s: s.period)
    ref = run_day(cfg, "distributed", periods=periods)
    np.testing.assert_array_equal([s.iterations for s in summaries], ref.iterations)
    np.testing.assert_allclose(np.array([s.p_applied_pu for s in summaries]), ref.p_pu, rtol=0, atol=1e-12)


def test_a_starved_machine_is_slow_but_no_deadline_fires_and_the_run_is_exact(cfg, tmp_path):
    """A busy process on every core (at the same priority) while 30 periods of the day run: the round
    deadlines must not mistake slowness for death (no BESS in fallback), and the result stays exact."""
    from bess_dist_ctrl.control.inprocess import run_day
    from bess_msgs_py.protocol import OPTIMISED as OPT

    busy = [subprocess.Popen([sys.executable, "-c", "import time\nend = time.monotonic() + 240\n"
                              "while time.monotonic() < end: pass"]) for _ in range(os.cpu_count() or 2)]
    try:
        env = ros_env()
        bag = tmp_path / "starved"
        proc = start_bringup(bag, "distributed", case="day", env=env, extra=["--periods", "30"])
        _, err = proc.communicate(timeout=240)
    finally:
        for b in busy:
            b.kill()
            b.wait()
    assert proc.returncode == 0, err[-3000:]
    summaries = sorted((PeriodSummary.from_msg(m, "bag") for m in read_bag(bag)["/grid/period_summary"]),
                       key=lambda s: s.period)
    assert len(summaries) == 30
    assert all(int(m) == OPT for s in summaries for m in s.bess_mode), "a deadline fired on a merely slow machine"
    ref = run_day(cfg, "distributed", periods=30)
    np.testing.assert_allclose(np.array([s.p_applied_pu for s in summaries]), ref.p_pu, rtol=0, atol=1e-12)
