"""Helpers for the ROS tests and bench: isolated environments, bringup runs, bag reading."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from grid_sim_node.ros.timing import GET_STATE_ANSWER_S

ROOT = Path(__file__).resolve().parents[1]


def ros_env(domain_id: int | None = None) -> dict[str, str]:
    """Environment of a test process: its own domain, discovery on this machine only."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id if domain_id is not None else random.randint(1, 101))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = str(ROOT)
    return env


def run_bringup(bag: Path, mode: str, case: str = "static", env: dict[str, str] | None = None,
                extra: list[str] | None = None, timeout_s: float = 120.0) -> dict:
    """Run bringup to completion; return its JSON summary (raise with its stderr on failure)."""
    proc = start_bringup(bag, mode, case, env, extra)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        stop_bringup(proc)
        raise
    if proc.returncode != 0:
        raise AssertionError(f"bringup exited {proc.returncode}:\n{err[-4000:]}")
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one JSON line on stdout, got {out!r}"
    return json.loads(lines[0])


def stop_bringup(proc: subprocess.Popen) -> None:
    """SIGINT a bringup that still runs (it stops its own children) and wait for it: never leave a run behind."""
    if proc.poll() is None:
        proc.send_signal(2)
        proc.communicate(timeout=60)


def bringup_failed(proc: subprocess.Popen, what: str) -> str:
    """The message of a test that gave up on a running bringup: ``what``, and bringup's exit code and the end of its
    stderr (it is stopped first, so that its log is complete)."""
    if proc.poll() is None:
        proc.send_signal(2)
    try:
        _out, err = proc.communicate(timeout=60)
    except (subprocess.TimeoutExpired, ValueError):  # still running, or its pipes already read
        err = ""
    return f"{what} (bringup exited {proc.returncode}):\n{(err or '')[-4000:]}"


def start_bringup(bag: Path, mode: str, case: str = "static", env: dict[str, str] | None = None,
                  extra: list[str] | None = None, sigint_ignored: bool = False) -> subprocess.Popen:
    """Start bringup; ``sigint_ignored``: with SIGINT ignored, as a non-interactive shell starts an ``&`` job."""
    cmd = [sys.executable, "-m", "bess_dist_ctrl.bringup", "--mode", mode, "--case", case, "--bag", str(bag),
           *(extra or [])]
    ignore = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if sigint_ignored else None
    return subprocess.Popen(cmd, env=env or ros_env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=ignore)


def child_pids(pid: int) -> list[int]:
    """The child processes of ``pid`` (Linux ``/proc``)."""
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def still_running(pids: list[int]) -> list[int]:
    """Those of ``pids`` that still exist (Linux ``/proc``)."""
    return [pid for pid in pids if Path(f"/proc/{pid}").exists()]


def read_bag(bag: Path) -> dict[str, list]:
    """topic -> list of deserialised messages, in bag order."""
    out: dict[str, list] = defaultdict(list)
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages():
            out[conn.topic].append(reader.deserialize(raw, conn.msgtype))
    return dict(out)


class Probe:
    """A test-side rclpy node in its own context on the domain of ``env`` (restores os.environ on close)."""

    def __init__(self, env: dict[str, str], name: str = "probe") -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        keys = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")
        self._old = {k: os.environ.get(k) for k in keys}
        os.environ.update({k: env[k] for k in keys})
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin(self, seconds: float = 0.05) -> None:
        self.executor.spin_once(timeout_sec=seconds)

    def change_state(self, name: str, transition: int, timeout_s: float = 30.0) -> bool:
        """Call ``<name>/change_state``; return the service's success flag."""
        import time

        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        client = self.node.create_client(ChangeState, f"{name}/change_state")
        assert client.wait_for_service(timeout_sec=timeout_s), f"{name} never offered change_state"
        fut = client.call_async(ChangeState.Request(transition=Transition(id=transition)))
        end = time.monotonic() + timeout_s
        while not fut.done() and time.monotonic() < end:
            self.spin()
        assert fut.done(), f"{name}: no answer to transition {transition}"
        self.node.destroy_client(client)
        return bool(fut.result().success)

    def set_parameters(self, name: str, values: dict[str, float], timeout_s: float = 30.0) -> tuple[bool, str]:
        """Call ``<name>/set_parameters_atomically`` (the standard parameter service) with double values;
        return (successful, reason)."""
        import time

        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParametersAtomically

        client = self.node.create_client(SetParametersAtomically, f"{name}/set_parameters_atomically")
        assert client.wait_for_service(timeout_sec=timeout_s), f"{name} never offered set_parameters_atomically"
        params = [Parameter(name=k, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(v)))
                  for k, v in values.items()]
        fut = client.call_async(SetParametersAtomically.Request(parameters=params))
        end = time.monotonic() + timeout_s
        while not fut.done() and time.monotonic() < end:
            self.spin()
        assert fut.done(), f"{name}: no answer to set_parameters"
        self.node.destroy_client(client)
        return bool(fut.result().result.successful), str(fut.result().result.reason)

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
        for k, v in self._old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def wait_active(probe: Probe, name: str, timeout_s: float = 60.0) -> bool:
    """Poll ``<name>/get_state`` until the managed node is active."""
    from lifecycle_msgs.msg import State

    return wait_state(probe, name, State.PRIMARY_STATE_ACTIVE, timeout_s)


def wait_state(probe: Probe, name: str, state: int, timeout_s: float = 60.0) -> bool:
    """Poll ``<name>/get_state`` until the managed node answers that it is in primary state ``state`` (a node
    started again after a SIGKILL: only the new process can answer, the dead one's service lingering in the graph
    until its DDS lease runs out)."""
    import time

    from lifecycle_msgs.srv import GetState

    client = probe.node.create_client(GetState, f"{name}/get_state")
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if client.service_is_ready():
            fut = client.call_async(GetState.Request())
            # an answer not in by then is taken as lost (the service logs "failed to send response (timeout)" on a
            # loaded host) and asked again; get_state changes nothing, so asking twice is safe
            answer_by = min(end, time.monotonic() + GET_STATE_ANSWER_S)
            while not fut.done() and time.monotonic() < answer_by:
                probe.spin()
            if not fut.done():
                client.remove_pending_request(fut)
            elif fut.result().current_state.id == state:
                probe.node.destroy_client(client)
                return True
        probe.spin(0.02)
    return False


def keystore(directory: Path) -> dict[str, object]:
    """A fresh keystore for the feeder of config/system.yaml; the parameters that point a node at it."""
    from bess_dist_ctrl.ros.keys import create
    from grid_sim_node.config import load_system

    run_id = create(directory, load_system())
    return {"keystore": str(directory), "run_id": run_id}
