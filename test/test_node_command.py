"""The command line bringup starts a node with: every parameter reaches the node with the type it was given.

A per-run keystore's run id is 16 hex digits; about one run in 1,850 they are all decimal digits (and about as
often again decimal digits around one ``e``, which reads as a float), and the node's parameter parser (YAML, typed
by the look of a plain scalar) read such an id as a number, which the string parameter ``run_id`` refused: the
node died at start-up (seen once in a full test run)."""

from __future__ import annotations

import json
import random
import subprocess
import sys

import pytest
from ros_helpers import ROOT, ros_env

from bess_dist_ctrl.ros.bringup import ZONE_MODULE, node_command, param_text

NUMERIC_LOOKING = ["2211347808081183", "1234e5678", "0042", "7"]


def test_a_string_that_reads_as_a_number_is_quoted_and_nothing_else_is():
    cmd = node_command(ZONE_MODULE, "bess_ctrl_9", "", {"run_id": "2211347808081183", "authentication": "false",
                                                       "bess_node": 9, "keystore": "/tmp/keys", "rate": 0.5}, "")
    pairs = [cmd[i + 1] for i, a in enumerate(cmd) if a == "-p"]
    assert pairs == ["run_id:='2211347808081183'", "authentication:=false", "bess_node:=9", "keystore:=/tmp/keys",
                     "rate:=0.5"]
    assert param_text("it's 1") == "it's 1" and param_text("1'") == "1'"  # not numbers: as they are
    assert param_text("1e3") == "'1e3'"


@pytest.fixture
def ros_context(monkeypatch):
    """A fresh rclpy context per call of the returned function, on this test's own domain."""
    rclpy = pytest.importorskip("rclpy")
    monkeypatch.setenv("ROS_DOMAIN_ID", str(random.randint(1, 101)))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    contexts = []

    def node_with(args: list[str]):
        ctx = rclpy.Context()
        rclpy.init(context=ctx, args=["--ros-args", *args])
        contexts.append(ctx)
        return rclpy.create_node("param_probe", context=ctx)

    yield node_with
    for ctx in contexts:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.parametrize("run_id", NUMERIC_LOOKING)
def test_the_node_gets_the_run_id_as_the_string_it_is(ros_context, run_id):
    node = ros_context(["-p", f"run_id:={param_text(run_id)}"])
    try:
        assert node.declare_parameter("run_id", "").value == run_id
    finally:
        node.destroy_node()


def test_unquoted_the_parser_types_it_as_a_number(ros_context):
    """What the quoting prevents: the plain digits reach the node as an integer, and its string parameter refuses."""
    from rclpy.exceptions import InvalidParameterTypeException

    node = ros_context(["-p", "run_id:=2211347808081183"])
    try:
        with pytest.raises(InvalidParameterTypeException):
            node.declare_parameter("run_id", "")
    finally:
        node.destroy_node()


def test_bringup_runs_with_a_run_id_of_decimal_digits(tmp_path):
    """The case of the failure end to end: bringup's per-run keystore gets an all-digit run id, every node
    starts with it, and the static case runs authenticated to its end."""
    forced = ("import os, runpy, sys; real = os.urandom; "
              "os.urandom = lambda n: bytes.fromhex('2211347808081183') if n == 8 else real(n); "
              "sys.argv = ['bringup', *sys.argv[1:]]; runpy.run_module('bess_dist_ctrl.bringup', run_name='__main__')")
    proc = subprocess.run([sys.executable, "-c", forced, "--mode", "distributed", "--case", "static",
                           "--bag", str(tmp_path / "bag")], env=ros_env(), cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-4000:]
    summary = json.loads(next(ln for ln in proc.stdout.splitlines() if ln.strip()))
    assert summary["authentication"] and summary["periods"] == 1 and summary["iterations_total"] == 84
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]


def test_waiting_for_a_restarted_node_gives_up_by_name(tmp_path, monkeypatch):
    """``Bringup.wait_fresh`` (before a restarted node is configured) ends in a LaunchError naming the node when
    no new process answers, within its bound."""
    rclpy = pytest.importorskip("rclpy")
    import time

    from bess_dist_ctrl.ros.bringup import Bringup, parse_args
    from bess_msgs_py.errors import LaunchError

    monkeypatch.setenv("ROS_DOMAIN_ID", str(random.randint(1, 101)))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rclpy.init()
    try:
        node = rclpy.create_node("wait_fresh_probe")
        b = Bringup(parse_args(["--mode", "distributed", "--case", "static", "--bag", str(tmp_path / "bag"),
                                "--no-authentication"]))
        start = time.monotonic()
        with pytest.raises(LaunchError, match="bess_ctrl_99, started again"):
            b.wait_fresh(node, "bess_ctrl_99", 1.0)
        assert 1.0 <= time.monotonic() - start < 5.0
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
