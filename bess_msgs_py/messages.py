"""Typed views of the labelled ``std_msgs/Float64MultiArray`` messages of :mod:`bess_msgs_py.layouts`.

Each dataclass has ``to_cdr()`` and ``from_msg(msg, ...)`` (``msg``: CDR bytes or any
Float64MultiArray object). Decoding validates the message and raises
:class:`MessageRejected` (topic + reason) on: wrong labels or block sizes, wrong data length, NaN
(``+inf`` is allowed only in the convergence figures of a setpoint, meaning "no dual update yet"),
unknown node or BESS numbers. The round rules (fresh keys, holds) are :mod:`bess_msgs_py.protocol`'s. Nodes
count rejections and report them in diagnostics; they never act on a rejected message.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from math import isfinite
from typing import ClassVar

import numpy as np

from bess_msgs_py import cdr
from bess_msgs_py.errors import MalformedCdrError, MessageRejected
from bess_msgs_py.layouts import LAYOUTS, META_LABEL, META_SIZE, LabelledArray


@lru_cache(maxsize=256)
def _dims(layout: str, sizes: tuple[int, ...]) -> cdr.Dims:
    """The (label, size, stride) dimensions of ``layout`` with block sizes ``sizes``."""
    return ((META_LABEL, META_SIZE, META_SIZE),
            *((f"{name}:{unit}", n, n) for (name, unit), n in zip(LAYOUTS[layout], sizes, strict=True)))


def _flatten(layout: str, period: int, iteration: int, stamp_s: float,
             blocks: Sequence[Sequence[float] | float]) -> tuple[cdr.Dims, np.ndarray]:
    """The (label, size, stride) dimensions and the flat data of a labelled array, in layout order."""
    names = LAYOUTS[layout]
    if len(blocks) != len(names):
        raise ValueError(f"{layout}: expected {len(names)} blocks, got {len(blocks)}")
    parts = [(float(period), float(iteration), float(stamp_s))]
    for block in blocks:
        parts.append((float(block),) if isinstance(block, float | int) else np.asarray(block, dtype=float).ravel())
    return _dims(layout, tuple(len(b) for b in parts[1:])), np.concatenate(parts)


def encode_cdr(layout: str, period: int, iteration: int, stamp_s: float,
               blocks: Sequence[Sequence[float] | float]) -> bytes:
    """A labelled array for ``layout`` from its blocks, in layout order, as CDR bytes (``Publisher.publish``)."""
    dims, data = _flatten(layout, period, iteration, stamp_s, blocks)
    return cdr.encode(dims, data)


@lru_cache(maxsize=256)
def _block_plan(layout: str, dims: cdr.Dims, allow_inf: tuple[str, ...]) -> tuple[tuple, int, np.ndarray] | str:
    """How to split data of ``dims`` into the blocks of ``layout``: ((name, start, stop), ...), the
    expected length and the mask of values that must be finite; or the reason the dims do not fit."""
    names = LAYOUTS[layout]
    if len(dims) != len(names) + 1 or dims[0][0] != META_LABEL or dims[0][1] != META_SIZE:
        return f"layout does not match '{layout}'"
    slices = []
    pos = META_SIZE
    must_be_finite = [np.ones(META_SIZE, dtype=bool)]
    for (name, unit), (label, size, _) in zip(names, dims[1:], strict=True):
        if label != f"{name}:{unit}":
            return f"block '{label}' where '{name}:{unit}' was expected"
        slices.append((name, pos, pos + size))
        must_be_finite.append(np.full(size, name not in allow_inf))
        pos += size
    return tuple(slices), pos, np.concatenate(must_be_finite)


# (layout, allow_inf, id of a dims tuple) -> (that dims tuple, its data dims, its block plan): the messages of one
# topic decode to the very same dims tuple (cdr's plan cache), so an identity test skips hashing it for
# _block_plan; one entry per distinct layout and size (the zones of a container differ in size), the tuple kept so
# that a reused id of a freed one cannot match
_PLAN_OF_DIMS: dict[tuple[str, tuple[str, ...], int], tuple[cdr.Dims, cdr.Dims, tuple]] = {}
_PLAN_OF_DIMS_MAX = 256
_SUM = np.add.reduce


def decode(layout: str, msg, topic: str, allow_inf: Iterable[str] = ()) -> LabelledArray:
    """Check a labelled array against ``layout`` and split it into blocks; raise :class:`MessageRejected`.

    ``msg`` is a Float64MultiArray (rclpy or rosbags), its serialised CDR bytes (``raw=True``
    subscriptions), or those bytes already decoded (:class:`cdr.ArrayView`, as a tag check leaves them).
    """
    keep = True  # the dims come from cdr's plan cache: one tuple per layout and size
    if isinstance(msg, cdr.ArrayView):
        dims, data_offset, data = msg.dims, msg.data_offset, msg.data
    elif isinstance(msg, bytes | bytearray | memoryview):
        try:
            view = cdr.decode(msg)
        except MalformedCdrError as err:
            raise MessageRejected(topic, f"not a serialised Float64MultiArray: {err}") from err
        dims, data_offset, data = view.dims, view.data_offset, view.data
    else:  # a message object: its dims are a new tuple every time, not worth keeping a plan for
        dims = tuple((d.label, int(d.size), int(d.stride)) for d in msg.layout.dim)
        data_offset, data = msg.layout.data_offset, np.asarray(msg.data, dtype=float)
        keep = False
    allow = allow_inf if isinstance(allow_inf, tuple) else tuple(allow_inf)
    key = (layout, allow, id(dims))
    seen = _PLAN_OF_DIMS.get(key)
    if seen is not None and seen[0] is dims:
        data_dims, plan = seen[1], seen[2]
    else:
        data_dims = cdr.without_tags(dims)
        plan = None
    declared = sum(size for _, size, _ in data_dims) if plan is None else plan[1]
    if declared != len(data):  # before any allocation by the declared sizes: a forged size is not a memory bomb
        raise MessageRejected(topic, f"wrong length: {len(data)} values where the layout declares {declared}")
    if plan is None:
        plan = _block_plan(layout, data_dims, allow)
        if isinstance(plan, str):
            raise MessageRejected(topic, plan)
        if keep:
            if len(_PLAN_OF_DIMS) >= _PLAN_OF_DIMS_MAX:
                _PLAN_OF_DIMS.clear()
            _PLAN_OF_DIMS[key] = (dims, data_dims, plan)
    slices, _, must_be_finite = plan
    if data_offset != 0:
        raise MessageRejected(topic, f"layout data_offset is {data_offset}, expected 0")
    if not np.isfinite(_SUM(data)):  # a finite sum: every value finite (the exact test only when it is not)
        finite = np.isfinite(data)
        if not finite.all():
            if np.isnan(data).any():
                raise MessageRejected(topic, "contains NaN")
            for name, start, stop in slices:
                if not finite[start:stop][must_be_finite[start:stop]].all():
                    raise MessageRejected(topic, f"block '{name}' is not finite")
    period, iteration, stamp = data[:META_SIZE].tolist()
    if not (isfinite(period) and isfinite(iteration) and isfinite(stamp) and period >= 0 and iteration >= 0
            and period == int(period) and iteration == int(iteration)):
        raise MessageRejected(topic, "bad meta (period, iteration, stamp)")
    return LabelledArray(int(period), int(iteration), stamp, {name: data[start:stop] for name, start, stop in slices})


# (node numbers' bytes, what, id of the valid set) -> (that set, the node list): a topic's packets carry the same
# node numbers every time, so each distinct block is checked once (the set itself is kept, so a reused id of a
# freed set cannot match)
_NODES_SEEN: dict[tuple[bytes, str, int], tuple[set[int] | None, list[int]]] = {}
_NODES_SEEN_MAX = 4096


def _nodes(values: np.ndarray, topic: str, valid: set[int] | None, what: str = "node") -> list[int]:
    key = (values.tobytes(), what, id(valid))
    seen = _NODES_SEEN.get(key)
    if seen is not None and seen[0] is valid:
        return list(seen[1])
    nodes = [int(v) for v in values]
    if any(n != v for n, v in zip(nodes, values, strict=True)):
        raise MessageRejected(topic, f"{what} numbers must be integers")
    if valid is not None and not set(nodes) <= valid:
        raise MessageRejected(topic, f"unknown {what} {sorted(set(nodes) - valid)}")
    if len(_NODES_SEEN) >= _NODES_SEEN_MAX:
        _NODES_SEEN.clear()
    _NODES_SEEN[key] = (valid, nodes)
    return list(nodes)


def _same_size(topic: str, n: int, **blocks: np.ndarray) -> None:
    for name, b in blocks.items():
        if len(b) != n:
            raise MessageRejected(topic, f"block '{name}' has {len(b)} values, expected {n}")


class _Labelled:
    """Shared encoding of the typed labelled arrays: subclasses set ``LAYOUT`` and ``_blocks()``."""

    LAYOUT: ClassVar[str]
    period: int
    iteration: int
    stamp_s: float

    def _blocks(self) -> list:
        raise NotImplementedError

    def dims_and_data(self) -> tuple[cdr.Dims, np.ndarray]:
        """The (label, size, stride) dimensions and the flat data, for adapters that build message objects."""
        return _flatten(self.LAYOUT, self.period, self.iteration, self.stamp_s, self._blocks())

    def to_cdr(self) -> bytes:
        """The same message serialised (CDR bytes), for ``Publisher.publish`` without a message object."""
        return encode_cdr(self.LAYOUT, self.period, self.iteration, self.stamp_s, self._blocks())


@dataclass(frozen=True)
class Setpoint(_Labelled):
    """bess/setpoint: one BESS's setpoint and the figures of the dual update before it.

    ``max_voltage_change_pu``/``primal_residual_pu`` are what ``ZoneAgent.update`` returned in the
    previous iteration (``+inf`` before the first update of a period; 0 for the centralised node).
    """

    LAYOUT: ClassVar[str] = "bess/setpoint"

    period: int
    iteration: int
    stamp_s: float
    p_setpoint_pu: float
    q_setpoint_pu: float
    max_voltage_change_pu: float
    primal_residual_pu: float

    def _blocks(self) -> list:
        return [self.p_setpoint_pu, self.q_setpoint_pu, self.max_voltage_change_pu, self.primal_residual_pu]

    @classmethod
    def from_msg(cls, msg, topic: str) -> Setpoint:
        d = decode("bess/setpoint", msg, topic, allow_inf=("max_voltage_change_pu", "primal_residual_pu"))
        b = d.blocks
        _same_size(topic, 1, **b)
        if b["max_voltage_change_pu"][0] < 0 or b["primal_residual_pu"][0] < 0:
            raise MessageRejected(topic, "negative convergence figure")
        return cls(d.period, d.iteration, d.stamp_s, float(b["p_setpoint_pu"][0]), float(b["q_setpoint_pu"][0]),
                   float(b["max_voltage_change_pu"][0]), float(b["primal_residual_pu"][0]))


@dataclass(frozen=True)
class Multipliers(_Labelled):
    """bess/multipliers: ``nu - dT kappa`` and ``rho`` at a zone's boundary nodes."""

    LAYOUT: ClassVar[str] = "bess/multipliers"

    period: int
    iteration: int
    stamp_s: float
    boundary_nodes: list[int]
    nu_effective: np.ndarray
    rho: np.ndarray

    def _blocks(self) -> list:
        return [self.boundary_nodes, self.nu_effective, self.rho]

    @classmethod
    def from_msg(cls, msg, topic: str, valid_nodes: set[int] | None = None) -> Multipliers:
        d = decode("bess/multipliers", msg, topic)
        b = d.blocks
        nodes = _nodes(b["boundary_nodes"], topic, valid_nodes)
        _same_size(topic, len(nodes), nu_effective=b["nu_effective"], rho=b["rho"])
        return cls(d.period, d.iteration, d.stamp_s, nodes, b["nu_effective"].copy(), b["rho"].copy())

    def packet(self) -> tuple[list[int], np.ndarray]:
        """The (boundary node numbers, values (2, nb)) packet ``ZoneAgent.remote_from_packets`` reads."""
        return self.boundary_nodes, np.array((self.nu_effective, self.rho))


