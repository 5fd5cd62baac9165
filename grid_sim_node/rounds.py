"""The plant side of the round protocol as a ROS-free state machine (rules: :mod:`bess_msgs_py.protocol`).

:class:`PlantRound` takes events (a period begins, a setpoint arrived) and returns actions (messages to
send, the clock to tick, a period closed). It owns the plant: it applies setpoints through the inverter
limits, solves the power flow and advances the BESS energies. The ROS node
(:mod:`grid_sim_node.ros.plant_node`) and the in-process run (:mod:`bess_dist_ctrl.control.inprocess`)
both drive it, so a ROS run and an in-process run are the same sequence of states.

Per period ``t`` in mode

- ``distributed``: send the zone measurements and ``grid/bus_voltage`` ``(t, 0)``; then for each
  ``k = 1, 2, ...`` wait for every setpoint ``(t, k)``; if ``k > 1`` and every controller's figures of
  update ``k - 1`` meet the stop rule (or ``k - 1`` is the cap) the period closes at ``k - 1`` (the
  setpoints ``(t, k)`` were speculative and are not applied); else apply them and send the
  measurements ``(t, k)``;
- ``centralized``: send ``grid/state (t, 0)``, wait for every setpoint ``(t, 1)``, apply, close;
- ``none``: apply zero setpoints and close.

A hold (a setpoint keyed ``(t, 0)``) leaves its BESS at that setpoint and counts its controller as
converged until it sends a regular setpoint again.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bess_msgs_py import topics
from bess_msgs_py.errors import ProtocolError
from bess_msgs_py.messages import BatteryReading, BusVoltage, GridState, PeriodSummary, Setpoint, ZoneMeasurement
from bess_msgs_py.protocol import CLOSE_STAMP_S, HOLD_ITERATION, StopRule, stamp_s
from grid_sim_node.choices import CENTRALIZED, DISTRIBUTED, NONE, PLANT_MODES
from grid_sim_node.config import SystemConfig
from grid_sim_node.limits import count_outside
from grid_sim_node.numbering import reduced_index, reduced_to_full
from grid_sim_node.plant import Plant, PlantMeasurement
from grid_sim_node.zones import zone_node_numbers


@dataclass(frozen=True)
class Send:
    """Publish ``message`` (a :mod:`bess_msgs_py.messages` dataclass) on the relative ``topic``."""

    topic: str
    message: object


@dataclass(frozen=True)
class ClockTick:
    """Advance sim time (``/clock``) to ``stamp_s``."""

    stamp_s: float


@dataclass(frozen=True)
class Rejected:
    """A message was not acted on: ``topic`` and the reason; the machine has counted it."""

    topic: str
    reason: str


@dataclass(frozen=True)
class PeriodClosed:
    """Period ``period`` is over: what was applied and what it did."""

    period: int
    iterations: int
    converged: bool
    measurement: PlantMeasurement
    regulation_cost_pu: float
    voltage_violations: int  # nodes outside the band with the applied setpoints
    plant_clipped_units: int  # BESS whose setpoint the inverter limits changed
    held_units: tuple[int, ...]  # BESS nodes held for a controller that stepped out
    rejected_messages: int  # messages rejected so far in the case
    last: bool  # the case is complete


@dataclass(frozen=True)
class CaseComplete:
    """The last period has closed."""

    periods: int
    total_iterations: int


Action = Send | ClockTick | Rejected | PeriodClosed | CaseComplete


@dataclass(frozen=True)
class PlantRoundSettings:
    """What the plant's round needs to know besides the plant itself."""

    mode: str  # one of PLANT_MODES
    bess_nodes: tuple[int, ...]
    zone_nodes: dict[int, list[int]]  # BESS node -> node numbers its measurement carries (root excluded)
    n_nodes: int
    stop: StopRule
    period_s: float
    n_periods: int | None  # None: no end (a caller that stops by itself)
    v_lower_pu: float
    v_upper_pu: float

    def __post_init__(self) -> None:
        if self.mode not in PLANT_MODES:
            raise ProtocolError(f"plant mode {self.mode!r} unknown; expected one of {PLANT_MODES}")

    @classmethod
    def from_config(cls, cfg: SystemConfig, mode: str, n_periods: int | None) -> PlantRoundSettings:
        """The settings of a feeder described by ``cfg``."""
        return cls(mode, tuple(cfg.bess.nodes), zone_node_numbers(cfg), cfg.buses.n_nodes, cfg.control.stop_rule,
                   cfg.control.period_s, n_periods, cfg.v_lower_pu, cfg.v_upper_pu)


