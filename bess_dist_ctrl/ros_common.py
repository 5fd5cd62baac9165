"""Small helpers shared by the ROS nodes: parameter loading, diagnostics, process entry."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

try:  # rclpy >= 7.1 (Jazzy) ships the events executor; it wakes per event instead of rebuilding a wait set
    from rclpy.experimental import EventsExecutor as _FastExecutor
except ImportError:  # pragma: no cover - older system rclpy
    _FastExecutor = SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from grid_sim_node.config import DEFAULT_SYSTEM_FILE, ConfigError, SystemConfig, load_system

CASES = ("static", "day")


def declare_common(node: Node) -> None:
    """Declare the parameters every node of this project has."""
    node.declare_parameter("config_file", str(DEFAULT_SYSTEM_FILE))


def load_config(node: Node) -> SystemConfig:
    """Load the system file named by the ``config_file`` parameter; raise ConfigError with a clear message."""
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


def run_node(factory: Callable[[], Node]) -> int:
    """Spin a node until SIGINT/SIGTERM; destroy it cleanly; return a process exit code.

    The signal only sets a flag (no KeyboardInterrupt raised inside a callback); the loop sees it
    within one short spin, then ``close()`` may still publish before the context shuts down.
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
        while rclpy.ok() and not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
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
            node.destroy_node()
        if rclpy.ok():
            rclpy.try_shutdown()
    return 0
