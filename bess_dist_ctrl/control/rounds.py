"""The controller side of the round protocol as ROS-free state machines (rules: :mod:`bess_msgs_py.protocol`).

:class:`ZoneRound` is one BESS zone controller around its :class:`ZoneAgent`; :class:`CentralRound`
the centralised controller around its QP. They take events (a message arrived, a deadline check, a
lifecycle change) and return actions (messages to send, rejections, reports); the ROS nodes
(:mod:`bess_dist_ctrl.ros`) and the in-process run (:mod:`bess_dist_ctrl.control.inprocess`) both
drive them. Time enters only as the ``now_s`` argument of the events (a steady clock, s), so a
deadline is an event and a test can drive one without waiting.

Zone round (the plant decides when a period ends):

- measurement ``(t, 0)``: begin the period; send multipliers ``(t, 1)``;
- measurement ``(t, k >= 1)``: dual update with the measured voltages; send multipliers ``(t, k + 1)``;
- once every neighbour's multipliers ``(t, k)`` are in: the Lagrangian minimiser, clipped into the
  BESS limits; send setpoint ``(t, k)`` carrying the figures of update ``k - 1`` (``+inf`` for ``k = 1``).
  A setpoint computed after the period's last update is speculative and simply not applied; the
  agent's local step taken with it (``ZoneAgent.compute_setpoint``) stays, and the next period starts
  from it (a warm start, like every multiplier kept);
- a neighbour silent for ``neighbour_timeout_s`` after the measurement: its last packet (or zeros)
  is used and it is not waited for again until it speaks;
- deactivate: send a hold (setpoint ``(t, 0)`` at P = Q = 0 clipped into the limits) and stop answering;
- the measurement it answered last, once more (the plant repeats a late round's opening): send again
  exactly what it sent for it, the multipliers and, if computed, the setpoint. Nothing else changes.

Faults: a zone that starts (or restarts) in the middle of a period, or whose period start was lost,
begins the period from the first measurement of it that it hears (each carries the period's data)
and answers from that round on; a lost measurement is skipped the same way. A plant silent for
``plant_timeout_s`` is reported once (:class:`PlantLost`); the zone then follows the newest
measurement it hears within ``catch_up_s`` of the first (the next one, if 0), whatever its period (a
restarted plant, or a healed partition whose backlog arrives first). A measurement keyed beyond the next
period is rejected unless its tag proved it the plant's (``authenticated``): then this zone lost
track of the plant (a partition, a backlog delivered late) and catches up with it. A neighbour
packet keyed beyond the next period is always rejected (it would be stored until its period).
A neighbour packet with a value
beyond :class:`DualBounds` is rejected, the zone's own dual iterate is kept inside them, and a
non-finite figure never leaves the zone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from bess_dist_ctrl.control.central_qp import CentralizedSolver
from bess_dist_ctrl.control.dual_ascent import StepRule, ZoneAgent, ZoneLimits, ZonePeriodData
from bess_dist_ctrl.control.problem import PeriodProblem, period_problem
from bess_msgs_py import topics
from bess_msgs_py.errors import MessageRejected
from bess_msgs_py.messages import GridState, Multipliers, PeriodOptimum, Setpoint, ZoneMeasurement
from bess_msgs_py.protocol import HOLD_ITERATION, StopRule, check_fresh
from grid_sim_node.battery import limit_setpoints
from grid_sim_node.config import SystemConfig
from grid_sim_node.feeder import Feeder
from grid_sim_node.limits import count_outside
from grid_sim_node.numbering import reduced_index
from grid_sim_node.rounds import Rejected, Send
from grid_sim_node.zones import ZoneModel

CLIP_TOL = 1e-12  # a setpoint counts as clipped when the limits moved it by more than this, p.u.
PLAUSIBLE_VOLTAGE_PU = (0.5, 1.5)  # a measured voltage outside this is not a distribution feeder's, p.u.


@dataclass(frozen=True)
class ZonePeriodReport:
    """One zone's account of a period, sent when the next one begins (or at shutdown)."""

    bess_node: int
    period: int
    converged: bool
    max_voltage_change_pu: float
    primal_residual_pu: float
    rejected_messages: int
    stats: dict[str, int]