@dataclass(frozen=True)
class ZoneMeasurement(_Labelled):
    """grid/zone_measurement: what one zone controller measures (its non-root nodes only).

    Iteration 0 starts a period (voltages are those without BESS action); iteration k >= 1 carries
    the voltages measured with the setpoints of iteration k.
    """

    LAYOUT: ClassVar[str] = "grid/zone_measurement"

    period: int
    iteration: int
    stamp_s: float
    zone_nodes: list[int]
    bus_voltage_pu: np.ndarray
    p_base_pu: np.ndarray
    q_base_pu: np.ndarray
    energy_puh: float

    def _blocks(self) -> list:
        return [self.zone_nodes, self.bus_voltage_pu, self.p_base_pu, self.q_base_pu, self.energy_puh]

    @classmethod
    def from_msg(cls, msg, topic: str, valid_nodes: set[int] | None = None) -> ZoneMeasurement:
        d = decode("grid/zone_measurement", msg, topic)
        b = d.blocks
        nodes = _nodes(b["zone_nodes"], topic, valid_nodes)
        _same_size(topic, len(nodes), bus_voltage_pu=b["bus_voltage_pu"], p_base_pu=b["p_base_pu"],
                   q_base_pu=b["q_base_pu"])
        _same_size(topic, 1, energy_puh=b["energy_puh"])
        if np.minimum.reduce(b["bus_voltage_pu"]) <= 0:  # NaN is rejected above
            raise MessageRejected(topic, "non-positive voltage")
        return cls(d.period, d.iteration, d.stamp_s, nodes, b["bus_voltage_pu"].copy(), b["p_base_pu"].copy(),
                   b["q_base_pu"].copy(), float(b["energy_puh"][0]))


