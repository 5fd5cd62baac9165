"""The plant as a managed ROS 2 node (``grid_sim``): DDS in and out of :class:`grid_sim_node.rounds.PlantRound`.

The node holds no protocol logic: it decodes setpoints into events for the round machine and
publishes the machine's actions (zone measurements, ``grid/state``, ``grid/bus_voltage``,
``grid/period_summary``, ``sensor_msgs/BatteryState`` per BESS, ``/clock`` ticks, diagnostics).
It is the sim-time master: period ``t`` is at ``t * period_s`` and iteration ``k``'s messages are
stamped ``+k ms`` (:mod:`bess_msgs_py.protocol`); ``/clock`` ticks at each period's start and at
the end of the case, not per iteration, because every tick wakes every node.

Lifecycle, as in the ros2 lifecycle demos: configure creates the plant, the machine, every publisher,
subscription and timer; activate starts the case once every round topic has its subscribers;
deactivate pauses; cleanup destroys what configure created (configure may then run again); shutdown
does the same from any state.
"""

from __future__ import annotations

import math
import time

from builtin_interfaces.msg import Time as TimeMsg
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import BatteryState
from std_msgs.msg import Float64MultiArray

from bess_msgs_py import topics
from bess_msgs_py.errors import ConfigError
from bess_msgs_py.messages import BatteryReading, PeriodOptimum, Setpoint
from bess_msgs_py.protocol import BESS_MODES, OPTIMISED
from grid_sim_node.choices import (
    AS_CONFIGURED,
    CASES,
    CENTRALIZED,
    DISTRIBUTED,
    NONE,
    PLANT_MODELS,
    PLANT_MODES,
    VARIANTS,
    with_variant,
)
from grid_sim_node.config import SystemConfig
from grid_sim_node.feeder import Feeder
from grid_sim_node.plant import Plant
from grid_sim_node.ros import timing
from grid_sim_node.ros.common import (
    CLOCK_QOS,
    OK,
    ROUND_QOS,
    WARN,
    DiagnosticsPublisher,
    LiveParameters,
    ManagedNode,
    RejectionLog,
    Wire,
    choice_parameter,
    declare_number,
    flag_parameter,
    integer_parameter,
    load_config,
    run_node,
    seconds_parameter,
)
from grid_sim_node.rounds import (
    CaseComplete,
    ClockTick,
    DeadlineMissed,
    PeriodClosed,
    PlantRound,
    PlantRoundSettings,
    Rejected,
    Send,
)
from grid_sim_node.scenario import case_injections
from grid_sim_node.zones import build_zone_models


