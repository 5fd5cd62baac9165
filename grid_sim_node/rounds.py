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

Faults: every round has a deadline (``round_deadline_s`` on the steady clock, passed in as ``now_s``
of the events). At the deadline the round closes with what it has: a BESS whose setpoint is missing
goes to *fallback*, the inverter's own volt-var (IEEE 1547-2018) from its node voltage with P = 0,
and is not waited for again until its controller speaks: a setpoint of the round under way takes
it back at once, a late one of this period or the one before from the next round on. A hold (a setpoint keyed
``(t, 0)``, P = Q = 0 through the limits) leaves its BESS at that setpoint and counts its controller
as converged until it sends a regular setpoint again; a hold keyed to another period or with other
values is rejected, and so is a setpoint beyond the converter ratings.

Real time: with ``period_budget_s`` finite (a real-time factor F: ``period_s / F`` of the steady
clock), a period that has not closed when its time is up closes then: the last round applied stands
(not converged), or, if none was, this round's setpoints with the BESS still awaited in fallback.

Loss: a round still waiting ``resend_after_s`` after it opened (and again every ``resend_after_s``
until its deadline) sends the messages that opened it once more, unchanged (same key, same values).
Every controller answers a repeated message with what it sent for it before, so a lost measurement,
multiplier packet or setpoint costs one resend interval instead of a deadline and a fallback, and
the iterates stay those of a loss-free run. A repeat is idempotent: no state changes on either side.

Optimality: with ``publish_state`` the plant sends ``grid/state (t, 0)`` in every mode; a centralised
controller in its reference role answers with the period's exact optimum (``central/period_optimum``).
If it arrives while period ``t`` is under way, the summary of ``t`` carries that optimum's objective and
the applied setpoints' excess over it, both evaluated on the plant's own model (an optimum that arrives
later is counted and leaves the summary without them). It never changes what is applied.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from bess_msgs_py import topics
from bess_msgs_py.errors import ProtocolError
from bess_msgs_py.messages import (
    BatteryReading,
    BusVoltage,
    GridState,
    PeriodOptimum,
    PeriodSummary,
    Setpoint,
    ZoneMeasurement,
)
from bess_msgs_py.protocol import CLOSE_STAMP_S, FALLBACK, HELD, HOLD_ITERATION, OPTIMISED, StopRule, stamp_s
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
    bess_mode: tuple[int, ...]  # per BESS: protocol.OPTIMISED, FALLBACK (in any round) or HELD at the close
    rejected_messages: int  # messages rejected so far in the case
    last: bool  # the case is complete
    objective_gap_pu: float | None = None  # excess over the period's centralised optimum, if one arrived


@dataclass(frozen=True)
class DeadlineMissed:
    """Round ``(period, iteration)`` closed at its deadline without these BESS's setpoints (now in fallback)."""

    period: int
    iteration: int
    bess_nodes: tuple[int, ...]


@dataclass(frozen=True)
class CaseComplete:
    """The last period has closed."""

    periods: int
    total_iterations: int