@dataclass(frozen=True)
class GridState(_Labelled):
    """grid/state: the full period data the centralised controller needs (non-root nodes)."""

    LAYOUT: ClassVar[str] = "grid/state"

    period: int
    iteration: int
    stamp_s: float
    state_nodes: list[int]
    p_base_pu: np.ndarray
    q_base_pu: np.ndarray
    bess_nodes: list[int]
    energy_puh: np.ndarray

    def _blocks(self) -> list:
        return [self.state_nodes, self.p_base_pu, self.q_base_pu, self.bess_nodes, self.energy_puh]

    @classmethod
    def from_msg(cls, msg, topic: str, valid_nodes: set[int] | None = None,
                 valid_bess: set[int] | None = None) -> GridState:
        d = decode("grid/state", msg, topic)
        b = d.blocks
        nodes = _nodes(b["state_nodes"], topic, valid_nodes)
        bess = _nodes(b["bess_nodes"], topic, valid_bess, "BESS node")
        _same_size(topic, len(nodes), p_base_pu=b["p_base_pu"], q_base_pu=b["q_base_pu"])
        _same_size(topic, len(bess), energy_puh=b["energy_puh"])
        return cls(d.period, d.iteration, d.stamp_s, nodes, b["p_base_pu"].copy(), b["q_base_pu"].copy(), bess,
                   b["energy_puh"].copy())


