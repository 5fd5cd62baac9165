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
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

from bess_dist_ctrl.analysis.bags import TYPESTORE, flush, open_writer
from bess_msgs_py import topics
from bess_msgs_py.errors import ConfigError
from grid_sim_node.ros import timing
from grid_sim_node.ros.common import (
    CLOCK_QOS,
    RECORD_QOS,
    declare_common,
    declare_number,
    load_config,
    offered_qos,
    run_node,
    seconds_parameter,
)


def bag_qos(profile: QoSProfile) -> Qos:
    """The rosbag2 metadata form of a QoS profile (the enums share rmw's numbers)."""
    def duration(d: object) -> QosTime:
        ns = int(getattr(d, "nanoseconds", 0))
        if ns <= 0 or ns >= INFINITE_NS:
            return QosTime(sec=0x7FFFFFFF, nsec=0xFFFFFFFF) if ns >= INFINITE_NS else QosTime(sec=0, nsec=0)
        return QosTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    return Qos(history=QosHistory(int(profile.history)), depth=int(profile.depth),
               reliability=QosReliability(int(profile.reliability)), durability=QosDurability(int(profile.durability)),
               deadline=duration(profile.deadline), lifespan=duration(profile.lifespan),
               liveliness=QosLiveliness(int(profile.liveliness)),
               liveliness_lease_duration=duration(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


INFINITE_NS = 2**63 - 1


def _msg_class(msgtype: str) -> type:
    pkg, sub, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{sub}"), name)


class RecorderNode(Node):
    """Plain (unmanaged) node that writes what it hears to a bag; closes the bag on shutdown."""

    def __init__(self) -> None:
        super().__init__("recorder")
        declare_common(self)
        self.declare_parameter("bag", "")
        declare_number(self, "flush_interval_s", timing.BAG_FLUSH_S,
                       "wall s between pushes of the open chunk to disk: at most this is lost to a SIGKILL")
        bag = self.get_parameter("bag").value
        if not bag:
            raise ConfigError("parameter", "bag", "expected the output bag directory, got nothing")
        cfg = load_config(self)
        flush_s = seconds_parameter(self, "flush_interval_s", positive=True)
        self.typestore = TYPESTORE
        self.writer = open_writer(Path(bag))
        self.connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self.ns = self.get_namespace().rstrip("/")
        self._closed = False
        self._subs = []
        for rel, msgtype in topics.feeder_topics(cfg.bess.nodes).items():
            self._add(self.resolve_topic_name(rel), msgtype, RECORD_QOS, offered_qos(rel))
        self._add(self.resolve_topic_name(topics.CLOCK), topics.CLOCK_TYPE, RECORD_QOS, CLOCK_QOS)
        self.create_timer(timing.DISCOVERY_SCAN_S, self._discover, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.create_timer(flush_s, lambda: self._closed or flush(self.writer),
                          clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _add(self, topic: str, msgtype: str, qos: QoSProfile, offered: QoSProfile) -> None:
        """Record ``topic``; ``offered`` is the QoS its publishers offer, kept in the bag for replay."""
        if topic in self.connections or msgtype not in self.typestore.fielddefs:
            return
        self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.typestore,
                                                             offered_qos_profiles=[bag_qos(offered)])
        self.counts[topic] = 0
        self._subs.append(self.create_subscription(_msg_class(msgtype), topic,
                                                   lambda data, t=topic: self._write(t, data), qos, raw=True))

    def _discover(self) -> None:
        clock = self.resolve_topic_name(topics.CLOCK)
        for name, types in self.get_topic_names_and_types():
            mine = name == clock or (self.ns and name.startswith(self.ns + "/")) or not self.ns
            if mine and name not in self.connections and name != "/rosout" and len(types) == 1:
                infos = self.get_publishers_info_by_topic(name)
                offered = infos[0].qos_profile if infos else RECORD_QOS
                try:
                    self._add(name, types[0], RECORD_QOS, offered)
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