Action = Send | ClockTick | Rejected | PeriodClosed | DeadlineMissed | CaseComplete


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
    round_deadline_s: float = math.inf  # steady-clock wait for a round's setpoints before fallback, s
    resend_after_s: float = math.inf  # steady-clock wait before a late round's opening messages go out again, s
    period_budget_s: float = math.inf  # steady-clock length of a period (real-time pacing), s: then it closes
    # send grid/state at every period's start in every mode (a centralised controller in its reference role
    # answers with the period's optimum, central/period_optimum, for the summary's gap)
    publish_state: bool = False
    # K of eq. (23) the summary's regulation cost uses (an operator may change it live, as the controllers'); None:
    # the plant's own configuration
    soc_weight_k: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in PLANT_MODES:
            raise ProtocolError(f"plant mode {self.mode!r} unknown; expected one of {PLANT_MODES}")
        if not (self.resend_after_s > 0.0 and self.round_deadline_s > 0.0 and self.period_budget_s > 0.0):
            raise ProtocolError(f"resend_after_s {self.resend_after_s}, round_deadline_s {self.round_deadline_s} and "
                                f"period_budget_s {self.period_budget_s} must be positive")

    def with_live(self, cfg: SystemConfig, **seconds: float) -> PlantRoundSettings:
        """These settings with the live parameters of ``cfg`` (voltage band, SoC weight, stop rule; see
        ``config.LIVE_PARAMETERS``) and any deadline given in ``seconds`` (``round_deadline_s``,
        ``resend_after_s``): what :meth:`PlantRound.retune` takes after an operator's change."""
        return replace(self, v_lower_pu=cfg.v_lower_pu, v_upper_pu=cfg.v_upper_pu, soc_weight_k=cfg.soc_weight_k,
                       stop=cfg.control.stop_rule, **seconds)

    @classmethod
    def from_config(cls, cfg: SystemConfig, mode: str, n_periods: int | None,
                    round_deadline_s: float = math.inf, resend_after_s: float = math.inf,
                    real_time_factor: float = 0.0, publish_state: bool = False) -> PlantRoundSettings:
        """The settings of a feeder described by ``cfg``; ``real_time_factor`` F > 0: a period lasts
        ``period_s / F`` of the steady clock (0: lock-step, as fast as the rounds go)."""
        budget = cfg.control.period_s / real_time_factor if real_time_factor > 0 else math.inf
        return cls(mode, tuple(cfg.bess.nodes), zone_node_numbers(cfg), cfg.buses.n_nodes, cfg.control.stop_rule,
                   cfg.control.period_s, n_periods, cfg.v_lower_pu, cfg.v_upper_pu, round_deadline_s, resend_after_s,
                   budget, publish_state, cfg.soc_weight_k)


