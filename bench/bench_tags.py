"""What a tag costs per packet, against the untagged path, in a tight loop (issue 10).

For the two kinds of packet the rounds send most:

* ``setpoint``: a zone's setpoint to the plant (one tag);
* ``multipliers``: a zone's multipliers to three neighbour zones (three tags, one verified by each receiver).

For each, the untagged path (``to_cdr``, ``from_msg`` of the bytes) against the tagged one (``sign`` of the
message's dims and data, ``from_msg`` of what ``verify`` returns), in microseconds per packet over ``--packets``
packets; ``sign_extra_us`` and ``verify_extra_us`` are the tags' cost, tagged minus untagged. Every verified
packet must decode to the message that was signed (checked). Prints one JSON object.

A tight loop keeps the caches warm. In a running node they are cold at every packet (DDS, the maths and eight
other processes run in between), and there each call costs several times as much; a variant timing each packet
alone after walking a 64 MB buffer gave figures that changed sign from one run to the next on this host, so it is
not offered. The nodes' own figures come from ``profile_ros.py``.

    PYTHONPATH=. .venv/bin/python bench/bench_tags.py [--packets 20000]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bess_msgs_py import topics
from bess_msgs_py.auth import Authenticator, create_keystore
from bess_msgs_py.messages import Multipliers, Setpoint

SENDER, PLANT, NEIGHBOURS = "bess_ctrl_16", "grid_sim", ("bess_ctrl_10", "bess_ctrl_21", "bess_ctrl_25")
def _cases(n: int) -> dict[str, tuple[type, str, list, tuple[str, ...]]]:
    """(message type, topic, n messages, receivers) of each kind of packet."""
    setpoints = [Setpoint(3, i, 180.0 + i, -0.2, 0.05, 1e-6, 2e-4) for i in range(n)]
    multipliers = [Multipliers(3, i, 180.0 + i, [20, 21], np.array([0.1, -0.2 + 1e-6 * i]), np.array([0.3, 0.0]))
                   for i in range(n)]
    return {"setpoint": (Setpoint, topics.setpoint(16), setpoints, (PLANT,)),
            "multipliers": (Multipliers, topics.multipliers(16), multipliers, NEIGHBOURS)}


def _sign(sender: Authenticator, topic: str, message: object, receivers: tuple[str, ...]) -> bytes:
    """What a node's wire publishes for ``message`` (``Wire.encode``)."""
    return sender.sign(topic, *message.dims_and_data(), receivers)  # type: ignore[attr-defined]


def _verified(receiver: Authenticator, cls: type, topic: str, raw: bytes) -> object:
    """What a node's wire hands the round machine for ``raw`` (``ManagedNode.receive``)."""
    return cls.from_msg(receiver.verify(topic, raw, SENDER), topic)  # type: ignore[attr-defined]


def _timed(calls: list[Callable[[], object]]) -> float:
    """Microseconds per call, the mean over a tight loop."""
    start = time.perf_counter()
    for call in calls:
        call()
    return 1e6 * (time.perf_counter() - start) / len(calls)


def measure(n: int) -> dict[str, dict[str, float]]:
    """Per kind of packet: the four paths' and the tags' extra microseconds per packet."""
    with tempfile.TemporaryDirectory(prefix="bench_tags_") as directory:
        create_keystore(directory, [(SENDER, PLANT), *((SENDER, nb) for nb in NEIGHBOURS)])
        sender = Authenticator.load(directory, SENDER)
        receiver = {name: Authenticator.load(directory, name) for name in (PLANT, *NEIGHBOURS)}
    result: dict[str, dict[str, float]] = {}
    for kind, (cls, topic, messages, receivers) in _cases(n).items():
        plain = [m.to_cdr() for m in messages]
        tagged = [sender.sign(topic, *m.dims_and_data(), receivers) for m in messages]
        check = receiver[receivers[-1]]  # the last receiver's tag: its digits are the farthest in
        for message, raw in zip(messages, tagged, strict=True):
            if _verified(check, cls, topic, raw).to_cdr() != message.to_cdr():
                raise AssertionError(f"{kind}: a verified packet does not decode to the message signed")
        paths = {  # name -> one call per packet
            "plain_encode_us": [m.to_cdr for m in messages],
            "signed_encode_us": [partial(_sign, sender, topic, m, receivers) for m in messages],
            "plain_decode_us": [partial(cls.from_msg, r, topic) for r in plain],
            "verified_decode_us": [partial(_verified, check, cls, topic, r) for r in tagged],
        }
        for _ in range(2):  # the first pass warms the caches and the decoder's plans
            figures = {name: _timed(calls) for name, calls in paths.items()}
        figures["sign_extra_us"] = figures["signed_encode_us"] - figures["plain_encode_us"]
        figures["verify_extra_us"] = figures["verified_decode_us"] - figures["plain_decode_us"]
        result[kind] = {k: round(v, 2) for k, v in figures.items()}
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--packets", type=int, default=20000, help="packets of each kind per figure (default 20000)")
    args = ap.parse_args(argv)
    print(json.dumps(measure(args.packets)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