@dataclass(frozen=True)
class NeighboursMissing:
    """Neighbours that stayed silent past the deadline; their last packets stand in."""

    bess_node: int
    period: int
    iteration: int
    missing: tuple[int, ...]


@dataclass(frozen=True)
class PlantLost:
    """No measurement from the plant for ``silent_s``: nothing this controller sends can be applied fresh."""

    bess_node: int
    period: int
    silent_s: float


@dataclass(frozen=True)
class DualBounds:
    """A box far around every optimal multiplier of the problem (``factor`` times its physical scale).

    From the Lagrangian minimiser ``P = -(p_base + theta + R^-1 nu)/c``: ``theta`` is a power, so its
    scale is the largest total injection ``P_scale`` (all loads, all PV, all BESS); ``nu`` and ``rho`` are
    voltages, ``R P_scale`` and ``X Q_scale`` with the largest path impedance; ``kappa`` enters as
    ``dT kappa`` next to ``nu``. On the 24-hour case the multipliers stay 17-120 times below these
    scales, so a box of ``factor`` (config ``control.dual_bound_factor``) times them never binds.
    """

    theta: float = math.inf
    nu: float = math.inf
    rho: float = math.inf
    kappa: float = math.inf

    @classmethod
    def from_config(cls, cfg: SystemConfig, feeder: Feeder) -> DualBounds:
        """The bounds of the feeder described by ``cfg``."""
        f = cfg.control.dual_bound_factor
        p_scale = float(np.abs(cfg.buses.p_load_peak_pu).sum() + cfg.pv_rating_pu * len(cfg.pv_nodes)
                        + cfg.bess.p_max_pu.sum())
        q_scale = float(np.abs(cfg.buses.q_load_peak_pu).sum() + cfg.bess.s_max_pu.sum())
        nu = f * float(feeder.path_resistance().max()) * p_scale
        return cls(f * p_scale, nu, f * float(feeder.path_reactance().max()) * q_scale, nu / cfg.control.period_h)


@dataclass(frozen=True)
class CentralReport:
    """One period solved by the centralised controller."""

    period: int
    status: str
    elastic: bool
    solve_ms: float
    clipped_units: int
    rejected_messages: int


def zone_period_data(model: ZoneModel, problem: PeriodProblem) -> ZonePeriodData:
    """Slice the period problem down to what one zone agent may know."""
    return ZoneLimits.of(model, problem).period_data(problem.p_base[model.nodes], problem.q_base[model.nodes],
                                                     float(problem.energy_puh[model.zone_id]))


def _fresh_stats() -> dict[str, int]:
    return {"clipped": 0, "voltage_violations": 0, "missing_neighbour_events": 0, "iterations": 0,
            "late_packets": 0, "rejected_this_period": 0, "non_finite_replaced": 0, "skipped_rounds": 0,
            "repeats_answered": 0}


