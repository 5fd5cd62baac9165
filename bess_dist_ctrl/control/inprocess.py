"""A whole feeder in one process: the plant's and the controllers' round machines wired by topic.

The same :class:`~grid_sim_node.rounds.PlantRound`, :class:`~bess_dist_ctrl.control.rounds.ZoneRound`
and :class:`~bess_dist_ctrl.control.rounds.CentralRound` that the ROS nodes run, with every message
handed over in memory (first in, first out) instead of over DDS. The machines wait for every input of
a round key, so the order of delivery does not change the result: a ROS run reproduces this one.

Modes: ``none`` (no BESS action), ``centralized`` (exact QP), ``distributed`` (zone agents, accelerated
step rule) and ``paper_exact`` (zone agents, the paper's plain step rule).
"""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from bess_dist_ctrl.control.dual_ascent import ACCELERATED, PAPER_EXACT, StepRule, ZoneAgent, ZoneLimits
from bess_dist_ctrl.control.rounds import CentralReport, CentralRound, DualBounds, ZoneRound
from bess_msgs_py import topics
from bess_msgs_py.errors import ConfigError, ProtocolError
from bess_msgs_py.messages import BusVoltage, Setpoint
from grid_sim_node.choices import CENTRALIZED, DAY, STATIC, STUDY_MODES, ZONE_MODES, plant_mode
from grid_sim_node.choices import PAPER_EXACT as PAPER_EXACT_MODE
from grid_sim_node.config import SystemConfig, retuned
from grid_sim_node.feeder import Feeder
from grid_sim_node.plant import Plant, PlantMeasurement
from grid_sim_node.rounds import PeriodClosed, PlantRound, PlantRoundSettings, Rejected, Send
from grid_sim_node.scenario import case_injections
from grid_sim_node.zones import build_zone_models

if TYPE_CHECKING:
    from bess_dist_ctrl.control.batched import BatchedRunner


def step_rule(cfg: SystemConfig, mode: str) -> StepRule:
    """The step rule of a zone mode (``distributed`` or ``paper_exact``), from the configuration."""
    c = cfg.control
    return StepRule(mode=PAPER_EXACT if mode == PAPER_EXACT_MODE else ACCELERATED, scale=c.step_scale,
                    voltage_scale=c.voltage_step_scale,
                    momentum_across_periods=c.momentum_across_periods, local_step=c.local_step,
                    paper_theta=c.paper_step_theta, paper_eta=c.paper_step_eta,
                    paper_mu=c.paper_step_mu, paper_kappa=c.paper_step_kappa,
                    divergence_residual_pu=c.divergence_residual_pu)


def zone_rounds(cfg: SystemConfig, feeder: Feeder, mode: str) -> list[ZoneRound]:
    """One zone round machine per BESS of ``cfg``, in zone-id order."""
    rule = step_rule(cfg, mode)
    bounds = DualBounds.from_config(cfg, feeder)
    return [ZoneRound(model, rule, ZoneLimits.from_config(model, cfg), cfg.bess.nodes, cfg.control.stop_rule,
                      bounds=bounds) for model in build_zone_models(cfg, feeder)]


def neighbour_packets(agents: list[ZoneAgent]) -> dict[int, tuple[list[int], np.ndarray]]:
    """Every agent's boundary packet, keyed by zone id: (boundary node numbers, values (2, nb))."""
    return {a.model.zone_id: (a.model.boundary_node_numbers, a.boundary_multipliers()) for a in agents}


@dataclass(frozen=True)
class IterationRecord:
    """One iteration as a study or bag records it."""

    iteration: int
    v_max_pu: float
    v_min_pu: float
    loss_eq13_pu: float
    p_setpoint_pu: np.ndarray
    q_setpoint_pu: np.ndarray
    max_voltage_change_pu: float
    primal_residual_pu: float


