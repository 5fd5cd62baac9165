"""Bag I/O in one module: open a bag for recording, read a run into typed series, load one for replay.

Bags are rosbag2 directories (MCAP as Jazzy's ``ros2 bag`` writes them by default, sqlite3 read too),
written and read with ``rosbags`` so that no ROS install is needed.

Labelled ``std_msgs/Float64MultiArray`` messages are parsed by their ``layout.dim`` labels
(``meta:period,iteration,stamp_s`` then ``<field>:<unit>`` blocks, in any order), so this module
does not depend on the ROS node code. Topics are matched by suffix, so namespaced runs
(``/feeder_a/grid/period_summary``) read the same. A missing topic is reported in
:attr:`RunData.missing`; an unreadable bag raises :class:`BagError` with a one-line message.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Qos
from rosbags.rosbag2 import ReaderError, StoragePlugin, Writer
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, TypesysError, get_typestore

from bess_msgs_py import topics
from bess_msgs_py.errors import BagError
from bess_msgs_py.layouts import META_LABEL, META_SIZE, LabelledArray
from grid_sim_node.choices import STUDY_MODES

SUMMARY = topics.PERIOD_SUMMARY
BUS_VOLTAGE = topics.BUS_VOLTAGE
STATE = topics.GRID_STATE
F64 = topics.ARRAY_TYPE
BATTERY = topics.BATTERY_STATE_TYPE
BAG_VERSION = 9  # rosbag2 metadata version of Jazzy
_BESS_TOPIC = re.compile(r"(?:^|/)bess/node_(\d+)/")
# what rosbags and the storage libraries raise on a missing, truncated or corrupt bag
STORAGE_ERRORS = (AnyReaderError, ReaderError, SerdeError, TypesysError, OSError, EOFError, struct.error,
                  ValueError, KeyError, IndexError)

Labelled = LabelledArray
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def open_writer(path: Path | str) -> Writer:
    """An open MCAP bag writer at the directory ``path`` (which must not exist yet)."""
    writer = Writer(Path(path), version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    return writer


def parse_labelled(msg: object) -> Labelled:
    """Split a Float64MultiArray into its labelled blocks; raise ValueError on a bad layout."""
    layout = msg.layout  # type: ignore[attr-defined]
    data = np.asarray(msg.data, dtype=float)  # type: ignore[attr-defined]
    pos = int(layout.data_offset)
    blocks: dict[str, np.ndarray] = {}
    meta: np.ndarray | None = None
    for dim in layout.dim:
        size = int(dim.size)
        values = data[pos:pos + size]
        if values.size != size:
            raise ValueError(f"block '{dim.label}' runs past the end of data ({data.size} values)")
        pos += size
        if dim.label == META_LABEL:
            meta = values
        else:
            blocks[dim.label.split(":", 1)[0]] = values
    if meta is None or meta.size != META_SIZE:
        raise ValueError(f"no '{META_LABEL}' block of size {META_SIZE}")
    return Labelled(int(meta[0]), int(meta[1]), float(meta[2]), blocks)


def topic_matches(topic: str, suffix: str) -> bool:
    """True if ``topic`` is ``suffix`` under any namespace."""
    return topic.lstrip("/") == suffix or topic.endswith("/" + suffix)


@dataclass
class PeriodSeries:
    """grid/period_summary, one row per period in period order."""

    period: np.ndarray
    iterations: np.ndarray
    loss_eq13_pu: np.ndarray
    loss_physical_pu: np.ndarray
    regulation_cost_pu: np.ndarray
    v_max_pu: np.ndarray
    v_min_pu: np.ndarray
    bess_nodes: np.ndarray  # (k,)
    p_applied_pu: np.ndarray  # (T, k)
    q_applied_pu: np.ndarray
    soc: np.ndarray  # (T, k) after each period
    bess_mode: np.ndarray | None = None  # (T, k) protocol.OPTIMISED / FALLBACK / HELD, where the bag has it

    @property
    def n_periods(self) -> int:
        return int(self.period.size)


@dataclass
class IterationSeries:
    """grid/bus_voltage of one period, one row per iteration."""

    period: int
    iteration: np.ndarray
    nodes: np.ndarray
    voltage_pu: np.ndarray  # (N, n)
    loss_eq13_pu: np.ndarray | None  # (N,) when the bag carries it per iteration
    regulation_cost_pu: np.ndarray | None = None  # (N,) likewise


@dataclass
class RunData:
    """Everything the analysis uses from one bag."""

    name: str
    path: Path
    topics: list[str]
    summary: PeriodSeries | None = None
    iterations: IterationSeries | None = None  # of the first recorded period (the static case)
    p_base_pu: np.ndarray | None = None  # (T, n-1) from grid/state
    battery_soc: dict[int, np.ndarray] = field(default_factory=dict)  # BatteryState.percentage per node
    missing: list[str] = field(default_factory=list)  # topic suffixes not in the bag

    @property
    def is_static(self) -> bool:
        """A static-case run records exactly one control period."""
        return self.summary is not None and self.summary.n_periods == 1

    @property
    def mode(self) -> str:
        """The control mode, guessed from the run name (``<case>_<mode>``)."""
        for mode in sorted(STUDY_MODES, key=len, reverse=True):  # paper_exact before the shorter names
            if mode in self.name or (mode == "centralized" and "central" in self.name):
                return mode
        return "unknown"


def _summary(rows: list[Labelled]) -> PeriodSeries:
    rows = sorted(rows, key=lambda r: r.period)

    def col(name: str) -> np.ndarray:
        return np.array([r.scalar(name) for r in rows])

    def mat(name: str) -> np.ndarray:
        return np.array([r.blocks[name] for r in rows])

    return PeriodSeries(np.array([r.period for r in rows]), col("iterations"),
                        col("loss_eq13_pu"), col("loss_physical_pu"), col("regulation_cost_pu"), col("v_max_pu"),
                        col("v_min_pu"), rows[0].blocks["bess_nodes"].astype(int), mat("p_applied_pu"),
                        mat("q_applied_pu"), mat("soc"),
                        mat("bess_mode").astype(int) if all("bess_mode" in r.blocks for r in rows) else None)


def _iterations(rows: list[Labelled]) -> IterationSeries:
    first = min(r.period for r in rows)
    rows = sorted((r for r in rows if r.period == first), key=lambda r: r.iteration)
    def optional(name: str) -> np.ndarray | None:
        return np.array([r.scalar(name) for r in rows]) if all(name in r.blocks for r in rows) else None

    nodes = rows[0].blocks["bus_voltage_nodes"].astype(int)
    return IterationSeries(first, np.array([r.iteration for r in rows]), nodes,
                           np.array([r.blocks["bus_voltage_pu"] for r in rows]), optional("loss_eq13_pu"),
                           optional("regulation_cost_pu"))


def read_run(path: Path | str) -> RunData:
    """Read one bag directory (or file) into :class:`RunData`; raise :class:`BagError` if unreadable."""
    path = Path(path)
    name = (path.stem if path.is_file() else path.name) or str(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    typestore = TYPESTORE
    summary: list[Labelled] = []
    voltages: list[Labelled] = []
    states: list[Labelled] = []
    battery: dict[int, list[tuple[int, float]]] = {}
    try:
        with AnyReader([path], default_typestore=typestore) as reader:
            topics = sorted({c.topic for c in reader.connections})
            wanted = [c for c in reader.connections
                      if (c.msgtype == F64 and any(topic_matches(c.topic, s) for s in (SUMMARY, BUS_VOLTAGE, STATE)))
                      or c.msgtype == BATTERY]
            for conn, t_ns, raw in reader.messages(connections=wanted):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.msgtype == BATTERY:
                    match = _BESS_TOPIC.search(conn.topic)
                    node = int(match.group(1)) if match else len(battery) + 1
                    battery.setdefault(node, []).append((t_ns, float(msg.percentage)))
                    continue
                rec = parse_labelled(msg)
                if topic_matches(conn.topic, SUMMARY):
                    summary.append(rec)
                elif topic_matches(conn.topic, BUS_VOLTAGE):
                    voltages.append(rec)
                else:
                    states.append(rec)
    except STORAGE_ERRORS as err:
        raise BagError.unreadable(path, err) from None
    run = RunData(name, path, topics)
    try:
        if summary:
            run.summary = _summary(summary)
        if voltages:
            run.iterations = _iterations(voltages)
        if states:
            run.p_base_pu = np.array([s.blocks["p_base_pu"] for s in sorted(states, key=lambda s: s.period)])
    except (KeyError, IndexError, ValueError) as err:
        raise BagError(f"{path}: a labelled message lacks the expected block {err}") from None
    run.battery_soc = {n: np.array([v for _, v in sorted(rows)]) for n, rows in sorted(battery.items())}
    for suffix, present in ((SUMMARY, summary), (BUS_VOLTAGE, voltages), (STATE, states)):
        if not present:
            run.missing.append(suffix)
    return run


@dataclass(frozen=True)
class Recorded:
    """One recorded message: topic, type, recorded time (ns) and CDR bytes."""

    topic: str
    msgtype: str
    t_ns: int
    raw: bytes


@dataclass(frozen=True)
class Recording:
    """The messages to replay, in recorded order, and each topic's type and QoS."""

    messages: list[Recorded]
    types: dict[str, str]
    qos: dict[str, Qos | None]


