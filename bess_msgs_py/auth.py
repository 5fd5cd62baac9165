"""Application-level message authentication: keyed BLAKE2b tags with a key per link (pure Python, no ROS).

Every packet that can move a battery or steer another controller carries one tag per receiver as
extra ``layout.dim`` entries of its ``Float64MultiArray`` (size 0, stride 0, after the data blocks),
so the message stays the standard type every ROS tool decodes::

    label = "mac:<receiver node>:<run id>:<32 hex digits>"

The tag is keyed BLAKE2b with a 128-bit output (RFC 7693's MAC mode; the output length is a parameter of
the hash, not a cut of a longer digest), under the 256-bit key of the (sender, receiver) link, of the
run id, the relative topic, the labels and sizes of the data blocks and the float64 data (which holds
the (period, iteration) key and the stamp). A node holds only the keys of its own links
(:mod:`bess_dist_ctrl.keys` writes one file per node), so it cannot forge another node's packets
to a third node. The tag gives integrity and origin, not confidentiality (docs/security.md). A packet
from another run fails by its run id.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import stat
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from bess_msgs_py import cdr
from bess_msgs_py.errors import ConfigError, MessageRejected

TAG_PREFIX = cdr.TAG_LABEL
TAG_HEX = cdr.TAG_VARIABLE  # the tag as hex digits
DIGEST_BYTES = TAG_HEX // 2  # 128-bit tags: a forgery succeeds with probability 2^-128 per try (docs/security.md)
KEY_BYTES = 32
KEYSTORE_SUFFIX = ".key.json"


def keystore_file(directory: Path | str, node: str) -> Path:
    """The key file of ``node`` in a keystore directory."""
    return Path(directory) / f"{node}{KEYSTORE_SUFFIX}"


@lru_cache(maxsize=1024)
def _header(run_id: str, topic: str, dims: cdr.Dims) -> bytes:
    """What every tag of one run, topic and data layout covers before the data (cached)."""
    layout = "\x1f".join(f"{label}:{size}" for label, size, _ in dims)
    return b"\x00".join((run_id.encode("utf-8"), topic.encode("utf-8"), layout.encode("utf-8"), b""))


@dataclass(frozen=True)
class Authenticator:
    """One node's keys: it signs what it sends and verifies what it receives."""

    node: str
    run_id: str
    keys: dict[str, bytes]  # peer node -> key of the link
    # (peer, topic) -> (dims, the keyed hash with this run's header for them absorbed): a topic's layout rarely
    # changes, and the dims tuple of one layout is one object (the CDR plans and the message layouts cache it)
    _started: dict[tuple[str, str], tuple[cdr.Dims, object]] = field(default_factory=dict, compare=False,
                                                                      repr=False)
    # topic -> (dims, receivers, the data's length in bytes, the frame's first piece, ((receiver's header state, the
    # frame's piece after its tag), ...)) of its last packet
    _signing: dict[str, tuple] = field(default_factory=dict, compare=False, repr=False)
    _head: str = field(init=False, compare=False, repr=False)  # the label head of this node's tags in this run

    def __post_init__(self) -> None:
        object.__setattr__(self, "_head", _tag_head(self.node, self.run_id))

    @classmethod
    def load(cls, directory: Path | str, node: str, run_id: str = "") -> Authenticator:
        """Read ``node``'s key file; refuse one that others can read, or that is missing or malformed.

        ``run_id`` overrides the keystore's (a long-lived keystore used for several runs)."""
        path = keystore_file(directory, node)
        try:
            mode = path.stat().st_mode
            text = path.read_text()
        except OSError as err:
            raise ConfigError(path, "keystore", f"cannot read this node's key file: {err}") from err
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise ConfigError(path, "keystore", f"key file is readable by others (mode {stat.S_IMODE(mode):o}); "
                              "expected 600 (chmod 600)")
        try:
            tree = json.loads(text)
            keys = {peer: bytes.fromhex(hexkey) for peer, hexkey in tree["keys"].items()}
            stored_run, stored_node = str(tree["run_id"]), str(tree["node"])
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise ConfigError(path, "keystore", f"expected {{node, run_id, keys: {{peer: hex}}}}: {err}") from err
        if stored_node != node:
            raise ConfigError(path, "keystore.node", f"expected the keys of {node}, got {stored_node}")
        if any(len(k) != KEY_BYTES for k in keys.values()):
            raise ConfigError(path, "keystore.keys", f"expected {KEY_BYTES}-byte keys")
        return cls(node, run_id or stored_run, keys)

    def require(self, peers: list[str], where: str) -> None:
        """ConfigError unless this node holds a key for every peer it talks to."""
        missing = sorted(set(peers) - set(self.keys))
        if missing:
            raise ConfigError(where, "keystore", f"{self.node} has no key for its link(s) to {missing}")

    def _state(self, peer: str, topic: str, dims: cdr.Dims) -> object:
        """The keyed BLAKE2b state of the link to ``peer`` with this run's header of ``topic`` and ``dims`` absorbed,
        made once per layout (a topic's layout rarely changes, and the dims tuple of one layout is one object)."""
        started = self._started.get((peer, topic))
        if started is None or started[0] is not dims:
            state = hashlib.blake2b(key=self.keys[peer], digest_size=DIGEST_BYTES)
            state.update(_header(self.run_id, topic, dims))
            started = self._started[(peer, topic)] = (dims, state)
        return started[1]

    def _tag(self, peer: str, topic: str, dims: cdr.Dims, values: np.ndarray) -> bytes:
        """The 32 hex digits of the tag of ``values`` on ``topic`` with ``dims`` under the link to ``peer``
        (what :meth:`sign` and :meth:`verify` compute, one call for tests and tools)."""
        return _continued(self._state(peer, topic, dims), np.ascontiguousarray(values, dtype="<f8").tobytes())

    def sign(self, topic: str, dims: cdr.Dims, data: np.ndarray, receivers: list[str] | tuple[str, ...]) -> bytes:
        """The CDR bytes of the message with one tag per receiver: each tag's hex digits joined into the fixed
        bytes of :func:`cdr.tagged_frame`, the data after them (the frame and the receivers' header states of the
        topic's last layout and receivers kept per topic). The data are made bytes once per packet and every tag
        hashes those bytes (hashing the array through its buffer, once per receiver, cost more)."""
        payload = np.ascontiguousarray(data, dtype="<f8").tobytes()
        kept = self._signing.get(topic)
        if (kept is None or kept[0] is not dims or kept[2] != len(payload)
                or (kept[1] is not receivers and kept[1] != tuple(receivers))):
            receivers = tuple(receivers)
            if not receivers:  # nobody to tag it for (a zone without neighbours): the plain message
                return cdr.encode(dims, data)
            frame = cdr.tagged_frame(dims, tuple(_tag_head(r, self.run_id) for r in receivers), len(payload) // 8)
            kept = self._signing[topic] = (dims, receivers, len(payload), frame[0], tuple(
                zip((self._state(r, topic, dims) for r in receivers), frame[1:], strict=True)))
        parts = [kept[3]]
        for state, after in kept[4]:
            parts += (_continued(state, payload), after)
        parts.append(payload)
        return b"".join(parts)

    def verify(self, topic: str, raw: bytes, sender: str) -> cdr.ArrayView:
        """Raise :class:`MessageRejected` unless ``raw`` carries this node's tag from ``sender`` for this run;
        return the decoded data without the tags (the messages' ``from_msg`` take it, so a packet is decoded
        once)."""
        try:
            view, digits, covered = cdr.decode_tag(raw, self._head)
            if digits is None:  # no tag for this node and run: say which is missing
                self._refuse_untagged(topic, cdr.decode_tags(raw)[1])
        except cdr.MalformedCdrError as err:
            raise MessageRejected(topic, f"not a serialised Float64MultiArray: {err}") from err
        started = self._started.get((sender, topic))
        if started is None or started[0] is not view.dims:
            if sender not in self.keys:
                raise MessageRejected(topic, f"no key for the link {sender} -> {self.node}")
            state = self._state(sender, topic, view.dims)
        else:
            state = started[1]
        # bytes against bytes: a corrupted tag may hold anything, compare_digest refuses non-ASCII str
        if not hmac.compare_digest(_continued(state, covered), digits):
            raise MessageRejected(topic, f"tag does not verify: not from {sender}, or altered on the way")
        return view

    def _refuse_untagged(self, topic: str, tags: tuple[cdr.Tag, ...]) -> None:
        """The rejection of a packet without a tag for this node in this run: none for this node, or one of
        another run (replayed from a bag, or stale)."""
        mine = _tag_head(self.node, "")  # "mac:<this node>:", then the run id and ":"
        head = next((h for h, _ in tags if h.startswith(mine)), None)
        if head is None:
            raise MessageRejected(topic, f"unauthenticated: no tag for {self.node}")
        raise MessageRejected(topic, f"from run {head[len(mine):-1]}, not this run ({self.run_id}): replayed or stale")


def _continued(state: object, payload: bytes) -> bytes:
    """The hex digits of a tag: a copy of the link's keyed header state (``Authenticator._state``) continued
    with the packet's float64 data as bytes (little endian, as on the wire)."""
    tag = state.copy()  # type: ignore[attr-defined]
    tag.update(payload)
    return tag.hexdigest().encode()


@lru_cache(maxsize=1024)
def _tag_head(receiver: str, run_id: str) -> str:
    """The label of a tag for ``receiver`` up to its digest ("mac:<receiver>:<run id>:"; the run id empty:
    the part every tag for ``receiver`` starts with)."""
    return f"{TAG_PREFIX}{receiver}:{run_id}:" if run_id else f"{TAG_PREFIX}{receiver}:"


def create_keystore(directory: Path | str, links: list[tuple[str, str]], run_id: str | None = None) -> str:
    """Write one key file per node (mode 600, the directory 700) with a fresh random key per link.

    ``links`` are (node, node) pairs that talk to each other; returns the run id written into the files."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    run_id = run_id or os.urandom(8).hex()
    keys: dict[str, dict[str, str]] = {}
    for a, b in links:
        k = os.urandom(KEY_BYTES).hex()
        keys.setdefault(a, {})[b] = k
        keys.setdefault(b, {})[a] = k
    for node, peers in keys.items():
        path = keystore_file(directory, node)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump({"node": node, "run_id": run_id, "keys": peers}, f)
        os.chmod(path, 0o600)
    return run_id