@dataclass
class PeriodOutcome:
    """One control period of one mode, after the last iteration."""

    p_pu: np.ndarray
    q_pu: np.ndarray
    measurement: PlantMeasurement
    iterations: int
    converged: bool
    regulation_cost_pu: float
    solve_ms: float = 0.0
    history: list[IterationRecord] = field(default_factory=list)
    objective_gap_pu: float | None = None  # excess over the centralised optimum (a reference run), p.u.

    @property
    def loss_eq13_pu(self) -> float:
        return self.measurement.flow.loss_eq13_pu

    @property
    def total_cost_pu(self) -> float:
        return self.loss_eq13_pu + self.regulation_cost_pu


class ModeRunner:
    """One mode of one feeder in process, period by period: the plant round and the controllers' rounds."""

    def __init__(self, cfg: SystemConfig, feeder: Feeder, mode: str, plant_model: str, soc_initial: float,
                 injections: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None,
                 n_periods: int | None = None, reference: bool = False) -> None:
        """``reference``: a zone mode's periods are also solved exactly by a centralised controller in its
        reference role, so each outcome has the gap to the optimum (``objective_gap_pu``)."""
        if mode not in STUDY_MODES:
            raise ConfigError("mode", "mode", f"expected one of {STUDY_MODES}, got {mode!r}")
        self.cfg = cfg
        self.mode = mode
        self.plant = Plant(cfg, feeder, plant_model, soc_initial)
        self._next: tuple[np.ndarray, np.ndarray] | None = None
        reference = reference and mode in ZONE_MODES
        self.round = PlantRound(self.plant, PlantRoundSettings.from_config(cfg, plant_mode(mode), n_periods,
                                                                           publish_state=reference),
                                injections or self._given_injections)
        self.zones = zone_rounds(cfg, feeder, mode) if mode in ZONE_MODES else []
        self.central = (CentralRound(cfg, feeder) if mode == CENTRALIZED
                        else CentralRound(cfg, feeder, reference=True) if reference else None)
        self._routes: dict[str, list[Callable[[object, float], list]]] = {}
        self._setpoint_owner = {topics.setpoint(b): b for b in cfg.bess.nodes}
        for b in cfg.bess.nodes:
            self._routes[topics.setpoint(b)] = [lambda sp, now, b=b: self.round.on_setpoint(b, sp, now)]
        for zr in self.zones:
            self._routes[topics.zone_measurement(zr.bess_node)] = [zr.on_measurement]
            for nb in zr.neighbours:
                self._routes.setdefault(topics.multipliers(nb), []).append(
                    lambda mm, now, zr=zr, nb=nb: zr.on_multipliers(nb, mm, now))
        if self.central is not None:
            self._routes[topics.GRID_STATE] = [lambda st, now: self.central.on_state(st, now)]
            self._routes[topics.PERIOD_OPTIMUM] = [lambda opt, now: self.round.on_optimum(opt)]

    def retune(self, live: SystemConfig) -> None:
        """An operator's live change (``live``: the config with new live parameters, ``config.retuned``) on every
        node of the feeder at once; each machine takes it at its next period boundary, as the ROS nodes do."""
        self.round.retune(self.round.settings.with_live(live))
        for zone in self.zones:
            zone.retune(live)
        if self.central is not None:
            self.central.retune(live)

    def _given_injections(self, period: int) -> tuple[np.ndarray, np.ndarray]:
        if self._next is None:
            raise ProtocolError("ModeRunner: run_period() needs the period's injections")
        return self._next

    def deliver(self, send: Send, now_s: float = 0.0) -> list:
        """Hand one message to every machine subscribed to its topic; return what they answer."""
        out: list = []
        for handler in self._routes.get(send.topic, ()):
            out += handler(send.message, now_s)
        return out

    def run_period(self, p_base: np.ndarray | None = None, q_base: np.ndarray | None = None,
                   record: bool = False) -> PeriodOutcome:
        """Run the next period to its close (``p_base``, ``q_base``: its injections, unless the runner has them)."""
        if p_base is not None:
            self._next = (np.asarray(p_base, dtype=float), np.asarray(q_base, dtype=float))
        queue = deque(self.round.begin_period())
        setpoints: dict[int, dict[int, Setpoint]] = {}  # iteration -> BESS node -> setpoint
        voltages: dict[int, BusVoltage] = {}
        solve_ms, elastic = 0.0, False
        closed: PeriodClosed | None = None
        while queue:
            action = queue.popleft()
            if isinstance(action, Send):
                if record:
                    if isinstance(action.message, Setpoint):
                        bess = self._setpoint_owner[action.topic]
                        setpoints.setdefault(action.message.iteration, {})[bess] = action.message
                    elif isinstance(action.message, BusVoltage):
                        voltages[action.message.iteration] = action.message
                queue.extend(self.deliver(action))
            elif isinstance(action, PeriodClosed):
                closed = action
            elif isinstance(action, CentralReport) and not self.central.reference:
                solve_ms, elastic = action.solve_ms, action.elastic
            elif isinstance(action, Rejected):  # in one process nothing is lost, late or forged
                raise ProtocolError(f"in-process round rejected a message: {action.topic}: {action.reason}")
        if closed is None:
            raise ProtocolError(f"period {self.round.period} did not close: a round machine is waiting")
        applied = closed.measurement.applied
        return PeriodOutcome(applied.p_pu.copy(), applied.q_pu.copy(), closed.measurement, closed.iterations,
                             closed.converged and not elastic, closed.regulation_cost_pu, solve_ms,
                             _history(self.cfg.bess.nodes, closed.iterations, setpoints, voltages) if record else [],
                             closed.objective_gap_pu)