@dataclass(frozen=True)
class BusVoltage(_Labelled):
    """grid/bus_voltage: every node voltage (node 1 = slack included)."""

    LAYOUT: ClassVar[str] = "grid/bus_voltage"

    period: int
    iteration: int
    stamp_s: float
    bus_voltage_nodes: list[int]
    bus_voltage_pu: np.ndarray
    loss_eq13_pu: float
    loss_physical_pu: float
    regulation_cost_pu: float

    def _blocks(self) -> list:
        return [self.bus_voltage_nodes, self.bus_voltage_pu, self.loss_eq13_pu, self.loss_physical_pu,
                self.regulation_cost_pu]

    @classmethod
    def from_msg(cls, msg, topic: str, valid_nodes: set[int] | None = None) -> BusVoltage:
        d = decode("grid/bus_voltage", msg, topic)
        nodes = _nodes(d.blocks["bus_voltage_nodes"], topic, valid_nodes)
        _same_size(topic, len(nodes), bus_voltage_pu=d.blocks["bus_voltage_pu"])
        b = d.blocks
        return cls(d.period, d.iteration, d.stamp_s, nodes, b["bus_voltage_pu"].copy(), float(b["loss_eq13_pu"][0]),
                   float(b["loss_physical_pu"][0]), float(b["regulation_cost_pu"][0]))