@dataclass
class ZoneRound:
    """One zone controller's side of the rounds (see the module docstring)."""

    model: ZoneModel
    rule: StepRule
    limits: ZoneLimits
    bess_nodes: Sequence[int]  # every BESS node of the feeder, in zone-id order
    stop: StopRule  # only for the report: the plant decides when a period ends
    neighbour_timeout_s: float = math.inf
    active: bool = True
    bounds: DualBounds = field(default_factory=DualBounds)
    plant_timeout_s: float = math.inf
    authenticated: bool = False  # its measurements carry a verified tag from the plant (bess_msgs_py.auth)
    catch_up_s: float = 0.0  # a plant heard again after it was lost: collect this long, then follow the newest, s
    agent: ZoneAgent = field(init=False)

    def __post_init__(self) -> None:
        self.agent = ZoneAgent(self.model, self.rule)
        b = self.bounds
        self.agent.set_dual_box(b.theta, b.nu, b.rho, b.kappa)
        self.bess_node = self.model.bess_node
        self.neighbours = [self.bess_nodes[z] for z in self.model.neighbour_zones]
        self.neighbour_zone = {self.bess_nodes[z]: z for z in self.model.neighbour_zones}
        self.expected_from = {nb: self.model.remote_node_numbers_of(z) for nb, z in self.neighbour_zone.items()}
        self.zone_nodes = self.model.node_numbers
        self.period = -1
        self.waiting = 0  # iteration whose setpoint is due (neighbour packets awaited)
        self.stamp_s = 0.0
        self.wait_since_s = 0.0
        self.report = (math.inf, math.inf)  # figures of the last dual update
        self.rejected = 0
        self.stats = _fresh_stats()
        self.data: ZonePeriodData | None = None
        self._computed: tuple[int, int] | None = None
        self._packets: dict[tuple[int, int], dict[int, Multipliers]] = {}
        self._last_packet: dict[int, Multipliers] = {}
        self._silent: set[int] = set()  # neighbours that timed out: not waited for until they speak again
        self._complete_packets: set[tuple[int, tuple[int, ...]]] = set()  # (neighbour, nodes) checked complete
        self._heard_plant_s: float | None = None  # steady-clock time of the last measurement
        self.plant_lost = False
        self._answer: list[Send] = []  # what this zone sent for the measurement it answered last
        self._catch_up: tuple[float, ZoneMeasurement] | None = None  # (until, newest measurement) after a loss
        self._retuned: dict[str, object] = {}  # fields an operator changed, applied when the next period begins
        self.retuned_at: int | None = None  # the period the last change took effect in

    # --- lifecycle events --------------------------------------------------------------------------
    def activate(self) -> list:
        """Answer rounds again from the next measurement on, whatever period the plant is in by then."""
        self.active = True
        actions = [self.period_report()] if self.period >= 0 else []  # the period it stepped out of
        self._follow_new_run()
        return actions

    def deactivate(self, stamp_s: float) -> list:
        """Step out: hold the BESS at P = Q = 0 clipped into the limits of the current period."""
        self.active = False
        p, q = self.agent.limit(0.0, 0.0) if self.data is not None else (0.0, 0.0)
        return [Send(topics.setpoint(self.bess_node),
                     Setpoint(max(self.period, 0), HOLD_ITERATION, stamp_s, p, q, 0.0, 0.0))]

    # --- message events ----------------------------------------------------------------------------
    def on_measurement(self, m: ZoneMeasurement, now_s: float) -> list:
        """The plant's measurement of this zone."""
        if not self.active:
            return []
        topic = topics.zone_measurement(self.bess_node)
        if m.zone_nodes == self.zone_nodes and self.plant_lost:
            if self.catch_up_s > 0:  # what arrives first may be a backlog (a healed partition): wait for the newest
                return self._catch_up_with(m, now_s)
            self._follow_new_run()  # the plant is back, maybe restarted: follow it into its run
        try:
            if m.zone_nodes != self.zone_nodes:
                raise MessageRejected(topic, f"zone nodes {m.zone_nodes} are not this zone's {self.zone_nodes}")
            v = m.bus_voltage_pu
            if not (PLAUSIBLE_VOLTAGE_PU[0] <= v.min() and v.max() <= PLAUSIBLE_VOLTAGE_PU[1]):
                raise MessageRejected(topic, f"voltage outside the plausible {PLAUSIBLE_VOLTAGE_PU} p.u.")
            starts = m.period > self.period
            if starts and self.period >= 0 and m.period > self.period + 1 and not self.authenticated:
                raise MessageRejected(topic, f"keyed to period {m.period}, beyond the next one ({self.period + 1})")
            if not starts and (m.period, m.iteration + 1) == (self.period, self.waiting):
                self._heard_plant_s = now_s  # the plant repeats the round it waits for: answer it again
                self.stats["repeats_answered"] += 1
                return list(self._answer)
            if not starts:
                if m.iteration == 0:
                    raise MessageRejected(topic, f"stale: period {m.period} already started")
                check_fresh(topic, (m.period, m.iteration), (self.period, self.waiting))
        except MessageRejected as err:
            return self._reject(err)
        self._heard_plant_s = now_s
        actions: list = []
        if starts:  # a period start; or, if its start was lost (or this zone just came up), any of its rounds
            if self.period >= 0:
                actions.append(self.period_report())
            self._begin_period(m)
            if m.iteration > 0:
                self.stats["skipped_rounds"] += m.iteration
        elif self._computed is None or self._computed[0] != self.period:
            self.stats["skipped_rounds"] += 1  # no minimiser of this period yet: nothing to update, go on
        else:
            if m.iteration > self.waiting:  # a measurement was lost on the way: go on from this one
                self.stats["skipped_rounds"] += m.iteration - self.waiting
            self.report = self.agent.update(m.bus_voltage_pu)
            self.stats["iterations"] = m.iteration
            self.stats["voltage_violations"] += count_outside(m.bus_voltage_pu, self.limits.v_lower,
                                                              self.limits.v_upper)
        nxt = m.iteration + 1
        self.waiting = nxt
        self.stamp_s = m.stamp_s
        self.wait_since_s = now_s
        values = self.agent.boundary_multipliers()
        self._answer = [Send(topics.multipliers(self.bess_node),
                             Multipliers(self.period, nxt, self.stamp_s, self.model.boundary_node_numbers,
                                         values[0], values[1]))]
        return actions + self._answer + self._try_compute()

    def on_multipliers(self, neighbour: int, mm: Multipliers, now_s: float) -> list:
        """A neighbour zone's boundary multipliers."""
        topic = topics.multipliers(neighbour)
        try:
            if neighbour not in self.expected_from:
                raise MessageRejected(topic, f"BESS {neighbour} is not a neighbour of zone {self.bess_node}")
            nodes = tuple(mm.boundary_nodes)
            if (neighbour, nodes) not in self._complete_packets:
                lacking = self.expected_from[neighbour] - set(nodes)
                if lacking:
                    raise MessageRejected(topic, f"lacks boundary nodes {sorted(lacking)} adjacent to this zone")
                self._complete_packets.add((neighbour, nodes))
            nu_bound, rho_bound = self.bounds.nu + self.limits.period_h * self.bounds.kappa, self.bounds.rho
            # written as "not within" so that a NaN (every comparison with it false) is refused here too, not only
            # by the message decode: a caller in the same process hands the machine objects, not checked bytes
            if not (all(abs(v) <= nu_bound for v in mm.nu_effective.tolist())
                    and all(abs(v) <= rho_bound for v in mm.rho.tolist())):
                raise MessageRejected(topic, "multipliers beyond the bounds of the problem or not numbers "
                                      f"(|nu - dT kappa| <= {nu_bound:.3g}, |rho| <= {rho_bound:.3g})")
            if self.period >= 0 and mm.period > self.period + 1:  # stored until its period: keep that bounded
                raise MessageRejected(topic, f"keyed to period {mm.period}, beyond the next one ({self.period + 1})")
            if mm.iteration > self.stop.max_iterations + 1:
                raise MessageRejected(topic, f"keyed to iteration {mm.iteration}, beyond the cap of a period "
                                      f"({self.stop.max_iterations})")
            if (mm.period, mm.iteration) < (self.period, self.waiting):
                # a speculative packet of a period that has ended, or a repeat of a round this zone has left:
                # late, not wrong (it carried nothing out of bounds)
                self.stats["late_packets"] += 1
                return []
        except MessageRejected as err:
            return self._reject(err)
        self._silent.discard(neighbour)
        self._packets.setdefault((mm.period, mm.iteration), {})[neighbour] = mm
        self._last_packet[neighbour] = mm
        return self._try_compute() if self.active else []

    def on_tick(self, now_s: float) -> list:
        """Deadline checks: the plant's watchdog, and neighbours silent for ``neighbour_timeout_s`` since the
        measurement are passed over."""
        if self._catch_up is not None and now_s >= self._catch_up[0]:
            newest = self._catch_up[1]
            self._follow_new_run()
            return self.on_measurement(newest, now_s)
        if not self.active or self.period < 0:
            return []
        heard = self._heard_plant_s
        if not self.plant_lost and heard is not None and now_s - heard > self.plant_timeout_s:
            self.plant_lost = True
            return [PlantLost(self.bess_node, self.period, now_s - heard)]
        if self._computed == (self.period, self.waiting) or self.plant_lost:
            return []
        if now_s - self.wait_since_s <= self.neighbour_timeout_s:
            return []
        got = self._packets.get((self.period, self.waiting), {})
        missing = tuple(nb for nb in self.neighbours if nb not in got)
        self._silent.update(missing)
        self.stats["missing_neighbour_events"] += 1
        return [NeighboursMissing(self.bess_node, self.period, self.waiting, missing),
                *self._try_compute(force=True)]

    # --- reports -----------------------------------------------------------------------------------
    def period_report(self) -> ZonePeriodReport:
        """The account of the current period so far."""
        return ZonePeriodReport(self.bess_node, self.period, self.stop.met(*self.report), self.report[0],
                                self.report[1], self.rejected, dict(self.stats))

    # --- internals ---------------------------------------------------------------------------------
    def _follow_new_run(self) -> None:
        """Forget the round state of the lost plant's run (the multipliers stay: a warm start)."""
        self.period, self.waiting, self._computed = -1, 0, None
        self._packets, self._silent, self._answer = {}, set(), []
        self.plant_lost, self._catch_up = False, None

    def _catch_up_with(self, m: ZoneMeasurement, now_s: float) -> list:
        """The plant is heard again after it was lost: keep the newest measurement of the next ``catch_up_s``
        (on_tick then follows it), so a backlog delivered after a partition is skipped, not replayed."""
        if self._catch_up is None:
            self._catch_up = (now_s + self.catch_up_s, m)
        elif (m.period, m.iteration) > (self._catch_up[1].period, self._catch_up[1].iteration):
            self._catch_up = (self._catch_up[0], m)
        return []

    def retune(self, cfg: SystemConfig, neighbour_timeout_s: float | None = None,
               plant_timeout_s: float | None = None) -> None:
        """Use the live parameters of ``cfg`` (voltage band, SoC weight, stop rule; ``config.LIVE_PARAMETERS``)
        and any timeout given from the next period on (an operator's change)."""
        self._retuned = {"limits": ZoneLimits.from_config(self.model, cfg), "stop": cfg.control.stop_rule,
                         "neighbour_timeout_s": self.neighbour_timeout_s if neighbour_timeout_s is None
                         else neighbour_timeout_s,
                         "plant_timeout_s": self.plant_timeout_s if plant_timeout_s is None else plant_timeout_s}

    def _begin_period(self, m: ZoneMeasurement) -> None:
        if self._retuned:  # an operator's change takes effect at a period boundary
            for name, value in self._retuned.items():
                setattr(self, name, value)
            self._retuned, self.retuned_at = {}, m.period
        self.data = self.limits.period_data(m.p_base_pu, m.q_base_pu, m.energy_puh)
        self.agent.begin_period(self.data)
        self.period = m.period
        self.report = (math.inf, math.inf)
        self.stats = _fresh_stats()
        self._packets = {key: v for key, v in self._packets.items() if key[0] >= m.period}

    def _try_compute(self, force: bool = False) -> list:
        key = (self.period, self.waiting)
        if self.period < 0 or self.waiting == 0 or self._computed == key:
            return []
        got = self._packets.get(key, {})
        if not force and any(nb not in got and nb not in self._silent for nb in self.neighbours):
            return []
        packets = {}
        for nb in self.neighbours:
            mm = got.get(nb) or self._last_packet.get(nb)
            if mm is None:  # never heard of: zero multipliers at its boundary
                nodes = sorted(self.expected_from[nb])
                packets[self.neighbour_zone[nb]] = (nodes, np.zeros((2, len(nodes))))
            else:
                packets[self.neighbour_zone[nb]] = mm.packet()
        it = self.agent.compute_setpoint(self.agent.remote_from_packets(packets))
        raw_p, raw_q = it.p_pu[self.model.bess_local], it.q_pu[self.model.bess_local]
        p, q = self.agent.limit(it.p_setpoint_pu, it.q_setpoint_pu)  # belt and braces: never out of limits
        if not (math.isfinite(raw_p) and math.isfinite(raw_q)):
            self.stats["non_finite_replaced"] += 1
        elif abs(p - raw_p) > CLIP_TOL or abs(q - raw_q) > CLIP_TOL:
            self.stats["clipped"] += 1
        self._packets.pop(key, None)
        self._computed = key  # ``waiting`` stays until the measurement of this round arrives
        figures = tuple(x if not math.isnan(x) else math.inf for x in self.report)  # NaN never leaves: "not yet"
        send = Send(topics.setpoint(self.bess_node), Setpoint(self.period, self.waiting, self.stamp_s, p, q, *figures))
        self._answer = [*self._answer[:1], send]
        return [send]

    def _reject(self, err: MessageRejected) -> list:
        self.rejected += 1
        self.stats["rejected_this_period"] += 1
        return [Rejected(err.topic, err.reason)]


