"""Small helpers shared by the ROS nodes: parameter loading, diagnostics, process entry."""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections.abc import Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

try:  # rclpy >= 7.1 (Jazzy) ships the events executor; it wakes per event instead of rebuilding a wait set
    from rclpy.experimental import EventsExecutor as _FastExecutor
except ImportError:  # pragma: no cover - older system rclpy
    _FastExecutor = SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from bess_msgs_py import topics
from grid_sim_node.config import DEFAULT_SYSTEM_FILE, ConfigError, SystemConfig, load_system

CASES = ("static", "day")


def declare_common(node: Node) -> None:
    """Declare the parameters every node of this project has."""
    node.declare_parameter("config_file", str(DEFAULT_SYSTEM_FILE))
    node.declare_parameter("diagnostics_period_s", 1.0)  # wall seconds between OK reports (0 = every one)
    node.declare_parameter("expected_recorders", 1)  # recorders every round topic must reach
    node.declare_parameter("match_timeout_s", 20.0)  # how long activation waits for the round's subscribers


def load_config(node: Node) -> SystemConfig:
    """Load the system file named by the ``config_file`` parameter; raise ConfigError with a clear message."""
    for name in ("diagnostics_period_s", "match_timeout_s"):
        seconds = node.get_parameter(name).value
        if isinstance(seconds, bool) or not isinstance(seconds, int | float) or not 0 <= seconds < math.inf:
            raise ConfigError("parameter", name, f"expected seconds >= 0, got {seconds!r}")
    recorders = node.get_parameter("expected_recorders").value
    if isinstance(recorders, bool) or not isinstance(recorders, int) or recorders < 0:
        raise ConfigError("parameter", "expected_recorders", f"expected an integer >= 0, got {recorders!r}")
    path = node.get_parameter("config_file").get_parameter_value().string_value
    return load_system(path)


def diagnostic(node: Node, level: int, message: str, values: dict[str, object]) -> DiagnosticArray:
    """One DiagnosticArray holding one status named after the node."""
    arr = DiagnosticArray()
    arr.header.stamp = node.get_clock().now().to_msg()
    status = DiagnosticStatus(level=bytes([level]), name=node.get_fully_qualified_name(), message=message,
                              hardware_id=node.get_name())
    status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
    arr.status = [status]
    return arr


OK = 0
WARN = 1
ERROR = 2


class DiagnosticsPublisher:
    """``diagnostics`` of one node: an OK report at most every ``diagnostics_period_s`` of wall time
    (diagnostic_updater's 1 Hz convention; a sim-time minute lasts a few milliseconds here), anything
    not OK at once. Each report counts the OK reports folded into it (``ok_reports_skipped``)."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.period_s = float(node.get_parameter("diagnostics_period_s").value)  # checked by load_config
        self.pub = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.DIAGNOSTICS_QOS)
        self._last = -math.inf
        self._skipped = 0

    def publish(self, level: int, message: str, values: dict[str, object], force: bool = False) -> bool:
        """Publish now unless this is an OK report within the period of the last one; True if sent."""
        now = time.monotonic()
        if level == OK and not force and now - self._last < self.period_s:
            self._skipped += 1
            return False
        self.pub.publish(diagnostic(self.node, level, message, {**values, "ok_reports_skipped": self._skipped}))
        self._last = now
        self._skipped = 0
        return True


def unmatched(needs: dict[Publisher, int], timeout_s: float) -> list[tuple[str, int, int]]:
    """Wait until every publisher has at least its number of *matched* subscribers (DDS level, not
    just present in the graph), at most ``timeout_s``; return (topic, matched, needed) of those short."""
    end = time.monotonic() + timeout_s
    while True:
        short = [(pub.topic_name, got, n) for pub, n in needs.items() if (got := pub.get_subscription_count()) < n]
        if not short or time.monotonic() > end:
            return short
        time.sleep(0.01)


def activate_when_matched(node: LifecycleNode, peers: dict[Publisher, int]) -> TransitionCallbackReturn:
    """``on_activate`` of a node that takes part in rounds: succeed (and set ``node.active``) once every
    publisher is matched by its ``peers`` (the plant, the neighbours) plus ``expected_recorders``
    recorders, within ``match_timeout_s``; otherwise fail, naming the topic.

    The round topics are volatile, so a round message sent before a subscriber matched is lost to it.
    The peers and the recorder have created their subscriptions at configure, so only discovery can
    still be under way.
    """
    rec = int(node.get_parameter("expected_recorders").value)
    timeout_s = float(node.get_parameter("match_timeout_s").value)
    short = unmatched({pub: n + rec for pub, n in peers.items()}, timeout_s)
    if short:
        topic, got, n = short[0]
        node.get_logger().error(f"not activating: {topic}: {got} matched subscribers after {timeout_s:g} s, "
                                f"expected {n} (plant or neighbours, plus expected_recorders)")
        return TransitionCallbackReturn.FAILURE
    node.active = True
    return TransitionCallbackReturn.SUCCESS


STOP_POLL_S = 0.1
FLUSH_TIMEOUT_S = 5.0


def flush_publishers(node: Node, timeout_s: float = FLUSH_TIMEOUT_S) -> bool:
    """Wait (at most ``timeout_s`` in all) until every reliable publisher's messages are acknowledged by
    all its subscribers, so a lagging recorder still gets the last rounds before this process exits."""
    end = time.monotonic() + timeout_s
    acked = True
    for pub in list(node.publishers):
        left = max(0.0, end - time.monotonic())
        acked &= pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))
    return acked


def run_node(factory: Callable[[], Node]) -> int:
    """Spin a node until SIGINT/SIGTERM; destroy it cleanly; return a process exit code.

    The executor spins inside rclpy (``spin_until_future_complete``), not in a Python loop of
    ``spin_once`` calls: with the events executor that halves the CPU of every message received
    (ping-pong: about 145 -> 70 us per round trip). The signal only sets a flag (no
    KeyboardInterrupt raised inside a callback); a steady-clock timer polls it every
    ``STOP_POLL_S`` and completes the future the executor waits on; then ``close()`` may still
    publish before the context shuts down.
    """
    rclpy.init(args=sys.argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    node = None
    try:
        node = factory()
        executor = _FastExecutor()
        executor.add_node(node)
        stopped = Future()

        def _poll_stop() -> None:
            if (stop.is_set() or not rclpy.ok()) and not stopped.done():
                stopped.set_result(True)

        node.create_timer(STOP_POLL_S, _poll_stop, clock=Clock(clock_type=ClockType.STEADY_TIME))
        while rclpy.ok() and not stopped.done():
            executor.spin_until_future_complete(stopped, timeout_sec=1.0)
    except ExternalShutdownException:
        pass
    except ConfigError as err:
        print(f"configuration error: {err}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            closer = getattr(node, "close", None)
            if closer is not None:
                closer()
            flush_publishers(node)
            node.destroy_node()
        if rclpy.ok():
            rclpy.try_shutdown()
    return 0
