"""A fault relay: a node that stands between the senders and the receivers of the round topics and
drops, delays, duplicates, reorders or corrupts what passes, on a seeded schedule.

It is inserted by topic remapping, nothing in the nodes changes: a sender's round topic is remapped
to ``/fault_relay<resolved name>`` (``-r bess/node_9/setpoint:=/fault_relay/bess/node_9/setpoint``);
the relay subscribes there and republishes the bytes on the resolved name, where the receivers and
the recorder listen (so the bag holds what the receivers were given). The relayed round topics are
every zone measurement (plant -> zone), setpoint and multiplier packet (zone -> plant, zone -> zones).

Parameters (all checked at start; a bad value names the parameter): ``bess_nodes`` (the feeder's BESS,
from the configuration when empty), ``drop`` (probability a message is lost), ``duplicate``
(probability it is delivered twice), ``delay_s`` (extra latency, s), ``reorder_s`` (random extra
latency up to this, s: messages overtake each other), ``corrupt`` (probability one payload byte is
flipped), ``silent_multipliers`` (BESS nodes whose multiplier packets never arrive), ``seed``,
``report_file`` (where the counts of what it did are written as JSON at exit; they go to stderr
too). Not a managed node: it runs from start to stop, like a cable.
"""

from __future__ import annotations

import heapq
import itertools
import json
import math
import random
import sys
import time
from pathlib import Path

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from bess_msgs_py import topics
from bess_msgs_py.errors import ConfigError
from grid_sim_node.config import load_system
from grid_sim_node.ros.common import ROUND_QOS, run_node

POLL_S = 0.002  # how often held-back (delayed) messages are checked for release, s
PROBABILITIES = ("drop", "duplicate", "corrupt")
SECONDS = ("delay_s", "reorder_s")


class FaultRelay(Node):
    """The relay node (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__(topics.FAULT_RELAY_NODE)
        self.declare_parameter("config_file", "")
        self.declare_parameter("bess_nodes", [0])
        for name in (*PROBABILITIES, *SECONDS):
            self.declare_parameter(name, 0.0)
        self.declare_parameter("silent_multipliers", [0])
        self.declare_parameter("seed", 1)
        self.declare_parameter("report_file", "")
        self.settings = {name: self._number(name, 1.0 if name in PROBABILITIES else math.inf)
                         for name in (*PROBABILITIES, *SECONDS)}
        nodes = [int(b) for b in self.get_parameter("bess_nodes").value if int(b) > 0]
        if not nodes:
            path = self.get_parameter("config_file").value
            nodes = list((load_system(path) if path else load_system()).bess.nodes)
        silent = {int(b) for b in self.get_parameter("silent_multipliers").value if int(b) > 0}
        self.rng = random.Random(int(self.get_parameter("seed").value))
        self.counts = {"relayed": 0, "dropped": 0, "duplicated": 0, "delayed": 0, "corrupted": 0, "silenced": 0}
        self._held: list[tuple[float, int, object, bytes]] = []
        self._seq = itertools.count()
        self._subs = []
        for b in nodes:
            for rel in (topics.zone_measurement(b), topics.setpoint(b), topics.multipliers(b)):
                out = self.create_publisher(Float64MultiArray, rel, ROUND_QOS)
                mute = rel == topics.multipliers(b) and b in silent
                self._subs.append(self.create_subscription(
                    Float64MultiArray, topics.relayed(self.resolve_topic_name(rel)),
                    lambda raw, out=out, mute=mute: self._on_message(out, raw, mute), ROUND_QOS, raw=True))
        if self.settings["delay_s"] > 0 or self.settings["reorder_s"] > 0:
            self.create_timer(POLL_S, self._release)
        self.get_logger().info(f"relaying the round topics of BESS {nodes}: {self.settings}, silent {sorted(silent)}")

    def _number(self, name: str, high: float) -> float:
        value = self.get_parameter(name).value
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= value <= high:
            raise ConfigError("parameter", name, f"expected a number in [0, {high:g}], got {value!r}")
        return float(value)

    def _on_message(self, out: object, raw: bytes, mute: bool) -> None:
        s, rng = self.settings, self.rng
        if mute:
            self.counts["silenced"] += 1
            return
        copies = 2 if rng.random() < s["duplicate"] else 1
        self.counts["duplicated"] += copies - 1
        for _ in range(copies):
            if rng.random() < s["drop"]:
                self.counts["dropped"] += 1
                continue
            data = raw
            if rng.random() < s["corrupt"]:
                data = _flip_one_byte(raw, rng)
                self.counts["corrupted"] += 1
            wait = s["delay_s"] + (rng.uniform(0.0, s["reorder_s"]) if s["reorder_s"] > 0 else 0.0)
            if wait > 0:
                self.counts["delayed"] += 1
                heapq.heappush(self._held, (time.monotonic() + wait, next(self._seq), out, data))
            else:
                out.publish(data)
                self.counts["relayed"] += 1

    def _release(self) -> None:
        now = time.monotonic()
        while self._held and self._held[0][0] <= now:
            _, _, out, data = heapq.heappop(self._held)
            out.publish(data)
            self.counts["relayed"] += 1

    def close(self) -> None:
        """What the relay did, on stderr (called by run_node before the node is destroyed)."""
        print(f"fault_relay: {self.counts}", file=sys.stderr, flush=True)
        report = str(self.get_parameter("report_file").value)
        if report:
            Path(report).write_text(json.dumps(self.counts))


def _flip_one_byte(raw: bytes, rng: random.Random) -> bytes:
    """``raw`` with one byte of its second half (the data, past the CDR header and layout) inverted."""
    data = bytearray(raw)
    i = rng.randrange(len(data) // 2, len(data))
    data[i] ^= 0xFF
    return bytes(data)


def main() -> int:
    """Entry point of ``python -m bess_dist_ctrl.ros.relay``."""
    return run_node(FaultRelay)


if __name__ == "__main__":
    sys.exit(main())
