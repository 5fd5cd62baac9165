"""Republish a recorded run onto a live ROS graph, as ``ros2 bag play`` would.

    python -m bess_dist_ctrl.replay BAG [--rate R] [--topics T ...] [--loop] [--delay S]
                                        [--wait-for-subscribers S] [--deserialize]

Messages go out in recorded order with the recorded spacing divided by ``--rate``, each topic
with its recorded QoS (``offered_qos_profiles`` of the bag metadata; reliable, keep-last 100 when
the bag has none). ``/clock`` is republished as recorded; a bag without one gets a
``rosgraph_msgs/Clock`` carrying each message's recorded time, so ``use_sim_time`` nodes follow.
By default the recorded CDR bytes are published unchanged; ``--deserialize`` publishes
``rclpy.serialization.deserialize_message`` objects instead.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rosbags.interfaces import Qos

from bess_dist_ctrl.analysis.bags import Recording, load_recording
from bess_msgs_py.errors import BagError

ACK_EVERY = 100  # a reliable topic waits for its subscribers' acknowledgements after this many messages
ACK_TIMEOUT_S = 5.0  # how long such a wait may take before the topic is reported as not acknowledged, s
CLOCK_TOPIC = "/clock"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
FALLBACK_DEPTH = 100


def _value(policy: Any) -> int:
    return int(getattr(policy, "value", policy))


def to_rclpy_qos(qos: Qos | None) -> Any:
    """The rclpy QoSProfile of a recorded profile; reliable keep-last 100 if absent or not representable."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    fallback = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=FALLBACK_DEPTH,
                          reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    if qos is None:
        return fallback
    try:
        reliability = ReliabilityPolicy(_value(qos.reliability))
        durability = DurabilityPolicy(_value(qos.durability))
        history = HistoryPolicy(_value(qos.history))
    except ValueError:
        return fallback
    if reliability == ReliabilityPolicy.UNKNOWN or durability == DurabilityPolicy.UNKNOWN:
        return fallback
    if history in (HistoryPolicy.UNKNOWN, HistoryPolicy.SYSTEM_DEFAULT):
        history = HistoryPolicy.KEEP_LAST
    depth = int(qos.depth) if int(qos.depth) > 0 else FALLBACK_DEPTH
    return QoSProfile(history=history, depth=depth, reliability=reliability, durability=durability)


def _flow_controlled(qos: Any) -> Any:
    """The publisher side of a recorded profile: reliable topics keep every sample until it is acknowledged
    (KEEP_ALL), so a burst at a high ``--rate`` waits for slow subscribers instead of overwriting samples."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    if qos.reliability != ReliabilityPolicy.RELIABLE:
        return qos
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=qos.depth, reliability=qos.reliability,
                      durability=qos.durability)


def message_class(msgtype: str) -> type:
    """The rclpy message class of ``pkg/msg/Name`` (imported from ``pkg.msg``)."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def play(recording: Recording, rate: float = 1.0, loop: bool = False, delay_s: float = 0.0,
         deserialize: bool = False, wait_subscribers_s: float = 0.0) -> int:
    """Publish the recording (forever with ``loop``); return the number of messages published."""
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import ReliabilityPolicy
    from rclpy.serialization import deserialize_message

    from grid_sim_node.ros.common import unmatched

    rclpy.init()
    node = rclpy.create_node("bag_replay")
    classes = {topic: message_class(t) for topic, t in recording.types.items()}
    qos = {topic: to_rclpy_qos(recording.qos[topic]) for topic in recording.types}
    pubs = {topic: node.create_publisher(classes[topic], topic, _flow_controlled(q)) for topic, q in qos.items()}
    reliable = {topic for topic, q in qos.items() if q.reliability == ReliabilityPolicy.RELIABLE}
    sent: dict[str, int] = dict.fromkeys(pubs, 0)
    unacked: set[str] = set()
    clock_cls = message_class(CLOCK_TYPE)
    synth_clock = CLOCK_TYPE not in recording.types.values()  # a (remapped) clock is replayed as recorded
    clock_pub = node.create_publisher(clock_cls, CLOCK_TOPIC, to_rclpy_qos(None)) if synth_clock else None
    count = 0
    try:
        if wait_subscribers_s > 0:
            for topic, _, _ in unmatched(dict.fromkeys(pubs.values(), 1), wait_subscribers_s):
                print(f"warning: no subscriber on {topic} after {wait_subscribers_s} s; playing anyway",
                      file=sys.stderr)
        time.sleep(max(delay_s, 0.0))
        while True:
            t0 = recording.messages[0].t_ns
            w0 = time.monotonic()
            for msg in recording.messages:
                wait = w0 + (msg.t_ns - t0) * 1e-9 / rate - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                if clock_pub is not None:
                    clock = clock_cls()
                    clock.clock.sec, clock.clock.nanosec = divmod(msg.t_ns, 1_000_000_000)
                    clock_pub.publish(clock)
                payload = deserialize_message(msg.raw, classes[msg.topic]) if deserialize else msg.raw
                pubs[msg.topic].publish(payload)
                count += 1
                sent[msg.topic] += 1
                if msg.topic in reliable and sent[msg.topic] % ACK_EVERY == 0:  # flow control on acknowledgements
                    if not pubs[msg.topic].wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S)):
                        unacked.add(msg.topic)
            if not loop:
                break
        for topic in reliable:  # every reliable message acknowledged by every subscriber, or said
            if not pubs[topic].wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S)):
                unacked.add(topic)
        for topic in sorted(unacked):
            print(f"warning: {topic}: some messages were not acknowledged by every subscriber within "
                  f"{ACK_TIMEOUT_S:g} s (a subscriber too slow or gone)", file=sys.stderr)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return count


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bess_dist_ctrl.replay", description=__doc__.splitlines()[0])
    parser.add_argument("bag", type=Path, help="rosbag2 bag directory (sqlite3 or mcap)")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    parser.add_argument("--topics", nargs="+", default=[], help="only these topics (matched by suffix)")
    parser.add_argument("--loop", action="store_true", help="replay until interrupted")
    parser.add_argument("--delay", type=float, default=0.0, help="seconds to wait after creating publishers")
    parser.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="S",
                        help="before playing, wait up to S seconds for a subscriber on every topic")
    parser.add_argument("--deserialize", action="store_true", help="publish deserialized messages, not raw CDR")
    args = parser.parse_args(argv)
    if not args.rate > 0:
        print("error: --rate must be positive", file=sys.stderr)
        return 2
    try:
        recording = load_recording(args.bag, args.topics)
    except BagError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        count = play(recording, args.rate, args.loop, args.delay, args.deserialize, args.wait_for_subscribers)
    except (ImportError, AttributeError) as err:
        print(f"error: cannot publish {args.bag}: message type not available ({err})", file=sys.stderr)
        return 2
    print(f"replayed {count} messages from {args.bag}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