AGENTS = "agents"  # every zone its own round machine and ZoneAgent, as the ROS nodes run them (the reference)
BATCHED = "batched"  # the zone modes' agents stepped together over flat arrays (control.batched)
KERNELS = (AGENTS, BATCHED)


def mode_runner(cfg: SystemConfig, feeder: Feeder, mode: str, plant_model: str, soc_initial: float,
                injections: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None,
                n_periods: int | None = None, kernel: str = AGENTS) -> ModeRunner | BatchedRunner:
    """The runner of one mode: :class:`ModeRunner`, or with ``kernel="batched"`` for a zone mode the
    :class:`~bess_dist_ctrl.control.batched.BatchedRunner` (same interface, same iterates to rounding)."""
    if kernel not in KERNELS:
        raise ConfigError("study", "kernel", f"expected one of {KERNELS}, got {kernel!r}")
    if kernel == BATCHED and mode in ZONE_MODES:
        from bess_dist_ctrl.control.batched import BatchedRunner  # it builds on this module: imported here

        return BatchedRunner(cfg, feeder, mode, plant_model, soc_initial, injections, n_periods)
    return ModeRunner(cfg, feeder, mode, plant_model, soc_initial, injections, n_periods)


def run_static(cfg: SystemConfig, mode: str, plant_model: str = "lindistflow", record: bool = True,
               kernel: str = AGENTS) -> PeriodOutcome:
    """The static case (paper sec. 5.1) from a cold start (``kernel``: see :func:`mode_runner`)."""
    runner = mode_runner(cfg, Feeder(cfg.buses), mode, plant_model, cfg.static.soc_initial,
                         lambda t: case_injections(cfg, STATIC, t), n_periods=1, kernel=kernel)
    return runner.run_period(record=record)


@dataclass
class DayRun:
    """One mode over the 24-hour case; arrays are per control period and per BESS."""

    mode: str
    p_pu: np.ndarray  # (T, k) applied BESS active power
    q_pu: np.ndarray
    soc: np.ndarray  # (T + 1, k): SoC at the start of each period and after the last
    v_max_pu: np.ndarray  # (T,)
    v_min_pu: np.ndarray
    loss_eq13_pu: np.ndarray
    loss_physical_pu: np.ndarray
    regulation_cost_pu: np.ndarray
    substation_p_pu: np.ndarray  # (T,) active power the substation supplies (PowerFlowResult.substation_p_pu)
    iterations: np.ndarray
    converged: np.ndarray
    voltage_pu: np.ndarray  # (T, n) every node voltage
    seconds: float