class CentralRound:
    """The centralised controller's side: one exact QP per period, setpoints ``(t, 1)`` within the limits.

    ``reference``: the same solve, answered as ``central/period_optimum (t, 0)`` instead of setpoints; it
    moves no battery and only measures how far the controllers in charge end from the optimum."""

    def __init__(self, cfg: SystemConfig, feeder: Feeder, reference: bool = False) -> None:
        self.cfg = cfg
        self.reference = reference
        self.bess_nodes = list(cfg.bess.nodes)
        self.solver = CentralizedSolver(feeder, reduced_index(cfg.bess.nodes), cfg.soc_weight_k, cfg.control.period_h)
        self.state_nodes = list(range(2, cfg.buses.n_nodes + 1))
        self.active = True
        self.last_period = -1
        self.rejected = 0
        self.plant_timeout_s = math.inf
        self.plant_lost = False
        self._heard_plant_s: float | None = None
        self._answer: list = []  # the setpoints sent for the last period solved
        self.repeats_answered = 0
        self.feeder = feeder
        self._retuned: SystemConfig | None = None  # an operator's change, applied at the next period
        self.retuned_at: int | None = None

    def activate(self) -> list:
        """Answer periods again."""
        self.active = True
        return []

    def retune(self, cfg: SystemConfig) -> None:
        """Solve with ``cfg`` (voltage band, SoC weight changed live) from the next period on."""
        self._retuned = cfg

    def on_tick(self, now_s: float) -> list:
        """The plant's watchdog: report a plant silent for ``plant_timeout_s`` once, then follow the next
        period it sends, whatever its number (a restarted plant)."""
        heard = self._heard_plant_s
        if not self.active or self.plant_lost or heard is None or now_s - heard <= self.plant_timeout_s:
            return []
        self.plant_lost = True
        self.last_period = -1
        return [PlantLost(0, -1, now_s - heard)]

    def deactivate(self, stamp_s: float) -> list:
        """Hold every BESS at P = Q = 0 (always within the limits) and stop answering; a reference holds
        nothing (it commands nothing)."""
        self.active = False
        if self.reference:
            return []
        return [Send(topics.setpoint(b), Setpoint(max(self.last_period, 0), HOLD_ITERATION, stamp_s, 0.0, 0.0,
                                                  0.0, 0.0)) for b in self.bess_nodes]

    def on_state(self, st: GridState, now_s: float = 0.0) -> list:
        """The plant's full state of a period: solve and answer every BESS."""
        if not self.active:
            return []
        self._heard_plant_s, self.plant_lost = now_s, False
        if st.state_nodes != self.state_nodes or st.bess_nodes != self.bess_nodes:
            return self._reject("node or BESS list differs from the configuration")
        if st.period == self.last_period and st.period >= 0:  # the plant repeats a late period: answer again
            self.repeats_answered += 1
            return list(self._answer)
        if st.period < self.last_period:
            return self._reject(f"stale: period {st.period} already solved")
        if self._retuned is not None:  # an operator's change takes effect at a period boundary
            self.cfg, self._retuned, self.retuned_at = self._retuned, None, st.period
            self.solver = CentralizedSolver(self.feeder, reduced_index(self.cfg.bess.nodes), self.cfg.soc_weight_k,
                                            self.cfg.control.period_h)
        cfg = self.cfg
        sol = self.solver.solve(period_problem(cfg, st.p_base_pu, st.q_base_pu, st.energy_puh))
        lim = limit_setpoints(cfg.bess, st.energy_puh, sol.p_pu, sol.q_pu, cfg.control.period_h)
        self.last_period = st.period
        if self.reference:
            self._answer = [Send(topics.PERIOD_OPTIMUM, PeriodOptimum(st.period, 0, st.stamp_s, self.bess_nodes,
                                                                      lim.p_pu, lim.q_pu))]
        else:
            self._answer = [Send(topics.setpoint(b), Setpoint(st.period, 1, st.stamp_s, float(lim.p_pu[z]),
                                                              float(lim.q_pu[z]), 0.0, 0.0))
                            for z, b in enumerate(self.bess_nodes)]
        actions: list = list(self._answer)
        actions.append(CentralReport(st.period, sol.status, sol.elastic, sol.solve_ms, int(lim.clipped.sum()),
                                     self.rejected))
        return actions

    def _reject(self, reason: str) -> list:
        self.rejected += 1
        return [Rejected(topics.GRID_STATE, reason)]
