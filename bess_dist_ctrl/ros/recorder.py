"""Record every topic of a run (incl. the clock and diagnostics) to a rosbag2 bag directory.

Storage: MCAP (Jazzy's ``ros2 bag`` default), written with ``rosbags.rosbag2.Writer`` (bag format
version 9, ``metadata.yaml`` included). Messages are taken as raw CDR bytes from rclpy subscriptions
(``raw=True``) and written unchanged, stamped with the receive time (as ``ros2 bag record`` does).

Topics: the project's topics of the feeder (from the configuration) are subscribed at start-up;
every 0.5 s the graph is scanned and any further topic in the feeder's namespace (or the remapped
clock) is added. The plant starts period 0 only once the recorder is matched on every round topic.

Run: ``python -m bess_dist_ctrl.recorder --ros-args -p bag:=bags/NAME [-r __ns:=/feeder_a]``.
"""

from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile

from bess_dist_ctrl.analysis.bags import TYPESTORE, open_writer
from bess_msgs_py import topics
from bess_msgs_py.errors import ConfigError
from grid_sim_node.ros import timing
from grid_sim_node.ros.common import RECORD_QOS, declare_common, load_config, run_node


def _msg_class(msgtype: str) -> type:
    pkg, sub, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{sub}"), name)


class RecorderNode(Node):
    """Plain (unmanaged) node that writes what it hears to a bag; closes the bag on shutdown."""

    def __init__(self) -> None:
        super().__init__("recorder")
        declare_common(self)
        self.declare_parameter("bag", "")
        bag = self.get_parameter("bag").value
        if not bag:
            raise ConfigError("parameter", "bag", "expected the output bag directory, got nothing")
        cfg = load_config(self)
        self.typestore = TYPESTORE
        self.writer = open_writer(Path(bag))
        self.connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self.ns = self.get_namespace().rstrip("/")
        self._closed = False
        self._subs = []
        for rel, msgtype in topics.feeder_topics(cfg.bess.nodes).items():
            self._add(self.resolve_topic_name(rel), msgtype, RECORD_QOS)
        self._add(self.resolve_topic_name(topics.CLOCK), topics.CLOCK_TYPE, RECORD_QOS)
        self.create_timer(timing.DISCOVERY_SCAN_S, self._discover, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _add(self, topic: str, msgtype: str, qos: QoSProfile) -> None:
        if topic in self.connections or msgtype not in self.typestore.fielddefs:
            return
        self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.typestore)
        self.counts[topic] = 0
        self._subs.append(self.create_subscription(_msg_class(msgtype), topic,
                                                   lambda data, t=topic: self._write(t, data), qos, raw=True))

    def _discover(self) -> None:
        clock = self.resolve_topic_name(topics.CLOCK)
        for name, types in self.get_topic_names_and_types():
            mine = name == clock or (self.ns and name.startswith(self.ns + "/")) or not self.ns
            if mine and name not in self.connections and name != "/rosout" and len(types) == 1:
                try:
                    self._add(name, types[0], RECORD_QOS)
                except (ImportError, AttributeError):
                    continue

    def _write(self, topic: str, data: bytes) -> None:
        if self._closed:
            return
        self.writer.write(self.connections[topic], time.time_ns(), data)
        self.counts[topic] += 1

    def close(self) -> None:
        """Close the bag (writes metadata.yaml)."""
        if not self._closed:
            self._closed = True
            self.writer.close()
            total = sum(self.counts.values())
            print(f"recorder: wrote {total} messages on {len(self.counts)} topics", file=sys.stderr)


def main() -> int:
    return run_node(RecorderNode)


if __name__ == "__main__":
    sys.exit(main())