class GridSimNode(ManagedNode):
    """Managed plant node (``grid_sim``)."""

    def __init__(self) -> None:
        super().__init__(topics.PLANT_NODE)
        self.declare_parameter("case", "static")
        self.declare_parameter("mode", DISTRIBUTED)
        self.declare_parameter("plant_model", "lindistflow")
        declare_number(self, "periods", 0, "periods to run (0 = the whole case)")
        declare_number(self, "first_period", 0, "period of the case the run starts at (0 = its beginning)")
        declare_number(self, "round_deadline_s", timing.ROUND_DEADLINE_S,
                       "steady s a round waits for its setpoints before the missing BESS go to local fallback")
        declare_number(self, "real_time_factor", 0.0, "0: lock-step, as fast as the rounds go; F > 0: a period "
                       "lasts period_s / F steady seconds and closes on time")
        declare_number(self, "resend_after_s", timing.RESEND_AFTER_S,
                       "steady s after which a late round's opening messages go out again (below round_deadline_s)")
        # every period's grid/state also in distributed mode, for a centralised controller in its reference
        # role, whose central/period_optimum gives each period summary its gap to the optimum
        self.declare_parameter("publish_grid_state", False)
        self.declare_parameter("variant", AS_CONFIGURED)  # stressed: every PV at cases.stressed.pv_scale x rating
        self.round: PlantRound | None = None
        self.active = False
        self.live = LiveParameters(self, {"round_deadline_s": True, "resend_after_s": True}, self._retune)

    # --- lifecycle ---------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            cfg = with_variant(self.live.resolve(load_config(self)), choice_parameter(self, "variant", VARIANTS),
                               "parameter")
            case = choice_parameter(self, "case", CASES)
            mode = choice_parameter(self, "mode", PLANT_MODES)
            model = choice_parameter(self, "plant_model", PLANT_MODELS)
            periods = integer_parameter(self, "periods")
            first = integer_parameter(self, "first_period")
            deadline_s = seconds_parameter(self, "round_deadline_s", positive=True)
            resend_s = seconds_parameter(self, "resend_after_s", positive=True)
            factor = seconds_parameter(self, "real_time_factor")  # a finite number >= 0 (not seconds, same check)
            _check_resend(resend_s, deadline_s)
            publish_state = flag_parameter(self, "publish_grid_state")
            # who each tagged packet is for, and whose packets the setpoint topics carry, in this mode
            receivers = ({topics.zone_measurement(b): [topics.zone_node(b)] for b in cfg.bess.nodes}
                         if mode == DISTRIBUTED else {})
            senders = ({topics.setpoint(b): topics.CENTRAL_NODE if mode == CENTRALIZED else topics.zone_node(b)
                        for b in cfg.bess.nodes} if mode != NONE else {})
            if mode == CENTRALIZED or publish_state:
                receivers[topics.GRID_STATE] = [topics.CENTRAL_NODE]
            if publish_state:
                senders[topics.PERIOD_OPTIMUM] = topics.CENTRAL_NODE
            self.wire = Wire(self, receivers, senders)
            full = cfg.case_periods(case) - first
            if full < 1:
                raise ConfigError("parameter", "first_period", f"expected 0..{full + first - 1} for case {case}, "
                                  f"got {first}")
            if periods > full:
                raise ConfigError("parameter", "periods", f"expected 0..{full} for case {case} from period {first}, "
                                  f"got {periods}")
        except ConfigError as err:
            self.get_logger().error(str(err))
            return TransitionCallbackReturn.FAILURE
        self.cfg, self.case, self.mode = cfg, case, mode
        self.n_periods = periods or full
        feeder = Feeder(cfg.buses)
        soc0 = cfg.static.soc_initial if case == "static" else cfg.day_soc_initial
        settings = PlantRoundSettings.from_config(cfg, mode, self.n_periods, deadline_s, resend_s, factor,
                                                  publish_state)
        self.round = PlantRound(Plant(cfg, feeder, model, soc0), settings,
                                lambda t: case_injections(cfg, case, first + t))
        self.neighbour_count = {m.bess_node: len(m.neighbour_zones) for m in build_zone_models(cfg, feeder)}
        e = self.entities
        self.diagnostics = DiagnosticsPublisher(self, e)
        self.clock_pub = e.publisher(ClockMsg, topics.CLOCK, CLOCK_QOS)
        self.pubs = {t: e.publisher(Float64MultiArray, t, ROUND_QOS)
                     for t in (topics.BUS_VOLTAGE, topics.PERIOD_SUMMARY, topics.GRID_STATE)}
        for b in cfg.bess.nodes:
            for topic, msgtype in ((topics.zone_measurement(b), Float64MultiArray),
                                   (topics.battery_state(b), BatteryState)):
                self.pubs[topic] = e.publisher(msgtype, topic, ROUND_QOS)
            e.subscription(Float64MultiArray, topics.setpoint(b), lambda msg, b=b: self._on_setpoint(b, msg),
                           ROUND_QOS, raw=True)
        if publish_state:
            e.subscription(Float64MultiArray, topics.PERIOD_OPTIMUM, self._on_optimum, ROUND_QOS, raw=True)
        # paced: check often enough that a short period closes near its time (a quarter of it), not 50 ms late
        e.timer(min(timing.DEADLINE_CHECK_S, settings.period_budget_s / 4), self._check_deadline)
        self.rejections = RejectionLog(self)
        self._start_timer = None
        self._pace_timer = None
        self._ready_since: float | None = None
        self._next_start_s: float | None = None  # real time: steady s the next period begins
        self._clock_s = -math.inf  # the last /clock published, sim s
        if factor > 0:
            e.timer(timing.UNCONTROLLED_PACE_S, self._paced_start)
            e.timer(timing.PACED_CLOCK_S, self._paced_clock)
        self.report_authentication(self.wire, "move the batteries")
        self.get_logger().info(f"configured: case={case} mode={mode} plant={model} periods={self.n_periods} "
                               f"from period {first} "
                               f"authentication={self.wire.authenticated}")
        return TransitionCallbackReturn.SUCCESS

    def _retune(self, cfg: SystemConfig, seconds: dict[str, float]) -> None:
        """A live change (LiveParameters): the round machine uses it from the next period on."""
        _check_resend(seconds["resend_after_s"], seconds["round_deadline_s"])
        if self.round is not None:
            self.round.retune(self.round.settings.with_live(cfg, round_deadline_s=seconds["round_deadline_s"],
                                                            resend_after_s=seconds["resend_after_s"]))

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = True
        if self.round is not None and self.round.period < 0 and self._start_timer is None:
            self._start_timer = self.entities.timer(timing.START_CHECK_S, self._try_start)
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        return TransitionCallbackReturn.SUCCESS

    def last_words(self) -> None:
        self.active = False

    # --- the case ----------------------------------------------------------------------------------
    def _round_topics_ready(self) -> bool:
        """Every round topic has all its subscribers (controllers + recorders): they are volatile, so a
        message published before its subscriber matched is lost to it."""
        rec = int(self.get_parameter("expected_recorders").value)
        controllers = {DISTRIBUTED: 1, CENTRALIZED: 1, NONE: 0}[self.mode]
        central = self.mode == CENTRALIZED or self.round.settings.publish_state
        needs = {topics.BUS_VOLTAGE: rec, topics.PERIOD_SUMMARY: rec, topics.GRID_STATE: rec + int(central)}
        for b in self.cfg.bess.nodes:
            needs[topics.zone_measurement(b)] = rec + int(self.mode == DISTRIBUTED)
            needs[topics.battery_state(b)] = rec
        needs = {t: 1 if topics.is_relayed(self.pubs[t].topic_name) else n for t, n in needs.items()}
        if not all(self.pubs[t].get_subscription_count() >= n for t, n in needs.items()):
            return False
        if self.round.settings.publish_state and self.count_publishers(
                self.resolve_topic_name(topics.PERIOD_OPTIMUM)) < 1:
            return False  # the reference is not up yet: its first periods would have no gap
        for b in self.cfg.bess.nodes if controllers else ():
            sp = self.resolve_topic_name(topics.setpoint(b))
            if self.count_publishers(sp) < 1 or self.count_subscribers(sp) < 1 + rec:
                return False
            mult = self.resolve_topic_name(topics.multipliers(b))
            if self.mode == DISTRIBUTED and self.count_subscribers(mult) < self.neighbour_count[b] + rec:
                return False
        return True

    def _try_start(self) -> None:
        """Period 0 once every round topic is ready and discovery has settled for ``START_SETTLE_S``."""
        if not self.active:
            return
        if not self._round_topics_ready():
            self._ready_since = None
            return
        now = time.monotonic()
        self._ready_since = self._ready_since or now
        if now - self._ready_since < timing.START_SETTLE_S:
            return
        self._start_timer.cancel()
        self.wall_start = time.perf_counter()
        if self.mode == NONE:  # a timer paces periods: a loop in one callback would outrun the recorder
            self._pace_timer = self.entities.timer(timing.UNCONTROLLED_PACE_S, self._next_period)
        else:
            self._next_period()

    def _next_period(self) -> None:
        if self.active and self.round is not None and not self.round.done and not self.round.open:
            self._run(self.round.begin_period(time.monotonic()))

    def _paced_clock(self) -> None:
        """Real time: /clock advances with wall time times the factor between the period starts (kept below the
        next period's start, which the round machine ticks itself)."""
        r = self.round
        if not self.active or r is None or r.period < 0 or r.done:
            return
        factor = self.cfg.control.period_s / r.settings.period_budget_s
        start = r.period * self.cfg.control.period_s
        elapsed = (time.monotonic() - r.period_opened_s) * factor
        self._publish_clock(start + min(elapsed, self.cfg.control.period_s - PACED_CLOCK_MARGIN_S))

    def _publish_clock(self, stamp_s: float) -> None:
        """/clock at ``stamp_s``, never behind what it said before (a paced tick may have run ahead of the
        stamp the case's end carries)."""
        self._clock_s = max(self._clock_s, stamp_s)
        clock = ClockMsg()
        clock.clock = _time_msg(self._clock_s)
        self.clock_pub.publish(clock)

    def _paced_start(self) -> None:
        if self._next_start_s is not None and time.monotonic() >= self._next_start_s:
            self._next_start_s = None
            self._next_period()

    def _check_deadline(self) -> None:
        if self.active and self.round is not None:
            self._run(self.round.on_tick(time.monotonic()))

    def _on_setpoint(self, bess_node: int, msg: bytes) -> None:
        sp = self.receive(topics.setpoint(bess_node), msg, Setpoint)
        if sp is not None and (self.active or sp.iteration == 0):  # a hold is taken at any time after configure
            self._run(self.round.on_setpoint(bess_node, sp, time.monotonic()))

    def _on_optimum(self, msg: bytes) -> None:
        optimum = self.receive(topics.PERIOD_OPTIMUM, msg, PeriodOptimum)
        if optimum is not None:
            self._run(self.round.on_optimum(optimum))

    # --- actions -> DDS ----------------------------------------------------------------------------
    def _run(self, actions: list) -> None:
        for action in actions:
            if isinstance(action, Send):
                msg = action.message
                if isinstance(msg, BatteryReading):
                    self.pubs[action.topic].publish(_battery_state(msg))
                else:
                    self.pubs[action.topic].publish(self.wire.encode(action.topic, msg))
            elif isinstance(action, ClockTick):
                self._publish_clock(action.stamp_s)
            elif isinstance(action, PeriodClosed):
                self._period_diagnostics(action)
                if action.last or self.mode == NONE:  # mode none is paced by its timer
                    continue
                budget = self.round.settings.period_budget_s
                if budget < float("inf"):  # real time: the next period begins when this one's time is up
                    self._next_start_s = self.round.period_opened_s + budget
                else:
                    self._next_period()
            elif isinstance(action, CaseComplete):
                self._case_complete(action)
            elif isinstance(action, DeadlineMissed):
                self.diagnostics.publish(WARN, "deadlines", "round deadline missed: BESS to local volt-var fallback", {
                    "period": action.period, "iteration": action.iteration, "bess_nodes": list(action.bess_nodes)})
            elif isinstance(action, Rejected):
                self.rejections(action.topic, action.reason)

    def _period_diagnostics(self, c: PeriodClosed) -> None:
        v = c.measurement.voltage_pu
        degraded = any(m != OPTIMISED for m in c.bess_mode)
        level = OK if c.converged and not c.voltage_violations and not degraded else WARN
        self.diagnostics.publish(level, "rounds", "period done", {
            "period": c.period, "iterations": c.iterations, "converged": c.converged,
            "voltage_violations": c.voltage_violations, "v_max_pu": float(v.max()), "v_min_pu": float(v.min()),
            "plant_clipped_units": c.plant_clipped_units, "rejected_messages": c.rejected_messages,
            "held_units": list(c.held_units),
            "bess_mode": {b: BESS_MODES[m] for b, m in zip(self.cfg.bess.nodes, c.bess_mode, strict=True)},
            "rejected_by_topic": dict(self.rejections.counts), "authentication": self.wire.authenticated,
            "resent_rounds": self.round.resent_rounds, **self._gap_report(c), **self._retune_report(c.period)},
            force=c.last or self.round.retuned_at == c.period)

    def _gap_report(self, c: PeriodClosed) -> dict[str, object]:
        """The gap to the period's centralised optimum, when a reference runs."""
        if not self.round.settings.publish_state:
            return {}
        return {"objective_gap_pu": c.objective_gap_pu if c.objective_gap_pu is not None else "no optimum in time",
                "late_optima": self.round.late_optima}

    def _retune_report(self, period: int) -> dict[str, object]:
        """The settings in force, in the report of the period a live change took effect in."""
        if self.round.retuned_at != period:
            return {}
        st = self.round.settings
        return {"retuned_at_period": period, "v_lower_pu": st.v_lower_pu, "v_upper_pu": st.v_upper_pu,
                "stop_voltage_change_pu": st.stop.voltage_change_pu, "stop_primal_residual_pu":
                st.stop.primal_residual_pu, "max_iterations": st.stop.max_iterations,
                "round_deadline_s": st.round_deadline_s, "resend_after_s": st.resend_after_s}

    def _case_complete(self, c: CaseComplete) -> None:
        if self._pace_timer is not None:
            self._pace_timer.cancel()
        seconds = time.perf_counter() - self.wall_start
        self.diagnostics.publish(OK, "case", "case complete",
                                 {"periods": c.periods, "total_iterations": c.total_iterations, "seconds": seconds},
                                 force=True)
        self.get_logger().info(f"case complete: {c.periods} periods in {seconds:.3f} s")