class PlantRound:
    """The plant's side of the rounds of one feeder (see the module docstring)."""

    def __init__(self, plant: Plant, settings: PlantRoundSettings,
                 injections: Callable[[int], tuple[np.ndarray, np.ndarray]]) -> None:
        self.plant = plant
        self.settings = settings
        self.injections = injections
        self.bess_nodes = list(settings.bess_nodes)
        self._unit = {b: z for z, b in enumerate(self.bess_nodes)}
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
        self.fallback: set[int] = set()  # BESS whose controller missed a deadline: volt-var, not waited for
        self._rejoining: set[int] = set()  # fallback BESS whose controller spoke late: awaited from the next round
        self._fell_back: set[int] = set()  # BESS in fallback in any round of the period under way
        self._got: dict[int, Setpoint] = {}
        self._awaited: set[int] = set()  # BESS whose setpoint for the current round is still due
        self._opened_s = 0.0  # steady-clock time the current round opened
        self.period_opened_s = 0.0  # steady-clock time the current period began
        self._opening: list[Send] = []  # the messages that opened the current round (repeated while it is late)
        self._repeats = 0  # repeats of the current round's opening so far
        self.resent_rounds = 0  # rounds of the case whose opening went out more than once
        self._retuned: PlantRoundSettings | None = None  # settings an operator changed, from the next period
        self.retuned_at: int | None = None  # the period the last change took effect in
        self.duplicates = 0  # setpoints that arrived again, identical: ignored (not rejections)
        self.late = 0  # setpoints of a round that had moved on when they arrived: ignored (not rejections)
        self._voltage = np.ones(settings.n_nodes)  # the last measured node voltages (fallback's input)
        self._optimum: PeriodOptimum | None = None  # the centralised optimum of the period under way
        self.late_optima = 0  # optima that arrived after their period closed (its summary has no gap)
        self._last: PlantMeasurement | None = None  # of the last round applied

    # --- events ------------------------------------------------------------------------------------
    def begin_period(self, now_s: float = 0.0) -> list[Action]:
        """Start the next period: set PV and load, send what the controllers of the mode need."""
        if self.open or self.done:
            raise ProtocolError("begin_period while a period is under way or after the case is complete")
        t = self.period + 1
        if self._retuned is not None:  # an operator's change takes effect at a period boundary
            self.settings, self._retuned, self.retuned_at = self._retuned, None, t
            if self.settings.soc_weight_k is not None:
                self.plant.soc_weight_k = self.settings.soc_weight_k
        self.period, self.open, self._last, self._optimum = t, True, None, None
        self.period_opened_s = now_s
        self.fallback -= self._rejoining  # controllers that spoke since the last round: awaited from the start
        self._rejoining.clear()
        self._fell_back = set(self.fallback)
        self.plant.set_operating_point(*self.injections(t))
        stamp = self._stamp(0)
        actions: list[Action] = [ClockTick(stamp)]
        zeros = np.zeros(len(self.bess_nodes))
        mode = self.settings.mode
        state = Send(topics.GRID_STATE, GridState(t, 0, stamp, self._state_nodes, self.plant.p_base,
                                                  self.plant.q_base, self.bess_nodes, self.plant.energy_puh.copy()))
        if mode != CENTRALIZED and self.settings.publish_state:
            actions.append(state)  # for a reference optimum only: not repeated with a late round's opening
        if mode == CENTRALIZED:
            self.iteration = 1
            self._new_round(now_s)
            self._opening = [state]
            actions += self._opening
            actions += self._try_round(now_s)
        elif mode == DISTRIBUTED:
            self.iteration = 1
            measurement = self.plant.measure(zeros, zeros)
            self._voltage = measurement.voltage_pu
            self._new_round(now_s)
            actions += self._measurements(0, measurement)
            actions += self._try_round(now_s)
        else:
            actions += self._close(0, self.plant.measure(zeros, zeros), converged=True)
        return actions

    def retune(self, settings: PlantRoundSettings) -> None:
        """Use ``settings`` (voltage band, SoC weight, stop rule, deadlines changed live) from the next period on."""
        if settings.mode != self.settings.mode or settings.bess_nodes != self.settings.bess_nodes:
            raise ProtocolError("retune: the mode and the BESS of a running feeder cannot change")
        self._retuned = settings

    def on_setpoint(self, bess_node: int, sp: Setpoint, now_s: float = 0.0) -> list[Action]:
        """A setpoint for ``bess_node`` arrived (already decoded and validated as a message)."""
        topic = topics.setpoint(bess_node)
        if bess_node not in self._zone_index:
            return self._reject(topic, f"BESS {bess_node} is not one of this feeder's {self.bess_nodes}")
        if sp.iteration == HOLD_ITERATION:
            return self._on_hold(bess_node, sp, now_s)
        unit = self._unit[bess_node]
        if not self.plant.within_ratings(sp.p_setpoint_pu, sp.q_setpoint_pu, unit):
            return self._reject(topic, f"beyond the converter ratings: P={sp.p_setpoint_pu:g}, Q={sp.q_setpoint_pu:g}")
        key, current = (sp.period, sp.iteration), (self.period, self.iteration)
        if (bess_node in self.fallback and self.period - 1 <= sp.period <= self.period
                and (key < current or not self.open)):
            # its controller is back, a round late (or the period it answered closed without it: when every
            # BESS is in fallback a period awaits nobody): awaited again from the next round on
            self._rejoining.add(bess_node)
            return []
        if not self.open:
            return self._reject(topic, "no period is under way")
        if key < current:
            self.late += 1  # an answer to a repeat, or delayed on the way: the round has moved on; not wrong
            return []
        if key != current:
            return self._reject(topic, f"ahead of the round: {key} while the plant is at {current}")
        if bess_node in self._got:
            if sp == self._got[bess_node]:  # the answer to a repeat, or the network's duplicate: nothing new
                self.duplicates += 1
                return []
            return self._reject(topic, f"a second, different setpoint for {key}")
        self.held.pop(bess_node, None)
        self.fallback.discard(bess_node)
        self._got[bess_node] = sp
        self._awaited.discard(bess_node)
        return self._try_round(now_s)

    def on_optimum(self, optimum: PeriodOptimum) -> list[Action]:
        """The centralised optimum of a period arrived: kept for the period's summary if that period is
        still under way (a late one is counted; it changes nothing that was applied)."""
        if optimum.bess_nodes != self.bess_nodes:
            return self._reject(topics.PERIOD_OPTIMUM, f"BESS {optimum.bess_nodes}, expected {self.bess_nodes}")
        if self.open and optimum.period == self.period:
            self._optimum = optimum
        elif optimum.period <= self.period:
            self.late_optima += 1
        else:
            return self._reject(topics.PERIOD_OPTIMUM, f"period {optimum.period} ahead of the plant's {self.period}")
        return []

    def on_tick(self, now_s: float) -> list[Action]:
        """Deadline check: a round open longer than ``round_deadline_s`` closes with what it has; before that,
        every ``resend_after_s`` its opening messages go out again."""
        if self.open and now_s - self.period_opened_s >= self.settings.period_budget_s:
            return self._close_on_time()
        if not self.open or not self._awaited:
            return []
        waited = now_s - self._opened_s
        if waited <= self.settings.round_deadline_s:
            if waited < (self._repeats + 1) * self.settings.resend_after_s:
                return []
            self._repeats += 1
            self.resent_rounds += self._repeats == 1
            return list(self._opening)
        missed = tuple(sorted(self._awaited))
        self.fallback.update(missed)
        self._fell_back.update(missed)
        self._awaited.clear()
        return [DeadlineMissed(self.period, self.iteration, missed), *self._try_round(now_s)]

    def _on_hold(self, bess_node: int, sp: Setpoint, now_s: float) -> list[Action]:
        """A controller stepped out; its hold is what it may leave: P = Q = 0 through the limits, this period."""
        topic = topics.setpoint(bess_node)
        unit = self._unit[bess_node]
        safe = self.plant.safe()
        p_ok = abs(sp.p_setpoint_pu - safe.p_pu[unit]) <= 1e-9 or abs(sp.p_setpoint_pu) <= 1e-12
        if not p_ok or abs(sp.q_setpoint_pu) > 1e-12:
            return self._reject(topic, f"hold with P={sp.p_setpoint_pu:g}, Q={sp.q_setpoint_pu:g}: a controller "
                                f"stepping out leaves P = Q = 0 within the limits")
        if not max(self.period - 1, 0) <= sp.period <= max(self.period, 0):  # this period or the one before
            return self._reject(topic, f"hold keyed to period {sp.period} while the plant is at {self.period}")
        self.held[bess_node] = (sp.p_setpoint_pu, sp.q_setpoint_pu)
        self._awaited.discard(bess_node)
        return self._try_round(now_s)

    def _close_on_time(self) -> list[Action]:
        """Real-time pacing: the period's time is up. The setpoints of the last round applied stand
        (not converged); if no round was applied yet, the BESS still awaited go to fallback."""
        if self._last is not None and self.settings.mode == DISTRIBUTED:
            return self._close(self.iteration - 1, self._last, converged=False)
        missed = tuple(sorted(self._awaited))
        self.fallback.update(missed)
        self._fell_back.update(missed)
        self._awaited.clear()
        p, q = self._round_setpoints()
        done = self.iteration - 1 if self.settings.mode == DISTRIBUTED else 1
        actions: list[Action] = [DeadlineMissed(self.period, self.iteration, missed)] if missed else []
        return actions + self._close(done, self.plant.measure(p, q), converged=False)

    # --- the round ---------------------------------------------------------------------------------
    def _try_round(self, now_s: float) -> list[Action]:
        if not self.open or self.settings.mode == NONE or self._awaited:
            return []
        got, k = self._got, self.iteration
        p, q = self._round_setpoints()
        if self.settings.mode == CENTRALIZED:
            return self._close(1, self.plant.measure(p, q), converged=not self.fallback)
        stop = self.settings.stop
        if k > 1:
            converged = all(b not in got or stop.met(got[b].max_voltage_change_pu, got[b].primal_residual_pu)
                            for b in self.bess_nodes)
            if converged or k - 1 >= stop.max_iterations:
                assert self._last is not None
                return self._close(k - 1, self._last, converged=converged)
        measurement = self.plant.measure(p, q)
        self._last = measurement
        self._voltage = measurement.voltage_pu
        actions = self._measurements(k, measurement)
        self.iteration = k + 1
        self._new_round(now_s)
        return actions + self._try_round(now_s)

    def _round_setpoints(self) -> tuple[np.ndarray, np.ndarray]:
        """This round's P and Q per BESS: its controller's setpoint, its hold, or its local fallback."""
        got, held = self._got, self.held
        fallback = self.plant.fallback(self._voltage) if self.fallback else None
        p = np.empty(len(self.bess_nodes))
        q = np.empty(len(self.bess_nodes))
        for z, b in enumerate(self.bess_nodes):
            if b in got:
                p[z], q[z] = got[b].p_setpoint_pu, got[b].q_setpoint_pu
            elif b in held:
                p[z], q[z] = held[b]
            else:
                p[z], q[z] = fallback.p_pu[z], fallback.q_pu[z]
        return p, q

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
        self._opening = actions[:]  # what a late round repeats (not grid/bus_voltage: nobody answers it)
        actions.append(self._bus_voltage(k, stamp, measurement))
        return actions

    def _bus_voltage(self, k: int, stamp: float, measurement: PlantMeasurement) -> Send:
        flow = measurement.flow
        return Send(topics.BUS_VOLTAGE, BusVoltage(self.period, k, stamp, self._all_nodes, measurement.voltage_pu,
                                                   flow.loss_eq13_pu, flow.loss_physical_pu,
                                                   self.plant.regulation_cost_pu(measurement.applied.p_pu)))

    def _close(self, iterations: int, measurement: PlantMeasurement, converged: bool) -> list[Action]:
        """End the period with ``measurement`` applied: advance the BESS, summarise, maybe end the case."""
        t, s, plant = self.period, self.settings, self.plant
        actions: list[Action] = []
        if s.mode != DISTRIBUTED:  # distributed sent every iteration's voltages already
            actions.append(self._bus_voltage(iterations, self._stamp(iterations), measurement))
        applied = measurement.applied
        regulation = plant.regulation_cost_pu(applied.p_pu)
        optimum_objective = gap = None
        if self._optimum is not None:  # evaluated like the applied setpoints: same model, limits, period
            optimum_objective = plant.objective_pu(plant.measure(self._optimum.p_optimum_pu,
                                                                 self._optimum.q_optimum_pu))
            gap = plant.objective_pu(measurement) - optimum_objective
        plant.advance(applied)
        v = measurement.voltage_pu
        self._voltage = v
        stamp = self._stamp(iterations) + CLOSE_STAMP_S
        soc = plant.soc
        modes = tuple(HELD if b in self.held else FALLBACK if b in self._fell_back else OPTIMISED
                      for b in self.bess_nodes)
        actions.append(Send(topics.PERIOD_SUMMARY, PeriodSummary(
            t, 0, stamp, iterations, measurement.flow.loss_eq13_pu, measurement.flow.loss_physical_pu, regulation,
            float(v.max()), float(v.min()), self.bess_nodes, applied.p_pu, applied.q_pu, soc,
            np.array(modes, dtype=float), converged, optimum_objective, gap)))
        for z, b in enumerate(self.bess_nodes):
            actions.append(Send(topics.battery_state(b), BatteryReading(t, stamp, b, float(soc[z]),
                                                                        float(applied.p_pu[z]))))
        self.total_iterations += iterations
        self.open, self.iteration = False, 0
        self._got, self._awaited = {}, set()
        last = s.n_periods is not None and t + 1 >= s.n_periods
        actions.append(PeriodClosed(t, iterations, converged, measurement, regulation,
                                    count_outside(v, s.v_lower_pu, s.v_upper_pu), int(np.sum(applied.clipped)),
                                    tuple(sorted(self.held)), modes, self.rejected, last, gap))
        if last:
            self.done = True
            actions += [ClockTick(stamp), CaseComplete(t + 1, self.total_iterations)]
        return actions

    def _new_round(self, now_s: float) -> None:
        """Await a setpoint from every BESS that is neither held nor in fallback (a late speaker rejoins)."""
        self.fallback -= self._rejoining
        self._rejoining.clear()
        self._got = {}
        self._awaited = set(self.bess_nodes) - set(self.held) - self.fallback
        self._opened_s = now_s
        self._repeats = 0

    def _reject(self, topic: str, reason: str) -> list[Action]:
        self.rejected += 1
        return [Rejected(topic, reason)]

    def _stamp(self, k: int) -> float:
        return stamp_s(self.period, k, self.settings.period_s)