class PlantRound:
    """The plant's side of the rounds of one feeder (see the module docstring)."""

    def __init__(self, plant: Plant, settings: PlantRoundSettings,
                 injections: Callable[[int], tuple[np.ndarray, np.ndarray]]) -> None:
        self.plant = plant
        self.settings = settings
        self.injections = injections
        self.bess_nodes = list(settings.bess_nodes)
        self._zone_index = {b: reduced_index(nodes) for b, nodes in settings.zone_nodes.items()}
        self._zone_voltage_index = {b: reduced_to_full(idx) for b, idx in self._zone_index.items()}
        self._state_nodes = list(range(2, settings.n_nodes + 1))
        self._all_nodes = list(range(1, settings.n_nodes + 1))
        self.period = -1  # the period under way (or the last one closed)
        self.iteration = 0  # the iteration whose setpoints are awaited; 0 between periods
        self.open = False  # a period is under way
        self.done = False
        self.total_iterations = 0
        self.rejected = 0
        self.held: dict[int, tuple[float, float]] = {}  # BESS node -> (P, Q) held for a controller that stepped out
        self._got: dict[int, Setpoint] = {}
        self._awaited: set[int] = set()  # BESS whose setpoint for the current round is still due
        self._last: tuple[np.ndarray, np.ndarray, PlantMeasurement] | None = None

    # --- events ------------------------------------------------------------------------------------
    def begin_period(self) -> list[Action]:
        """Start the next period: set PV and load, send what the controllers of the mode need."""
        if self.open or self.done:
            raise ProtocolError("begin_period while a period is under way or after the case is complete")
        t = self.period + 1
        self.period, self.open, self._last = t, True, None
        self._new_round()
        self.plant.set_operating_point(*self.injections(t))
        stamp = self._stamp(0)
        actions: list[Action] = [ClockTick(stamp)]
        zeros = np.zeros(len(self.bess_nodes))
        mode = self.settings.mode
        if mode == CENTRALIZED:
            self.iteration = 1
            actions.append(Send(topics.GRID_STATE, GridState(t, 0, stamp, self._state_nodes, self.plant.p_base,
                                                             self.plant.q_base, self.bess_nodes,
                                                             self.plant.energy_puh.copy())))
        elif mode == DISTRIBUTED:
            self.iteration = 1
            actions += self._measurements(0, self.plant.measure(zeros, zeros))
        else:
            actions += self._close(0, zeros, zeros, self.plant.measure(zeros, zeros), converged=True)
        return actions

    def on_setpoint(self, bess_node: int, sp: Setpoint) -> list[Action]:
        """A setpoint for ``bess_node`` arrived (already decoded and validated as a message)."""
        topic = topics.setpoint(bess_node)
        if bess_node not in self._zone_index:
            return self._reject(topic, f"BESS {bess_node} is not one of this feeder's {self.bess_nodes}")
        if sp.iteration == HOLD_ITERATION:
            self.held[bess_node] = (sp.p_setpoint_pu, sp.q_setpoint_pu)
            self._awaited.discard(bess_node)
            return self._try_round()
        if not self.open:
            return self._reject(topic, "no period is under way")
        key, current = (sp.period, sp.iteration), (self.period, self.iteration)
        if key < current:
            return self._reject(topic, f"stale: (period, iteration) {key} is older than {current}")
        if key != current:
            return self._reject(topic, f"ahead of the round: {key} while the plant is at {current}")
        if bess_node in self._got:
            return self._reject(topic, f"duplicate setpoint for {key}")
        self.held.pop(bess_node, None)
        self._got[bess_node] = sp
        self._awaited.discard(bess_node)
        return self._try_round()

    # --- the round ---------------------------------------------------------------------------------
    def _try_round(self) -> list[Action]:
        if not self.open or self.settings.mode == NONE:
            return []
        if self._awaited:
            return []
        got = self._got
        k = self.iteration
        p = np.array([got[b].p_setpoint_pu if b in got else self.held[b][0] for b in self.bess_nodes])
        q = np.array([got[b].q_setpoint_pu if b in got else self.held[b][1] for b in self.bess_nodes])
        if self.settings.mode == CENTRALIZED:
            return self._close(1, p, q, self.plant.measure(p, q), converged=True)
        stop = self.settings.stop
        if k > 1:
            converged = all(b in self.held or stop.met(got[b].max_voltage_change_pu, got[b].primal_residual_pu)
                            for b in self.bess_nodes)
            if converged or k - 1 >= stop.max_iterations:
                assert self._last is not None
                return self._close(k - 1, *self._last, converged=converged)
        measurement = self.plant.measure(p, q)
        self._last = (p, q, measurement)
        self._new_round()
        actions = self._measurements(k, measurement)
        self.iteration = k + 1
        return actions

    def _measurements(self, k: int, measurement: PlantMeasurement) -> list[Action]:
        """The zone measurements and grid/bus_voltage of iteration ``k``."""
        t, stamp, plant = self.period, self._stamp(k), self.plant
        voltage = measurement.voltage_pu
        actions: list[Action] = []
        for z, b in enumerate(self.bess_nodes):
            idx = self._zone_index[b]
            actions.append(Send(topics.zone_measurement(b), ZoneMeasurement(
                t, k, stamp, self.settings.zone_nodes[b], voltage[self._zone_voltage_index[b]], plant.p_base[idx],
                plant.q_base[idx], float(plant.energy_puh[z]))))
        actions.append(self._bus_voltage(k, stamp, measurement))
        return actions

    def _bus_voltage(self, k: int, stamp: float, measurement: PlantMeasurement) -> Send:
        flow = measurement.flow
        return Send(topics.BUS_VOLTAGE, BusVoltage(self.period, k, stamp, self._all_nodes, measurement.voltage_pu,
                                                   flow.loss_eq13_pu, flow.loss_physical_pu,
                                                   self.plant.regulation_cost_pu(measurement.applied.p_pu)))

    def _close(self, iterations: int, p: np.ndarray, q: np.ndarray, measurement: PlantMeasurement,
               converged: bool) -> list[Action]:
        """End the period with ``measurement`` applied: advance the BESS, summarise, maybe end the case."""
        t, s, plant = self.period, self.settings, self.plant
        actions: list[Action] = []
        if s.mode != DISTRIBUTED:  # distributed sent every iteration's voltages already
            actions.append(self._bus_voltage(iterations, self._stamp(iterations), measurement))
        applied = measurement.applied
        regulation = plant.regulation_cost_pu(applied.p_pu)
        plant.advance(applied)
        v = measurement.voltage_pu
        stamp = self._stamp(iterations) + CLOSE_STAMP_S
        soc = plant.soc
        actions.append(Send(topics.PERIOD_SUMMARY, PeriodSummary(
            t, 0, stamp, iterations, measurement.flow.loss_eq13_pu, measurement.flow.loss_physical_pu, regulation,
            float(v.max()), float(v.min()), self.bess_nodes, applied.p_pu, applied.q_pu, soc)))
        for z, b in enumerate(self.bess_nodes):
            actions.append(Send(topics.battery_state(b), BatteryReading(t, stamp, b, float(soc[z]),
                                                                        float(applied.p_pu[z]))))
        self.total_iterations += iterations
        self.open, self.iteration = False, 0
        self._new_round()
        last = s.n_periods is not None and t + 1 >= s.n_periods
        actions.append(PeriodClosed(t, iterations, converged, measurement, regulation,
                                    count_outside(v, s.v_lower_pu, s.v_upper_pu), int(np.sum(applied.clipped)),
                                    tuple(sorted(self.held)), self.rejected, last))
        if last:
            self.done = True
            actions += [ClockTick(stamp), CaseComplete(t + 1, self.total_iterations)]
        return actions

    def _new_round(self) -> None:
        """Await a setpoint from every BESS that is not held."""
        self._got = {}
        self._awaited = set(self.bess_nodes) - set(self.held)

    def _reject(self, topic: str, reason: str) -> list[Action]:
        self.rejected += 1
        return [Rejected(topic, reason)]

    def _stamp(self, k: int) -> float:
        return stamp_s(self.period, k, self.settings.period_s)