def load_recording(path: Path | str, topics: Sequence[str] = ()) -> Recording:
    """Read a bag's messages (optionally only ``topics``, matched by suffix); BagError if unreadable."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    try:
        with AnyReader([path], default_typestore=TYPESTORE) as reader:
            conns = [c for c in reader.connections
                     if not topics or any(topic_matches(c.topic, t.lstrip("/")) for t in topics)]
            types = {c.topic: c.msgtype for c in conns}
            qos = {c.topic: _first_qos(c) for c in conns}
            messages = [Recorded(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in reader.messages(connections=conns)]
    except STORAGE_ERRORS as err:
        raise BagError.unreadable(path, err) from None
    if not messages:
        raise BagError(f"{path}: no messages on the selected topics {list(topics) or '(all)'}")
    messages.sort(key=lambda m: m.t_ns)
    return Recording(messages, types, qos)


def _first_qos(conn: Any) -> Qos | None:
    profiles = getattr(getattr(conn, "ext", None), "offered_qos_profiles", None) or []
    return profiles[0] if profiles and isinstance(profiles[0], Qos) else None


def flush(writer: Writer) -> bool:
    """Close the MCAP chunk being filled and push it to the file, so that a SIGKILL loses only what came
    after. True if anything was written. (rosbags closes a chunk by itself at 1 MiB; this reaches into its
    MCAP writer, which has no public flush.)"""
    storage = writer.storage
    chunk = getattr(storage, "chunk", None)
    if chunk is None or not chunk.bio.tell():
        return False
    storage.close_chunk()  # type: ignore[union-attr]
    storage.bio.flush()  # type: ignore[union-attr]
    return True


@dataclass(frozen=True)
class Recovered:
    """What :func:`recover` found in a bag a killed recorder left behind."""

    path: Path
    messages: int
    topics: int
    truncated: bool  # the file ended inside a record (the tail after the last whole chunk is lost)


def _qos_from_yaml(text: str) -> list[Qos]:
    """The ``offered_qos_profiles`` of an MCAP channel (rosbag2's YAML form) as rosbags records."""
    import yaml
    from rosbags.interfaces import QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def time(d: dict) -> QosTime:
        return QosTime(sec=int(d.get("sec", 0)), nsec=int(d.get("nsec", 0)))

    out = []
    for p in yaml.safe_load(text) or []:
        out.append(Qos(history=QosHistory[str(p["history"]).upper()], depth=int(p["depth"]),
                       reliability=QosReliability[str(p["reliability"]).upper()],
                       durability=QosDurability[str(p["durability"]).upper()], deadline=time(p["deadline"]),
                       lifespan=time(p["lifespan"]), liveliness=QosLiveliness[str(p["liveliness"]).upper()],
                       liveliness_lease_duration=time(p["liveliness_lease_duration"]),
                       avoid_ros_namespace_conventions=bool(p["avoid_ros_namespace_conventions"])))
    return out


def recover(path: Path | str, out: Path | str) -> Recovered:
    """Rewrite the readable part of a bag whose recorder was killed (an MCAP file without its summary and
    without ``metadata.yaml``) as a complete bag at ``out``: every message of every whole chunk, with its
    channel's topic, type and offered QoS. BagError if ``path`` holds no MCAP file or nothing readable."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    path, out = Path(path), Path(out)
    files = sorted(path.glob("*.mcap")) if path.is_dir() else [path]
    if not files or not files[0].is_file():
        raise BagError(f"{path}: no MCAP file to recover")
    schemas: dict[int, str] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    truncated = False
    for file in files:
        with open(file, "rb") as f:
            try:
                for rec in StreamReader(f).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec.name
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message):
                        messages.append(rec)
            except (McapError, *STORAGE_ERRORS):
                truncated = True  # the file ends inside a chunk: everything before it is kept
    if not messages:
        raise BagError(f"{path}: no whole chunk of messages to recover")
    writer = open_writer(out)
    conns = {cid: writer.add_connection(ch.topic, schemas[ch.schema_id], typestore=TYPESTORE,
                                        offered_qos_profiles=_qos_from_yaml(ch.metadata.get("offered_qos_profiles",
                                                                                            "")))
             for cid, ch in channels.items()}
    for msg in sorted(messages, key=lambda m: m.log_time):
        writer.write(conns[msg.channel_id], msg.log_time, msg.data)
    writer.close()
    return Recovered(out, len(messages), len(channels), truncated)


def recover_main(argv: Sequence[str] | None = None) -> int:
    """``python -m bess_dist_ctrl.recover BAG [--out DIR]``: make a killed recorder's bag readable."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m bess_dist_ctrl.recover", description=recover.__doc__.split(".")[0])
    ap.add_argument("bag", type=Path, help="the bag directory the killed recorder left (no metadata.yaml)")
    ap.add_argument("--out", type=Path, default=None, help="where to write the recovered bag (default BAG_recovered)")
    args = ap.parse_args(argv)
    out = args.out or args.bag.with_name(args.bag.name + "_recovered")
    if out.exists():
        print(f"recover: {out} exists already; not replacing it", file=sys.stderr)
        return 2
    try:
        rec = recover(args.bag, out)
    except BagError as err:
        print(f"recover: {err}", file=sys.stderr)
        return 2
    tail = "; the file ended inside a chunk, which is lost" if rec.truncated else ""
    print(f"recover: {rec.messages} messages on {rec.topics} topics written to {rec.path}{tail}")
    return 0
