"""bess_dist_ctrl.replay: a recorded run republished onto a live (local-only) ROS graph."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from bagfixtures import write_static_bag

from bess_dist_ctrl.ros.replay import load_recording, message_class, to_rclpy_qos

rclpy = pytest.importorskip("rclpy")

ROOT = Path(__file__).resolve().parents[1]
DOMAIN_ID = 100 + os.getpid() % 100  # test-unique; discovery is also confined to this machine
TOPICS = ("grid/period_summary", "grid/bus_voltage", "bess/node_9/setpoint", "/clock")
RATE = 0.25


@pytest.fixture(scope="module", autouse=True)
def local_ros_env():
    saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    yield
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


@pytest.fixture(scope="module")
def bag(tmp_path_factory, cfg) -> Path:
    path = tmp_path_factory.mktemp("replay") / "static_distributed"
    write_static_bag(path, cfg, "distributed")
    return path


def start_replay(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "bess_dist_ctrl.replay", *args], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("how", ["raw", "deserialize"])
def test_replayed_messages_arrive_complete_in_order_and_identical(bag, how):
    recording = load_recording(bag, TOPICS)
    expected: dict[str, list[bytes]] = {}
    for msg in recording.messages:
        expected.setdefault(msg.topic, []).append(msg.raw)
    assert set(expected) == {"/grid/period_summary", "/grid/bus_voltage", "/bess/node_9/setpoint", "/clock"}
    rclpy.init()
    node = rclpy.create_node("replay_test_listener")
    received: dict[str, list[tuple[float, bytes]]] = {t: [] for t in expected}
    try:
        for topic in expected:
            node.create_subscription(message_class(recording.types[topic]), topic,
                                     lambda raw, t=topic: received[t].append((time.monotonic(), raw)),
                                     to_rclpy_qos(recording.qos[topic]), raw=True)
        proc = start_replay(str(bag), "--rate", str(RATE), "--wait-for-subscribers", "15", "--delay", "0.5",
                            "--topics", *TOPICS,
                            *(["--deserialize"] if how == "deserialize" else []))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(len(received[t]) < len(expected[t]) for t in expected):
            rclpy.spin_once(node, timeout_sec=0.05)
        out, err = proc.communicate(timeout=30)
    finally:
        node.destroy_node()
        rclpy.shutdown()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    counts = {t: (len(received[t]), len(expected[t])) for t in expected}
    for topic, raws in expected.items():
        assert [raw for _, raw in received[topic]] == raws, f"{topic}: (received, recorded) = {counts}"
    span_bag = (recording.messages[-1].t_ns - recording.messages[0].t_ns) * 1e-9
    arrivals = sorted(t for r in received.values() for t, _ in r)
    assert arrivals[-1] - arrivals[0] >= 0.7 * span_bag / RATE
    assert f"replayed {len(recording.messages)} messages" in out


def test_recorded_qos_is_used(bag):
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    recording = load_recording(bag, ("grid/period_summary", "grid/bus_voltage"))
    summary = to_rclpy_qos(recording.qos["/grid/period_summary"])
    voltage = to_rclpy_qos(recording.qos["/grid/bus_voltage"])
    assert summary.durability == DurabilityPolicy.TRANSIENT_LOCAL  # as the fixture recorded it
    assert voltage.durability == DurabilityPolicy.VOLATILE
    assert summary.reliability == ReliabilityPolicy.RELIABLE and summary.depth == 100
    assert to_rclpy_qos(None).reliability == ReliabilityPolicy.RELIABLE


def test_corrupt_bag_is_a_one_line_error(tmp_path):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9, storage_identifier: mcap\n")
    proc = start_replay(str(broken))
    _, err = proc.communicate(timeout=30)
    assert proc.returncode != 0
    assert "Traceback" not in err and err.strip().startswith("error:") and len(err.strip().splitlines()) == 1


def test_loop_repeats_until_interrupted(bag):
    recording = load_recording(bag, ("grid/period_summary", "grid/state"))  # 0.24 s apart in the bag
    (summary,) = [m.raw for m in recording.messages if m.topic == "/grid/period_summary"]
    rclpy.init()
    node = rclpy.create_node("replay_loop_listener")
    received: list[bytes] = []
    try:
        for topic, keep in (("/grid/period_summary", received.append), ("/grid/state", lambda raw: None)):
            node.create_subscription(message_class(recording.types[topic]), topic, keep,
                                     to_rclpy_qos(recording.qos[topic]), raw=True)
        proc = start_replay(str(bag), "--loop", "--rate", "4", "--wait-for-subscribers", "15",
                            "--topics", "grid/period_summary", "grid/state")
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(received) < 3:
            rclpy.spin_once(node, timeout_sec=0.05)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        node.destroy_node()
        rclpy.shutdown()
    assert len(received) >= 3 and all(raw == summary for raw in received)
    assert proc.returncode == 0 and "Traceback" not in err


def test_a_burst_at_a_high_rate_reaches_a_reliable_subscriber_whole(tmp_path, cfg):
    """400 BatteryState messages of one BESS, replayed as fast as the bag allows, into a reliable
    subscription of depth 1000: nothing is lost (the publisher keeps every sample until acknowledged)."""
    from bagfixtures import write_day_bag
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    bag = tmp_path / "day_centralized"
    n = 400
    write_day_bag(bag, cfg, "centralized", n)
    topic = "/bess/node_9/battery_state"
    recording = load_recording(bag, (topic,))
    assert len(recording.messages) == n
    rclpy.init()
    node = rclpy.create_node("replay_burst_listener")
    got: list[bytes] = []
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    try:
        node.create_subscription(message_class(recording.types[topic]), topic, got.append, qos, raw=True)
        proc = start_replay(str(bag), "--rate", "1000", "--wait-for-subscribers", "15", "--topics", topic)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (len(got) < n or proc.poll() is None):
            rclpy.spin_once(node, timeout_sec=0.01)
        _, err = proc.communicate(timeout=30)
    finally:
        node.destroy_node()
        rclpy.shutdown()
    assert proc.returncode == 0, err
    assert len(got) == n, f"{len(got)} of {n} arrived; replay said: {err[-1000:]}"
    from rclpy.serialization import deserialize_message

    cls = message_class(recording.types[topic])
    assert [deserialize_message(raw, cls).percentage for raw in got] == [
        deserialize_message(m.raw, cls).percentage for m in recording.messages]  # all of them, in order