@dataclass(frozen=True)
class PeriodSummary(_Labelled):
    """grid/period_summary: one period after its last iteration (applied P/Q, SoC after the period)."""

    LAYOUT: ClassVar[str] = "grid/period_summary"

    period: int
    iteration: int
    stamp_s: float
    iterations: int
    loss_eq13_pu: float
    loss_physical_pu: float
    regulation_cost_pu: float
    v_max_pu: float
    v_min_pu: float
    bess_nodes: list[int]
    p_applied_pu: np.ndarray
    q_applied_pu: np.ndarray
    soc: np.ndarray
    bess_mode: np.ndarray  # per BESS: protocol.OPTIMISED, FALLBACK or HELD (what drove it this period)
    converged: bool = True  # the stop rule was met (not the iteration cap, nor the period's time running out)
    # eq. (13) loss plus regulation cost at the period's centralised optimum and the applied setpoints' excess
    # over it, both on the plant's model; None when no optimum arrived before the period closed
    optimum_objective_pu: float | None = None
    objective_gap_pu: float | None = None

    def _blocks(self) -> list:
        return [self.iterations, self.loss_eq13_pu, self.loss_physical_pu, self.regulation_cost_pu,
                self.v_max_pu, self.v_min_pu, self.bess_nodes, self.p_applied_pu, self.q_applied_pu,
                self.soc, self.bess_mode, float(self.converged), _optional(self.optimum_objective_pu),
                _optional(self.objective_gap_pu)]

    @classmethod
    def from_msg(cls, msg, topic: str, valid_bess: set[int] | None = None) -> PeriodSummary:
        d = decode("grid/period_summary", msg, topic)
        b = d.blocks
        bess = _nodes(b["bess_nodes"], topic, valid_bess, "BESS node")
        _same_size(topic, len(bess), p_applied_pu=b["p_applied_pu"], q_applied_pu=b["q_applied_pu"], soc=b["soc"],
                   bess_mode=b["bess_mode"])
        s = {k: float(b[k][0]) for k in ("iterations", "loss_eq13_pu", "loss_physical_pu", "regulation_cost_pu",
                                         "v_max_pu", "v_min_pu")}
        return cls(d.period, d.iteration, d.stamp_s, int(s.pop("iterations")), **s, bess_nodes=bess,
                   p_applied_pu=b["p_applied_pu"].copy(), q_applied_pu=b["q_applied_pu"].copy(), soc=b["soc"].copy(),
                   bess_mode=b["bess_mode"].astype(int), converged=bool(b["converged"][0] == 1.0),
                   optimum_objective_pu=_from_optional(b["optimum_objective_pu"], topic, "optimum_objective_pu"),
                   objective_gap_pu=_from_optional(b["objective_gap_pu"], topic, "objective_gap_pu"))


def _optional(value: float | None) -> list[float]:
    """An optional scalar as a block: empty for None."""
    return [] if value is None else [float(value)]


def _from_optional(block: np.ndarray, topic: str, name: str) -> float | None:
    if len(block) > 1:
        raise MessageRejected(topic, f"block '{name}' has {len(block)} values, expected 0 or 1")
    return float(block[0]) if len(block) else None


@dataclass(frozen=True)
class PeriodOptimum(_Labelled):
    """central/period_optimum: the exact optimum of one period's problem (the centralised controller in its
    reference role), its setpoints within the limits; the plant evaluates them for the summary's gap."""

    LAYOUT: ClassVar[str] = "central/period_optimum"

    period: int
    iteration: int
    stamp_s: float
    bess_nodes: list[int]
    p_optimum_pu: np.ndarray
    q_optimum_pu: np.ndarray

    def _blocks(self) -> list:
        return [self.bess_nodes, self.p_optimum_pu, self.q_optimum_pu]

    @classmethod
    def from_msg(cls, msg, topic: str, valid_bess: set[int] | None = None) -> PeriodOptimum:
        d = decode("central/period_optimum", msg, topic)
        b = d.blocks
        bess = _nodes(b["bess_nodes"], topic, valid_bess, "BESS node")
        _same_size(topic, len(bess), p_optimum_pu=b["p_optimum_pu"], q_optimum_pu=b["q_optimum_pu"])
        return cls(d.period, d.iteration, d.stamp_s, bess, b["p_optimum_pu"].copy(), b["q_optimum_pu"].copy())


@dataclass(frozen=True)
class BatteryReading:
    """bess/node_<N>/battery_state (a ``sensor_msgs/BatteryState`` on the wire): one BESS after a period.

    ``soc`` goes into ``percentage`` (0..1); the sign of ``p_applied_pu`` gives the power supply status
    (injection positive: discharging).
    """

    period: int
    stamp_s: float
    bess_node: int
    soc: float
    p_applied_pu: float