def run_day(cfg: SystemConfig, mode: str, plant_model: str = "lindistflow", progress: bool = False,
            periods: int | None = None, kernel: str = AGENTS,
            soc_weight_k: Callable[[int], float] | None = None) -> DayRun:
    """The 24-hour case (paper sec. 5.2), ``control.period_s`` per period, warm-started from period to period.

    ``periods``: only the first ones (default: the whole day); ``kernel``: see :func:`mode_runner`;
    ``soc_weight_k``: K of eq. (23) per period (a schedule), set on every node as an operator's live change
    (:meth:`ModeRunner.retune`) before each period whose K differs from the last; the per-agent kernel only.
    """
    feeder = Feeder(cfg.buses)
    periods = cfg.periods_per_day if periods is None else periods
    if soc_weight_k is not None and kernel != AGENTS:
        raise ConfigError("study", "kernel", f"a SoC weight schedule is set through the round machines' live "
                          f"retune, which only the {AGENTS!r} kernel has")
    runner = mode_runner(cfg, feeder, mode, plant_model, cfg.day_soc_initial, lambda t: case_injections(cfg, DAY, t),
                         n_periods=periods, kernel=kernel)
    k_in_force = cfg.soc_weight_k
    k = len(cfg.bess.nodes)
    out = {name: np.zeros((periods, k)) for name in ("p", "q")}
    soc = np.zeros((periods + 1, k))
    scalars = {name: np.zeros(periods) for name in ("vmax", "vmin", "loss", "phys", "reg", "sub", "its", "conv")}
    voltage = np.zeros((periods, cfg.buses.n_nodes))
    start = time.perf_counter()
    for t in range(periods):
        soc[t] = runner.plant.soc
        k_t = k_in_force if soc_weight_k is None else soc_weight_k(t)
        if k_t != k_in_force:
            k_in_force = k_t
            runner.retune(retuned(cfg, {"soc_weight_k": k_t}))  # type: ignore[union-attr]
        outcome = runner.run_period()
        v = outcome.measurement.voltage_pu
        out["p"][t], out["q"][t], voltage[t] = outcome.p_pu, outcome.q_pu, v
        for name, value in (("vmax", v.max()), ("vmin", v.min()), ("loss", outcome.loss_eq13_pu),
                            ("phys", outcome.measurement.flow.loss_physical_pu), ("reg", outcome.regulation_cost_pu),
                            ("sub", outcome.measurement.flow.substation_p_pu),
                            ("its", outcome.iterations), ("conv", outcome.converged)):
            scalars[name][t] = value
        if progress and (t % 30 == 29 or t == periods - 1):
            done = (t + 1) / periods
            bar = "#" * int(40 * done)
            print(f"\r{mode:>12} [{bar:<40}] {t + 1}/{periods} periods", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    soc[periods] = runner.plant.soc
    return DayRun(mode, out["p"], out["q"], soc, scalars["vmax"], scalars["vmin"], scalars["loss"], scalars["phys"],
                  scalars["reg"], scalars["sub"], scalars["its"].astype(int), scalars["conv"].astype(bool), voltage,
                  time.perf_counter() - start)


def _history(bess_nodes: tuple[int, ...], iterations: int, setpoints: dict[int, dict[int, Setpoint]],
             voltages: dict[int, BusVoltage]) -> list[IterationRecord]:
    """Per iteration: the voltages and loss the plant measured, the controllers' setpoints and the figures
    of the dual update that followed (carried by the next iteration's setpoints)."""
    out = []
    for k in range(1, iterations + 1):
        if k not in setpoints:  # centralised and uncontrolled periods have no iterations of setpoints
            break
        sps = [setpoints[k][b] for b in bess_nodes]
        nxt = setpoints.get(k + 1, {}).values()
        bv = voltages[k]
        out.append(IterationRecord(
            k, float(bv.bus_voltage_pu.max()), float(bv.bus_voltage_pu.min()), bv.loss_eq13_pu,
            np.array([sp.p_setpoint_pu for sp in sps]), np.array([sp.q_setpoint_pu for sp in sps]),
            max((sp.max_voltage_change_pu for sp in nxt), default=np.inf),
            max((sp.primal_residual_pu for sp in nxt), default=np.inf)))
    return out