PACED_CLOCK_MARGIN_S = 1.0  # sim s: a paced /clock stops this short of the next period's start until it begins


def _check_resend(resend_s: float, deadline_s: float) -> None:
    """ConfigError unless a late round is repeated before its deadline."""
    if resend_s >= deadline_s:
        raise ConfigError("parameter", "resend_after_s",
                          f"expected below round_deadline_s ({deadline_s:g} s), got {resend_s:g}")


def _time_msg(stamp_s: float) -> TimeMsg:
    """builtin_interfaces/Time of a sim time in seconds."""
    ns = round(stamp_s * 1e9)
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _battery_state(r: BatteryReading) -> BatteryState:
    """sensor_msgs/BatteryState of a reading (percentage = SoC as 0..1; power is in the setpoint arrays)."""
    bat = BatteryState()
    bat.header.stamp = _time_msg(r.stamp_s)
    bat.header.frame_id = f"bess_{r.bess_node}"
    bat.percentage = r.soc
    bat.present = True
    bat.power_supply_status = (BatteryState.POWER_SUPPLY_STATUS_DISCHARGING if r.p_applied_pu > 0
                               else BatteryState.POWER_SUPPLY_STATUS_CHARGING)
    bat.location = f"node {r.bess_node}"
    return bat


def main() -> int:
    """Entry point of ``python -m grid_sim_node``."""
    return run_node(GridSimNode)
