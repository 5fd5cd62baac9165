"""Tests written for the survivors of the mutation campaign of the plant's round machine (``grid_sim_node/rounds.py``).

ROS-free and fast: a :class:`PlantRound` on IEEE 37 (LinDistFlow) driven with hand-made setpoints, holds and optima
and a hand-set steady clock. The expectations come from the module docstring and the protocol rules
(``docs/rounds.md``); where a power flow is needed it is recomputed with a twin :class:`Plant` in the same state.

The last two tests are about the zone side: a NaN figure of the dual update must leave the zone machine
(``bess_dist_ctrl/control/rounds.py``) as ``+inf``; and a NaN minimiser at the BESS node must not be reported as
converged by ``ZoneAgent.update`` (it was, until this campaign found it)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest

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
from bess_msgs_py.protocol import CLOSE_STAMP_S, FALLBACK, HELD, HOLD_ITERATION, OPTIMISED, StopRule
from grid_sim_node.choices import CENTRALIZED, DISTRIBUTED, NONE, PLANT_MODES
from grid_sim_node.config import SystemConfig, retuned
from grid_sim_node.feeder import Feeder
from grid_sim_node.limits import count_outside
from grid_sim_node.plant import Plant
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
from grid_sim_node.scenario import static_injections
from grid_sim_node.zones import zone_node_numbers

INF = math.inf
P_CMD = np.linspace(-0.15, 0.15, 7)  # a setpoint per BESS, inside every rating (P_max 0.2, S_max 0.25)
Q_CMD = np.linspace(0.1, -0.1, 7)


def _injections(cfg: SystemConfig) -> Callable[[int], tuple[np.ndarray, np.ndarray]]:
    """The static case's injections scaled by 1 + t / 10 in period t: every period has its own."""
    p, q = static_injections(cfg)
    return lambda t: (p * (1 + t / 10), q * (1 + t / 10))


def _round(cfg: SystemConfig, feeder: Feeder, mode: str = DISTRIBUTED, n_periods: int | None = None,
           soc: float = 0.5, **changes: object) -> PlantRound:
    settings = dataclasses.replace(PlantRoundSettings.from_config(cfg, mode, n_periods), **changes)
    return PlantRound(Plant(cfg, feeder, "lindistflow", soc), settings, _injections(cfg))


def _twin(rnd: PlantRound, cfg: SystemConfig, feeder: Feeder) -> Plant:
    """A plant in the state of ``rnd``'s plant (energies, operating point, K)."""
    twin = Plant(cfg, feeder, "lindistflow")
    twin.energy_puh = rnd.plant.energy_puh.copy()
    twin.soc_weight_k = rnd.plant.soc_weight_k
    twin.set_operating_point(rnd.plant.p_base.copy(), rnd.plant.q_base.copy())
    return twin


def _sp(t: int, k: int, z: int, figures: float = INF, p: np.ndarray = P_CMD, q: np.ndarray = Q_CMD) -> Setpoint:
    return Setpoint(t, k, 0.0, float(p[z]), float(q[z]), figures, figures)


def _answer(rnd: PlantRound, t: int, k: int, figures: float = INF, now: float = 0.0, skip: tuple[int, ...] = (),
            p: np.ndarray = P_CMD, q: np.ndarray = Q_CMD) -> list:
    """Every BESS not in ``skip`` sends its setpoint ``(t, k)``; what the plant answers, in order."""
    out: list = []
    for z, b in enumerate(rnd.bess_nodes):
        if b not in skip:
            out += rnd.on_setpoint(b, _sp(t, k, z, figures, p, q), now)
    return out


def _msgs(actions: list, kind: type) -> list:
    return [a.message for a in actions if isinstance(a, Send) and isinstance(a.message, kind)]


def _closed(actions: list) -> PeriodClosed:
    (closed,) = [a for a in actions if isinstance(a, PeriodClosed)]
    return closed


def _hold(t: int, p: float = 0.0, q: float = 0.0) -> Setpoint:
    return Setpoint(t, HOLD_ITERATION, 0.0, p, q, 0.0, 0.0)


# --- the settings --------------------------------------------------------------------------------------------
def test_settings_refuse_an_unknown_mode_and_waits_that_are_not_positive(cfg: SystemConfig) -> None:
    """A mode outside PLANT_MODES and a zero, negative or NaN wait are refused with their message."""
    good = PlantRoundSettings.from_config(cfg, DISTRIBUTED, None)
    with pytest.raises(ProtocolError, match="plant mode 'bogus' unknown") as err:
        dataclasses.replace(good, mode="bogus")
    assert str(PLANT_MODES) in str(err.value)
    for name in ("resend_after_s", "round_deadline_s", "period_budget_s"):
        for bad in (0.0, -1.0, math.nan):
            with pytest.raises(ProtocolError, match=r" must be positive$"):
                dataclasses.replace(good, **{name: bad})
        assert getattr(dataclasses.replace(good, **{name: 1e-9}), name) == 1e-9  # any positive wait will do
    with pytest.raises(ProtocolError, match=r"^resend_after_s 0\.0, round_deadline_s 2\.0 and period_budget_s 3\.0 "
                       r"must be positive$"):
        dataclasses.replace(good, resend_after_s=0.0, round_deadline_s=2.0, period_budget_s=3.0)


def test_settings_from_the_config_and_their_defaults(cfg: SystemConfig) -> None:
    """``from_config`` takes the feeder, band, K and stop rule from the config; F > 0 gives a budget of period_s / F."""
    s = PlantRoundSettings.from_config(cfg, CENTRALIZED, 5, round_deadline_s=2.0, resend_after_s=0.5,
                                       real_time_factor=6.0, publish_state=True)
    assert (s.mode, s.bess_nodes, s.zone_nodes, s.n_nodes, s.stop, s.period_s, s.n_periods) == (
        CENTRALIZED, tuple(cfg.bess.nodes), zone_node_numbers(cfg), 37, cfg.control.stop_rule, 60.0, 5)
    assert (s.v_lower_pu, s.v_upper_pu, s.round_deadline_s, s.resend_after_s, s.period_budget_s) == (
        cfg.v_lower_pu, cfg.v_upper_pu, 2.0, 0.5, 10.0)  # a period lasts period_s / F of the steady clock
    assert s.publish_state is True and s.soc_weight_k == cfg.soc_weight_k
    d = PlantRoundSettings.from_config(cfg, DISTRIBUTED, None)  # lock-step: no deadline, no resend, no budget
    assert (d.n_periods, d.round_deadline_s, d.resend_after_s, d.period_budget_s, d.publish_state) == (
        None, INF, INF, INF, False)
    assert PlantRoundSettings.from_config(cfg, DISTRIBUTED, None, real_time_factor=-1.0).period_budget_s == INF
    for factor, budget in ((1.0, 60.0), (0.5, 120.0)):  # slower than real time too
        assert PlantRoundSettings.from_config(cfg, DISTRIBUTED, None, real_time_factor=factor).period_budget_s == budget
    bare = PlantRoundSettings(NONE, (9,), {9: [9]}, 37, cfg.control.stop_rule, 60.0, None, 0.95, 1.05)
    assert (bare.round_deadline_s, bare.resend_after_s, bare.period_budget_s, bare.publish_state,
            bare.soc_weight_k) == (INF, INF, INF, False, None)


def test_with_live_takes_the_live_parameters_and_the_deadlines_given(cfg: SystemConfig) -> None:
    """``with_live``: band, K and stop rule of the new config, the deadlines given, nothing else."""
    s = PlantRoundSettings.from_config(cfg, DISTRIBUTED, 3, round_deadline_s=2.0, resend_after_s=0.5,
                                       real_time_factor=6.0)
    new = retuned(cfg, {"v_lower_pu": 0.9, "v_upper_pu": 1.04, "soc_weight_k": 2.5, "max_iterations": 40,
                        "stop_voltage_change_pu": 1e-4, "stop_primal_residual_pu": 1e-2})
    live = s.with_live(new)
    assert (live.v_lower_pu, live.v_upper_pu, live.soc_weight_k, live.stop) == (0.9, 1.04, 2.5,
                                                                                 StopRule(1e-4, 1e-2, 40))
    assert dataclasses.replace(live, v_lower_pu=s.v_lower_pu, v_upper_pu=s.v_upper_pu, soc_weight_k=s.soc_weight_k,
                               stop=s.stop) == s  # nothing else changed
    assert s.with_live(new, round_deadline_s=7.0).round_deadline_s == 7.0
    assert s.with_live(new, resend_after_s=0.1).resend_after_s == 0.1


# --- the start of a period -----------------------------------------------------------------------------------
def test_a_distributed_period_opens_with_a_tick_the_zone_measurements_and_the_bus_voltages(cfg: SystemConfig,
                                                                                           feeder: Feeder) -> None:
    """Period t opens with ``/clock`` at t period_s, measurements (t, 0) per zone in BESS order, then bus voltages."""
    rnd = _round(cfg, feeder)
    asked: list[int] = []
    given = _injections(cfg)
    rnd.injections = lambda t: (asked.append(t), given(t))[1]
    for t in (0, 1):
        out = rnd.begin_period(3.0 + t)
        assert asked == list(range(t + 1)) and (rnd.period, rnd.iteration, rnd.open) == (t, 1, True)
        twin = _twin(rnd, cfg, feeder)
        np.testing.assert_array_equal(twin.p_base, given(t)[0])
        zeros = np.zeros(7)
        m = twin.measure(zeros, zeros)
        assert out[0] == ClockTick(60.0 * t) and len(out) == 1 + 7 + 1
        for z, b in enumerate(cfg.bess.nodes):
            assert out[1 + z].topic == topics.zone_measurement(b)
            msg = out[1 + z].message
            nodes = np.array(zone_node_numbers(cfg)[b])
            assert isinstance(msg, ZoneMeasurement)
            assert (msg.period, msg.iteration, msg.stamp_s, msg.zone_nodes) == (t, 0, 60.0 * t, list(nodes))
            np.testing.assert_array_equal(msg.bus_voltage_pu, m.voltage_pu[nodes - 1])
            np.testing.assert_array_equal(msg.p_base_pu, twin.p_base[nodes - 2])
            np.testing.assert_array_equal(msg.q_base_pu, twin.q_base[nodes - 2])
            assert msg.energy_puh == twin.energy_puh[z] and type(msg.energy_puh) is float
        assert out[-1].topic == topics.BUS_VOLTAGE
        v = out[-1].message
        assert (v.period, v.iteration, v.stamp_s, v.bus_voltage_nodes) == (t, 0, 60.0 * t, list(range(1, 38)))
        np.testing.assert_array_equal(v.bus_voltage_pu, m.voltage_pu)
        assert (v.loss_eq13_pu, v.loss_physical_pu, v.regulation_cost_pu) == (
            m.flow.loss_eq13_pu, m.flow.loss_physical_pu, twin.regulation_cost_pu(zeros))
        closed = _closed(_answer(rnd, t, 1) + _answer(rnd, t, 2, figures=0.0))
        assert closed.period == t and rnd.period_opened_s == 3.0 + t


def test_begin_period_is_refused_while_a_period_runs_and_after_the_case(cfg: SystemConfig, feeder: Feeder) -> None:
    """A period cannot begin while one runs, nor once the case is complete."""
    rnd = _round(cfg, feeder, NONE, n_periods=2)
    rnd.begin_period()
    assert not rnd.done
    rnd.begin_period()
    assert rnd.done
    message = r"^begin_period while a period is under way or after the case is complete$"
    with pytest.raises(ProtocolError, match=message):
        rnd.begin_period()
    busy = _round(cfg, feeder)
    busy.begin_period()
    with pytest.raises(ProtocolError, match=message):
        busy.begin_period()


def _grid_state_check(msg: GridState, t: int, rnd: PlantRound) -> None:
    assert isinstance(msg, GridState)
    assert (msg.period, msg.iteration, msg.stamp_s, msg.state_nodes, msg.bess_nodes) == (
        t, 0, 60.0 * t, list(range(2, 38)), list(rnd.bess_nodes))
    np.testing.assert_array_equal(msg.p_base_pu, rnd.plant.p_base)
    np.testing.assert_array_equal(msg.q_base_pu, rnd.plant.q_base)
    np.testing.assert_array_equal(msg.energy_puh, rnd.plant.energy_puh)


def test_grid_state_goes_out_in_every_mode_with_publish_state_and_only_once(cfg: SystemConfig, feeder: Feeder) -> None:
    """``publish_state``: grid/state (t, 0) in every mode; the centralised opening is that same message, sent once."""
    for mode in (DISTRIBUTED, NONE):
        rnd = _round(cfg, feeder, mode, publish_state=True)
        out = rnd.begin_period()
        assert out[0] == ClockTick(0.0) and out[1].topic == topics.GRID_STATE
        _grid_state_check(out[1].message, 0, rnd)
        assert len(_msgs(out, GridState)) == 1
        assert not _msgs(_round(cfg, feeder, mode).begin_period(), GridState)  # not asked for
    central = _round(cfg, feeder, CENTRALIZED, publish_state=True)
    out = central.begin_period()
    assert len(out) == 2 and out[0] == ClockTick(0.0) and out[1].topic == topics.GRID_STATE  # the opening, once
    _grid_state_check(out[1].message, 0, central)
    assert central.iteration == 1 and central.open and central._awaited == set(cfg.bess.nodes)


def test_a_period_without_controllers_closes_at_once_with_zero_setpoints(cfg: SystemConfig, feeder: Feeder) -> None:
    """Mode ``none``: zero setpoints, closed at iteration 0 within ``begin_period``, bus voltages sent at the close."""
    rnd = _round(cfg, feeder, NONE, n_periods=1)
    twin = _twin(rnd, cfg, feeder)
    twin.set_operating_point(*_injections(cfg)(0))
    zeros = np.zeros(7)
    m = twin.measure(zeros, zeros)
    out = rnd.begin_period()
    assert out[0] == ClockTick(0.0) and out[1].topic == topics.BUS_VOLTAGE
    bus = out[1].message
    assert (bus.period, bus.iteration, bus.stamp_s) == (0, 0, 0.0)
    np.testing.assert_array_equal(bus.bus_voltage_pu, m.voltage_pu)
    closed = _closed(out)
    assert (closed.period, closed.iterations, closed.converged, closed.last) == (0, 0, True, True)
    assert closed.plant_clipped_units == 0 and closed.held_units == () and closed.bess_mode == (OPTIMISED,) * 7
    assert not closed.measurement.applied.p_pu.any() and not closed.measurement.applied.q_pu.any()
    assert out[-2:] == [ClockTick(CLOSE_STAMP_S), CaseComplete(1, 0)]
    assert rnd.done and not rnd.open and rnd.iteration == 0


# --- the rounds ----------------------------------------------------------------------------------------------
def test_a_round_waits_for_every_setpoint_then_applies_them_and_sends_its_measurements(cfg: SystemConfig,
                                                                                       feeder: Feeder) -> None:
    """Nothing is applied while a setpoint is missing; the last one applies all and opens round 2."""
    rnd = _round(cfg, feeder)
    rnd.begin_period()
    for z, b in enumerate(cfg.bess.nodes[:-1]):
        assert rnd.on_setpoint(b, _sp(0, 1, z)) == [] and rnd.open and rnd.iteration == 1
    twin = _twin(rnd, cfg, feeder)
    m = twin.measure(P_CMD, Q_CMD)
    out = rnd.on_setpoint(33, _sp(0, 1, 6))
    assert rnd.iteration == 2 and len(out) == 8
    meas = _msgs(out, ZoneMeasurement)
    assert [(x.period, x.iteration, x.stamp_s) for x in meas] == [(0, 1, 1e-3)] * 7
    assert [a.topic for a in out[:7]] == [topics.zone_measurement(b) for b in cfg.bess.nodes]
    for x in meas:
        np.testing.assert_array_equal(x.bus_voltage_pu, m.voltage_pu[np.array(x.zone_nodes) - 1])
    (bus,) = _msgs(out, BusVoltage)
    assert (bus.iteration, bus.stamp_s, bus.regulation_cost_pu) == (1, 1e-3, twin.regulation_cost_pu(m.applied.p_pu))
    np.testing.assert_array_equal(bus.bus_voltage_pu, m.voltage_pu)
    assert bus.loss_eq13_pu == m.flow.loss_eq13_pu and bus.loss_physical_pu == m.flow.loss_physical_pu


def test_the_period_closes_at_k_minus_1_once_every_figure_meets_the_stop_rule(cfg: SystemConfig,
                                                                              feeder: Feeder) -> None:
    """The setpoints (t, k) that carry the verdict were speculative: the last round applied is k - 1."""
    rnd = _round(cfg, feeder)
    rnd.begin_period(0.0)
    _answer(rnd, 0, 1)
    twin = _twin(rnd, cfg, feeder)
    # round 2: one controller not yet converged, so round 2 is applied
    out = _answer(rnd, 0, 2, figures=0.0, skip=(27,), p=P_CMD / 2) + rnd.on_setpoint(
        27, _sp(0, 2, 5, figures=1.0, p=P_CMD / 2))
    assert rnd.open and rnd.iteration == 3 and len(_msgs(out, ZoneMeasurement)) == 7
    m2 = twin.measure(P_CMD / 2, Q_CMD)
    out = _answer(rnd, 0, 3, figures=0.0, p=P_CMD / 4)  # every figure meets the rule: close at 2
    closed = _closed(out)
    assert (closed.period, closed.iterations, closed.converged) == (0, 2, True) and not rnd.open
    np.testing.assert_array_equal(closed.measurement.applied.p_pu, m2.applied.p_pu)  # round 2's, not round 3's
    np.testing.assert_array_equal(closed.measurement.voltage_pu, m2.voltage_pu)
    (summary,) = _msgs(out, PeriodSummary)
    assert (summary.period, summary.iterations, summary.stamp_s) == (0, 2, 2e-3 + CLOSE_STAMP_S)
    assert not _msgs(out, BusVoltage) and not _msgs(out, ZoneMeasurement)  # distributed sent them already
    assert rnd.total_iterations == 2 and rnd.iteration == 0


def test_round_1_is_applied_whatever_figures_its_setpoints_carry(cfg: SystemConfig, feeder: Feeder) -> None:
    """The stop rule is asked from round 2 on: round 1's setpoints are the first to apply (their figures are
    those of no update; a controller sends +inf, but figures that meet the rule change nothing)."""
    rnd = _round(cfg, feeder)
    rnd.begin_period()
    out = _answer(rnd, 0, 1, figures=0.0)
    assert rnd.open and rnd.iteration == 2 and len(_msgs(out, ZoneMeasurement)) == 7
    assert not [a for a in out if isinstance(a, PeriodClosed)]


def test_a_period_closes_at_the_cap_not_converged_and_not_a_round_before(cfg: SystemConfig, feeder: Feeder) -> None:
    """The cap: the period closes at k - 1 = max_iterations, not converged (converged if the rule holds too)."""
    rnd = _round(cfg, feeder, stop=StopRule(1e-5, 1e-3, 2))
    rnd.begin_period()
    _answer(rnd, 0, 1)
    assert _msgs(_answer(rnd, 0, 2), ZoneMeasurement) and rnd.iteration == 3  # k - 1 = 1 < 2: go on
    closed = _closed(_answer(rnd, 0, 3))
    assert (closed.iterations, closed.converged) == (2, False)
    capped = _round(cfg, feeder, stop=StopRule(1e-5, 1e-3, 1))  # converged at the cap: converged
    capped.begin_period()
    _answer(capped, 0, 1)
    assert _closed(_answer(capped, 0, 2, figures=0.0)).converged is True


def test_a_held_battery_is_not_awaited_and_counts_as_converged(cfg: SystemConfig, feeder: Feeder) -> None:
    """A hold sent before any period is kept for period 0; its battery is not awaited and counts as converged."""
    rnd = _round(cfg, feeder)
    assert rnd.on_setpoint(9, _hold(0)) == []  # before any period: kept for period 0
    rnd.begin_period()
    assert 9 not in rnd._awaited
    _answer(rnd, 0, 1, skip=(9,))
    closed = _closed(_answer(rnd, 0, 2, figures=0.0, skip=(9,)))
    assert closed.iterations == 1 and closed.converged and closed.held_units == (9,)
    assert closed.bess_mode == (HELD, *[OPTIMISED] * 6)
    assert closed.measurement.applied.p_pu[0] == 0.0 and closed.measurement.applied.q_pu[0] == 0.0


def test_every_battery_held_closes_the_period_at_round_1_with_nothing_awaited(cfg: SystemConfig,
                                                                              feeder: Feeder) -> None:
    """Every battery held: nothing is awaited, round 1 is applied and the period closes at 1."""
    rnd = _round(cfg, feeder)
    for b in cfg.bess.nodes:
        rnd.on_setpoint(b, _hold(0))
    out = rnd.begin_period()
    closed = _closed(out)
    assert (closed.iterations, closed.converged, closed.held_units) == (1, True, tuple(cfg.bess.nodes))
    assert [(m.period, m.iteration) for m in _msgs(out, ZoneMeasurement)] == [(0, 0)] * 7 + [(0, 1)] * 7


def test_setpoints_that_are_rejected_each_with_its_reason_and_topic(cfg: SystemConfig, feeder: Feeder) -> None:
    """docs/rounds.md's rejections of a setpoint, each on the battery's topic with its reason, and counted."""
    rnd = _round(cfg, feeder)
    assert rnd.on_setpoint(9, _sp(0, 1, 0)) == [Rejected(topics.setpoint(9), "no period is under way")]
    rnd.begin_period()
    p_max, s_max = float(cfg.bess.p_max_pu[0]), float(cfg.bess.s_max_pu[0])
    assert rnd.on_setpoint(99, _sp(0, 1, 0)) == [
        Rejected(topics.setpoint(99), "BESS 99 is not one of this feeder's [9, 10, 16, 21, 25, 27, 33]")]
    for p, q in ((p_max + 1e-6, 0.0), (-p_max - 1e-6, 0.0), (0.0, s_max + 1e-6), (0.0, -s_max - 1e-6)):
        assert rnd.on_setpoint(10, Setpoint(0, 1, 0.0, p, q, INF, INF)) == [
            Rejected(topics.setpoint(10), f"beyond the converter ratings: P={p:g}, Q={q:g}")]
    for key in ((0, 2), (1, 1)):
        assert rnd.on_setpoint(16, Setpoint(*key, 0.0, 0.0, 0.0, INF, INF)) == [
            Rejected(topics.setpoint(16), f"ahead of the round: {key} while the plant is at (0, 1)")]
    assert rnd.rejected == 8
    assert rnd.on_setpoint(21, Setpoint(0, 1, 0.0, p_max, s_max, INF, INF)) == []  # the ratings themselves: taken
    for n in (1, 2):
        assert rnd.on_setpoint(21, Setpoint(0, 1, 0.0, p_max, s_max, INF, INF)) == [] and rnd.duplicates == n
    assert rnd.on_setpoint(21, Setpoint(0, 1, 0.0, 0.0, 0.0, INF, INF)) == [
        Rejected(topics.setpoint(21), "a second, different setpoint for (0, 1)")]
    assert rnd.rejected == 9 and rnd.duplicates == 2 and rnd.late == 0
    closed = _closed(_answer(rnd, 0, 1, skip=(21,)) + _answer(rnd, 0, 2, figures=0.0))
    assert closed.rejected_messages == 9
    assert closed.measurement.applied.p_pu[3] == p_max  # the first setpoint of BESS 21, not the rejected one


def test_a_setpoint_of_a_round_that_moved_on_is_late_not_rejected_and_not_applied(cfg: SystemConfig,
                                                                                  feeder: Feeder) -> None:
    """A setpoint of a round that moved on is counted as late, neither rejected nor applied."""
    rnd = _round(cfg, feeder)
    rnd.begin_period()
    _answer(rnd, 0, 1)
    for n in (1, 2):
        assert rnd.on_setpoint(9, Setpoint(0, 1, 0.0, 0.2, 0.0, 0.0, 0.0)) == [] and rnd.late == n
    assert rnd.rejected == 0 and 9 in rnd._awaited  # still awaited for round 2
    closed = _closed(_answer(rnd, 0, 2, figures=0.0))
    assert closed.measurement.applied.p_pu[0] == P_CMD[0]


# --- holds ---------------------------------------------------------------------------------------------------
def test_a_hold_is_p_and_q_zero_through_the_limits_within_their_tolerances(cfg: SystemConfig, feeder: Feeder) -> None:
    """A hold is P within 1e-9 of the safe setpoint (here 0) and |Q| <= 1e-12; anything else is rejected."""
    rnd = _round(cfg, feeder)
    rnd.begin_period()
    for p, q in ((2e-9, 0.0), (0.0, 2e-12), (0.0, -2e-12)):
        (rej,) = rnd.on_setpoint(9, _hold(0, p, q))
        assert rej == Rejected(topics.setpoint(9), f"hold with P={p:g}, Q={q:g}: a controller stepping out leaves "
                                                   "P = Q = 0 within the limits")
    assert rnd.rejected == 3 and not rnd.held
    for b, (p, q) in zip((9, 10, 16), ((1e-9, 0.0), (0.0, 1e-12), (-1e-9, -1e-12)), strict=True):
        assert rnd.on_setpoint(b, _hold(0, p, q)) == [] and rnd.held[b] == (p, q)
    assert rnd._awaited == {21, 25, 27, 33}


def test_a_hold_of_a_battery_far_above_its_ceiling_is_its_send_back_or_zero(cfg: SystemConfig, feeder: Feeder) -> None:
    """Two periods' worth of rating above the ceiling P = 0 is outside the limits; the safe setpoint is +P_max.
    A hold of P_max (what the limits make of P = 0) or of exactly 0 is taken; anything else is not."""
    over = cfg.bess.soc_max[0] + 2 * cfg.bess.p_max_pu[0] * cfg.control.period_h / cfg.bess.energy_capacity_puh[0]
    rnd = _round(cfg, feeder, soc=float(over))
    rnd.begin_period()
    p_max = float(cfg.bess.p_max_pu[0])
    assert rnd.plant.safe().p_pu[0] == p_max
    for p in (p_max - 2e-9, 1e-11, -1e-11):
        assert isinstance(rnd.on_setpoint(9, _hold(0, p))[0], Rejected)
    assert rnd.on_setpoint(9, _hold(0, p_max - 1e-9)) == [] and rnd.held[9] == (p_max - 1e-9, 0.0)
    assert rnd.on_setpoint(10, _hold(0, 1e-12)) == [] and rnd.held[10] == (1e-12, 0.0)
    assert rnd.rejected == 3


def test_a_hold_is_keyed_to_this_period_or_the_one_before(cfg: SystemConfig, feeder: Feeder) -> None:
    """A hold keyed to this period or the one before (period 0 before any) is taken; others are rejected."""
    rnd = _round(cfg, feeder, NONE)
    (rej,) = rnd.on_setpoint(9, _hold(1))  # before any period only period 0
    assert rej == Rejected(topics.setpoint(9), "hold keyed to period 1 while the plant is at -1")
    assert rnd.on_setpoint(9, _hold(0)) == []
    rnd.begin_period()  # period 0 (closed at once): still only 0
    assert isinstance(rnd.on_setpoint(10, _hold(1))[0], Rejected) and rnd.on_setpoint(10, _hold(0)) == []
    for _ in range(3):
        rnd.begin_period()  # period 3 (closed)
    assert rnd.period == 3
    for t, ok in ((1, False), (2, True), (3, True), (4, False)):
        out = rnd.on_setpoint(16, _hold(t))
        assert (out == []) is ok, t
        if not ok:
            assert out == [Rejected(topics.setpoint(16), f"hold keyed to period {t} while the plant is at 3")]
    assert rnd.rejected == 4


def test_a_regular_setpoint_ends_a_hold_and_a_hold_completes_a_round(cfg: SystemConfig, feeder: Feeder) -> None:
    """A hold completes the round it was missing from; a regular setpoint of a later round ends it."""
    rnd = _round(cfg, feeder, round_deadline_s=2.0)
    rnd.begin_period(0.0)
    out = _answer(rnd, 0, 1, skip=(33,))
    assert not out and rnd.open
    out = rnd.on_setpoint(33, _hold(0), 3.0)  # the last one missing holds: the round is complete
    assert _msgs(out, ZoneMeasurement) and rnd.iteration == 2 and rnd._awaited == set(cfg.bess.nodes) - {33}
    assert rnd.on_tick(5.0) == []  # round 2 opened when the hold completed round 1
    out = rnd.on_setpoint(33, _sp(0, 2, 6, figures=0.0), 0.0)  # its controller is back within the round
    assert out == [] and 33 not in rnd.held
    closed = _closed(_answer(rnd, 0, 2, figures=0.0, skip=(33,)))
    assert closed.held_units == () and closed.bess_mode == (OPTIMISED,) * 7
    assert closed.measurement.applied.p_pu[6] == 0.0  # round 1 applied: the hold


# --- deadlines, fallback, rejoin ------------------------------------------------------------------------------
def test_the_round_deadline_is_inclusive_and_the_missing_go_to_volt_var_fallback(cfg: SystemConfig,
                                                                                 feeder: Feeder) -> None:
    """Open exactly ``round_deadline_s`` still waits; then the missing go to volt-var (P = 0, Q of last voltages)."""
    rnd = _round(cfg, feeder, round_deadline_s=2.0)
    rnd.begin_period(10.0)
    v0 = _twin(rnd, cfg, feeder).measure(np.zeros(7), np.zeros(7)).voltage_pu
    _answer(rnd, 0, 1, skip=(27, 10), now=11.0)
    assert rnd.on_tick(12.0) == []  # open exactly the deadline: still waiting
    out = rnd.on_tick(12.5)
    assert out[0] == DeadlineMissed(0, 1, (10, 27)) and rnd.fallback == {10, 27}
    assert rnd.iteration == 2 and len(_msgs(out, ZoneMeasurement)) == 7  # the round went on without them
    assert rnd._awaited == set(cfg.bess.nodes) - {10, 27}  # not waited for again
    twin = _twin(rnd, cfg, feeder)
    fb = twin.fallback(v0)
    applied = rnd._last.applied
    for z in (1, 5):
        assert applied.p_pu[z] == 0.0 and applied.q_pu[z] == fb.q_pu[z]  # volt-var from the round-0 voltages
    assert abs(applied.q_pu[1]) > 0.0 or abs(applied.q_pu[5]) > 0.0
    assert rnd.on_tick(14.0) == []  # the new round opened at 12.5
    v1 = rnd._last.voltage_pu
    _answer(rnd, 0, 2, skip=(27, 10), now=13.0, p=-P_CMD, q=-Q_CMD)  # round 2: the fallback from round 1's voltages
    fb2 = twin.fallback(v1)
    applied = rnd._last.applied
    assert not np.array_equal(fb2.q_pu[[1, 5]], fb.q_pu[[1, 5]])
    np.testing.assert_array_equal(applied.q_pu[[1, 5]], fb2.q_pu[[1, 5]])
    assert rnd.on_tick(15.0) == []  # round 3 opened at 13 s
    out = rnd.on_tick(15.1)  # nobody answers round 3: all in fallback, nothing awaited, the period closes at 2
    assert out[0] == DeadlineMissed(0, 3, (9, 16, 21, 25, 33))
    closed = _closed(out)
    assert closed.iterations == 2 and closed.bess_mode == (FALLBACK,) * 7
    np.testing.assert_array_equal(closed.measurement.applied.p_pu, applied.p_pu)


def test_the_deadline_and_resend_count_from_the_rounds_opening(cfg: SystemConfig, feeder: Feeder) -> None:
    """begin_period() and on_setpoint() without a clock reading open their rounds at 0 s."""
    rnd = _round(cfg, feeder, round_deadline_s=2.0)
    rnd.begin_period()
    assert rnd.on_tick(2.0) == [] and rnd.on_tick(2.25)[0] == DeadlineMissed(0, 1, tuple(cfg.bess.nodes))
    rnd = _round(cfg, feeder, round_deadline_s=2.0)
    rnd.begin_period(5.0)
    _answer(rnd, 0, 1, skip=(33,), now=5.5)
    rnd.on_setpoint(33, _sp(0, 1, 6))  # no clock reading: round 2 opens at 0 s
    assert rnd.on_tick(2.0) == [] and rnd.on_tick(2.25)[0] == DeadlineMissed(0, 2, tuple(cfg.bess.nodes))


def _fallen_back(cfg: SystemConfig, feeder: Feeder, b: int) -> PlantRound:
    """Period 0 under way at round 3 with BESS ``b`` in fallback since round 1 (its deadline missed)."""
    rnd = _round(cfg, feeder, round_deadline_s=1.0)
    rnd.begin_period(0.0)
    _answer(rnd, 0, 1, skip=(b,))
    assert rnd.on_tick(1.5)[0] == DeadlineMissed(0, 1, (b,))
    _answer(rnd, 0, 2, skip=(b,))
    assert rnd.iteration == 3 and b in rnd.fallback
    return rnd


def test_a_fallback_battery_is_taken_back_at_once_by_a_setpoint_of_the_round_under_way(cfg: SystemConfig,
                                                                                       feeder: Feeder) -> None:
    """A fallback battery's setpoint of the round under way is taken at once; the period still reports fallback."""
    rnd = _fallen_back(cfg, feeder, 27)
    assert rnd.on_setpoint(27, _sp(0, 3, 5), 2.0) == [] and 27 not in rnd.fallback and 27 in rnd._got
    closed = _closed(_answer(rnd, 0, 3, skip=(27,), p=P_CMD / 2) + _answer(rnd, 0, 4, figures=0.0))
    assert closed.iterations == 3 and closed.measurement.applied.p_pu[5] == P_CMD[5]  # its own setpoint applied
    assert closed.bess_mode[5] == FALLBACK  # in fallback in a round of the period
    rnd.begin_period(3.0)
    assert 27 in rnd._awaited


def test_a_late_setpoint_of_a_fallback_battery_rejoins_from_the_next_round(cfg: SystemConfig, feeder: Feeder) -> None:
    """A late setpoint of this period from a fallback battery: not late, not rejected, awaited from the next round."""
    for late in (Setpoint(0, 1, 0.0, 0.0, 0.0, INF, INF), Setpoint(0, 2, 0.0, 0.0, 0.0, INF, INF)):
        rnd = _fallen_back(cfg, feeder, 27)
        assert rnd.on_setpoint(27, late, 2.0) == [] and rnd.late == 0 and rnd.rejected == 0  # not merely late
        assert 27 in rnd.fallback and 27 not in rnd._awaited  # not in this round...
        _answer(rnd, 0, 3, skip=(27,))
        assert rnd._awaited == set(cfg.bess.nodes) and not rnd.fallback  # ...but in the next one


def test_a_fallback_battery_rejoins_with_the_period_before_not_older(cfg: SystemConfig, feeder: Feeder) -> None:
    """Rejoin: a setpoint of this period or the one before (also after its period closed), not of an older one."""
    rnd = _fallen_back(cfg, feeder, 27)
    _closed(_answer(rnd, 0, 3, figures=0.0, skip=(27,)))
    assert rnd.on_setpoint(27, Setpoint(0, 3, 0.0, 0.0, 0.0, INF, INF)) == []  # its period closed: rejoins
    assert rnd.rejected == 0 and rnd._rejoining == {27}
    rnd.begin_period(5.0)
    assert rnd._awaited == set(cfg.bess.nodes) and not rnd.fallback  # awaited from the start
    assert _fallen_back(cfg, feeder, 27).on_setpoint(27, Setpoint(1, 1, 0.0, 0.0, 0.0, INF, INF)) == [
        Rejected(topics.setpoint(27), "ahead of the round: (1, 1) while the plant is at (0, 3)")]
    rnd = _fallen_back(cfg, feeder, 27)
    _answer(rnd, 0, 3, figures=0.0, skip=(27,))
    (rej,) = rnd.on_setpoint(27, Setpoint(1, 1, 0.0, 0.0, 0.0, INF, INF))  # a period after the closed one
    assert rej == Rejected(topics.setpoint(27), "no period is under way")
    # in period 2: a setpoint of period 1 rejoins, one of period 0 is only late
    for t, rejoins in ((1, True), (0, False)):
        rnd = _round(cfg, feeder, round_deadline_s=1.0)
        for period in range(3):
            rnd.begin_period(10.0 * period)
            if period < 2:
                _answer(rnd, period, 1)
                _answer(rnd, period, 2, figures=0.0)
        rnd.fallback.add(27)  # as if its deadline had passed in round 1 of period 2
        rnd._awaited.discard(27)
        assert rnd.on_setpoint(27, Setpoint(t, 1, 0.0, 0.0, 0.0, INF, INF)) == []
        assert (rnd._rejoining == {27}, rnd.late) == (rejoins, 0 if rejoins else 1)


def test_a_battery_in_fallback_when_its_period_begins_is_reported_so_even_if_it_rejoins(cfg: SystemConfig,
                                                                                        feeder: Feeder) -> None:
    """The period's mode of a battery is fallback if it was in fallback in any round, from the period's start on."""
    rnd = _fallen_back(cfg, feeder, 27)
    _answer(rnd, 0, 3, figures=0.0, skip=(27,))
    rnd.begin_period(3.0)  # still in fallback: its controller said nothing
    assert 27 not in rnd._awaited
    assert rnd.on_setpoint(27, _sp(1, 1, 5)) == []  # back in round 1
    closed = _closed(_answer(rnd, 1, 1, skip=(27,)) + _answer(rnd, 1, 2, figures=0.0))
    assert closed.bess_mode == (*[OPTIMISED] * 5, FALLBACK, OPTIMISED)
    rnd.begin_period(4.0)
    closed = _closed(_answer(rnd, 2, 1) + _answer(rnd, 2, 2, figures=0.0))
    assert closed.bess_mode == (OPTIMISED,) * 7


# --- resends -------------------------------------------------------------------------------------------------
def test_a_late_round_repeats_its_opening_every_resend_interval_until_its_deadline(cfg: SystemConfig,
                                                                                   feeder: Feeder) -> None:
    """Every ``resend_after_s`` the zone measurements that opened the round go out again (not grid/state)."""
    rnd = _round(cfg, feeder, round_deadline_s=2.0, resend_after_s=0.25, publish_state=True)
    opening = rnd.begin_period(0.0)
    zone = [a for a in opening if isinstance(a, Send) and isinstance(a.message, ZoneMeasurement)]
    assert rnd.on_tick(0.24) == []
    assert rnd.on_tick(0.25) == zone and rnd.resent_rounds == 1  # the zone measurements only
    assert rnd.on_tick(0.3) == [] and rnd.on_tick(0.49) == []
    assert rnd.on_tick(0.5) == zone and rnd.resent_rounds == 1  # the same round: counted once
    assert rnd.on_tick(0.75) == zone and rnd.on_tick(2.0) == zone
    _answer(rnd, 0, 1, skip=(9,), now=1.0)
    assert rnd.on_tick(2.1)[0] == DeadlineMissed(0, 1, (9,))
    assert rnd.on_tick(2.3) == [] and rnd.iteration == 2
    again = rnd.on_tick(2.35)
    assert [(m.period, m.iteration) for m in _msgs(again, ZoneMeasurement)] == [(0, 1)] * 7
    assert len(again) == 7 and rnd.resent_rounds == 2


def test_a_late_centralised_round_repeats_its_grid_state(cfg: SystemConfig, feeder: Feeder) -> None:
    """A late centralised round repeats its grid/state; a closed period repeats nothing."""
    rnd = _round(cfg, feeder, CENTRALIZED, resend_after_s=0.5)
    opening = rnd.begin_period(1.0)
    assert rnd.on_tick(1.4) == [] and rnd.on_tick(1.5) == opening[1:] and len(opening) == 2
    assert rnd.on_tick(10.0) == opening[1:] and rnd.resent_rounds == 1
    _answer(rnd, 0, 1)
    assert rnd.on_tick(20.0) == []  # closed: nothing to repeat


# --- the period budget (real time) ---------------------------------------------------------------------------
def test_a_period_whose_time_is_up_closes_with_the_last_round_applied(cfg: SystemConfig, feeder: Feeder) -> None:
    """Real time: at ``period_budget_s`` after the period began it closes with the last round applied, not converged."""
    rnd = _round(cfg, feeder, period_budget_s=1.0)
    rnd.begin_period(5.0)
    _answer(rnd, 0, 1, now=5.6)
    m1 = rnd._last
    _answer(rnd, 0, 2, skip=(9,), now=5.8, p=P_CMD / 2)
    assert rnd.on_tick(5.99) == []  # the budget counts from the period's start, not the round's
    out = rnd.on_tick(6.0)
    closed = _closed(out)
    assert (closed.iterations, closed.converged) == (1, False) and not rnd.open
    np.testing.assert_array_equal(closed.measurement.applied.p_pu, m1.applied.p_pu)
    assert not [a for a in out if isinstance(a, DeadlineMissed)]


def test_a_period_whose_time_is_up_before_any_round_applies_this_rounds_setpoints(cfg: SystemConfig,
                                                                                  feeder: Feeder) -> None:
    """Time up before any round was applied: this round's setpoints, the missing in fallback, not converged."""
    for mode, done in ((DISTRIBUTED, 0), (CENTRALIZED, 1)):
        rnd = _round(cfg, feeder, mode, period_budget_s=1.0)
        rnd.begin_period(5.0)
        v = rnd._voltage.copy()
        _answer(rnd, 0, 1, skip=(27, 10))
        twin = _twin(rnd, cfg, feeder)
        out = rnd.on_tick(6.5)
        assert out[0] == DeadlineMissed(0, 1, (10, 27)) and rnd.fallback == {10, 27}
        closed = _closed(out)
        assert (closed.iterations, closed.converged) == (done, False)
        fb = twin.fallback(v)
        p, q = P_CMD.copy(), Q_CMD.copy()
        p[[1, 5]], q[[1, 5]] = fb.p_pu[[1, 5]], fb.q_pu[[1, 5]]
        np.testing.assert_array_equal(closed.measurement.applied.p_pu, twin.measure(p, q).applied.p_pu)
        np.testing.assert_array_equal(closed.measurement.applied.q_pu, twin.measure(p, q).applied.q_pu)
        assert closed.bess_mode == (OPTIMISED, FALLBACK, *[OPTIMISED] * 3, FALLBACK, OPTIMISED)
        buses = _msgs(out, BusVoltage)
        assert [(b.iteration, b.stamp_s) for b in buses] == ([] if mode == DISTRIBUTED else [(1, 1e-3)])


# --- the close -----------------------------------------------------------------------------------------------
def test_the_close_summarises_advances_the_batteries_and_reports_each_one(cfg: SystemConfig, feeder: Feeder) -> None:
    """A narrow band (1.03–1.045 p.u.) so that nodes are outside it on both sides, and BESS 33 asked for more Q than
    sqrt(S^2 - P^2) allows (within its S rating, so not rejected), so the limits clip it."""
    rnd = _round(cfg, feeder, n_periods=2, v_lower_pu=1.03, v_upper_pu=1.045)
    p, q = P_CMD.copy(), Q_CMD.copy()
    p[6], q[6] = 0.2, -0.25
    for t in (0, 1):
        rnd.begin_period(0.0)
        _answer(rnd, t, 1, p=p, q=q)
        twin = _twin(rnd, cfg, feeder)
        e0 = twin.energy_puh.copy()
        m = twin.measure(p, q)
        regulation = twin.regulation_cost_pu(m.applied.p_pu)
        out = _answer(rnd, t, 2, figures=0.0)
        closed = _closed(out)
        soc = (e0 - cfg.control.period_h * m.applied.p_pu) / cfg.bess.energy_capacity_puh
        np.testing.assert_array_equal(rnd.plant.energy_puh, e0 - cfg.control.period_h * m.applied.p_pu)
        stamp = 60.0 * t + 1e-3 + CLOSE_STAMP_S
        (summary,) = _msgs(out, PeriodSummary)
        assert (summary.period, summary.iteration, summary.stamp_s, summary.iterations) == (t, 0, stamp, 1)
        assert (summary.loss_eq13_pu, summary.loss_physical_pu, summary.regulation_cost_pu) == (
            m.flow.loss_eq13_pu, m.flow.loss_physical_pu, regulation)
        assert (summary.v_max_pu, summary.v_min_pu) == (float(m.voltage_pu.max()), float(m.voltage_pu.min()))
        assert summary.bess_nodes == list(cfg.bess.nodes) and summary.converged is True
        np.testing.assert_array_equal(summary.p_applied_pu, m.applied.p_pu)
        np.testing.assert_array_equal(summary.q_applied_pu, m.applied.q_pu)
        np.testing.assert_array_equal(summary.soc, soc)
        np.testing.assert_array_equal(summary.bess_mode, np.zeros(7))
        assert summary.optimum_objective_pu is None and summary.objective_gap_pu is None
        readings = [a for a in out if isinstance(a, Send) and isinstance(a.message, BatteryReading)]
        assert [a.topic for a in readings] == [topics.battery_state(b) for b in cfg.bess.nodes]
        for z, (a, b) in enumerate(zip(readings, cfg.bess.nodes, strict=True)):
            assert a.message == BatteryReading(t, stamp, b, float(soc[z]), float(m.applied.p_pu[z]))
            assert type(a.message.soc) is float and type(a.message.p_applied_pu) is float
        violations = count_outside(m.voltage_pu, 1.03, 1.045)
        assert (m.voltage_pu < 1.03).any() and (m.voltage_pu > 1.045).any() and violations < 37
        assert (closed.period, closed.iterations, closed.converged, closed.regulation_cost_pu) == (t, 1, True,
                                                                                                  regulation)
        assert (closed.voltage_violations, closed.plant_clipped_units, closed.held_units) == (violations, 1, ())
        assert (closed.bess_mode, closed.rejected_messages, closed.last, closed.objective_gap_pu) == (
            (OPTIMISED,) * 7, 0, t == 1, None)
        assert closed.measurement.applied.q_pu[6] == pytest.approx(-0.15)  # sqrt(0.25^2 - 0.2^2)
        assert out[-1] == (CaseComplete(2, 2) if t == 1 else closed)
        if t == 1:
            assert out[-3:-1] == [closed, ClockTick(stamp)] and rnd.done
    assert rnd.total_iterations == 2


def test_the_case_ends_after_n_periods_and_counts_every_iteration(cfg: SystemConfig, feeder: Feeder) -> None:
    """The case ends with period n_periods - 1 and counts every period's iterations; without n_periods it never ends."""
    rnd = _round(cfg, feeder, n_periods=3)
    for t, rounds in enumerate((2, 3, 2)):  # closes at 1, 2 and 1
        rnd.begin_period()
        for k in range(1, rounds):
            _answer(rnd, t, k)
        out = _answer(rnd, t, rounds, figures=0.0)
        closed = _closed(out)
        assert closed.iterations == rounds - 1 and closed.last is (t == 2) and rnd.done is (t == 2)
    assert out[-1] == CaseComplete(3, 4) and rnd.total_iterations == 4
    endless = _round(cfg, feeder, NONE)
    for _ in range(5):
        assert not _closed(endless.begin_period()).last
    assert not endless.done


def test_a_hold_wins_over_fallback_in_the_mode_of_a_battery(cfg: SystemConfig, feeder: Feeder) -> None:
    """A battery held after a fallback in the same period is reported held."""
    rnd = _fallen_back(cfg, feeder, 27)
    assert rnd.on_setpoint(27, _hold(0)) == [] and 27 in rnd.held
    closed = _closed(_answer(rnd, 0, 3, figures=0.0, skip=(27,)))
    assert closed.bess_mode[5] == HELD and closed.held_units == (27,)


def test_held_units_are_sorted_by_node(cfg: SystemConfig, feeder: Feeder) -> None:
    """``held_units`` lists the held batteries by node number, whatever the order their holds came in."""
    rnd = _round(cfg, feeder, NONE)
    for b in (33, 9, 21):
        rnd.on_setpoint(b, _hold(0))
    assert _closed(rnd.begin_period()).held_units == (9, 21, 33)


# --- the centralised optimum (the summary's gap) -------------------------------------------------------------
def _optimum(t: int, bess: list[int], p: np.ndarray, q: np.ndarray) -> PeriodOptimum:
    return PeriodOptimum(t, 0, 0.0, bess, p, q)


def test_an_optimum_of_the_period_under_way_gives_the_summary_its_gap(cfg: SystemConfig, feeder: Feeder) -> None:
    """The optimum of the period under way is evaluated on the plant's model: the summary's objective and gap."""
    rnd = _round(cfg, feeder, CENTRALIZED, n_periods=None)
    bess = list(cfg.bess.nodes)
    for t in (0, 1):
        rnd.begin_period()
        opt = _optimum(t, bess, P_CMD / 3, -Q_CMD)
        twin = _twin(rnd, cfg, feeder)
        if t == 0:
            assert rnd.on_optimum(opt) == [] and rnd.late_optima == 0
        objective = twin.objective_pu(twin.measure(P_CMD / 3, -Q_CMD))
        applied = twin.objective_pu(twin.measure(P_CMD, Q_CMD))
        out = _answer(rnd, t, 1)
        (summary,) = _msgs(out, PeriodSummary)
        closed = _closed(out)
        if t == 0:
            assert summary.optimum_objective_pu == objective and summary.objective_gap_pu == applied - objective
            assert closed.objective_gap_pu == applied - objective != 0.0
        else:  # period 0's optimum is not carried over
            assert summary.optimum_objective_pu is None and closed.objective_gap_pu is None


def test_optima_that_are_late_ahead_or_of_other_batteries(cfg: SystemConfig, feeder: Feeder) -> None:
    """An optimum of a closed period is counted late; one ahead of the plant or for other batteries is rejected."""
    rnd = _round(cfg, feeder, NONE)
    bess, z = list(cfg.bess.nodes), np.zeros(7)
    assert rnd.on_optimum(_optimum(0, bess, z, z)) == [Rejected(topics.PERIOD_OPTIMUM,
                                                                "period 0 ahead of the plant's -1")]
    rnd.begin_period()  # period 0, closed at once
    for n in (1, 2):
        assert rnd.on_optimum(_optimum(0, bess, z, z)) == [] and rnd.late_optima == n  # its period closed
    assert rnd.on_optimum(_optimum(1, bess, z, z)) == [Rejected(topics.PERIOD_OPTIMUM,
                                                                "period 1 ahead of the plant's 0")]
    (rej,) = rnd.on_optimum(_optimum(0, bess[::-1], z, z))
    assert rej == Rejected(topics.PERIOD_OPTIMUM, f"BESS {bess[::-1]}, expected {bess}")
    assert rnd.rejected == 3
    dist = _round(cfg, feeder)
    dist.begin_period()
    _answer(dist, 0, 1)
    _answer(dist, 0, 2, figures=0.0)
    dist.begin_period()
    assert dist.on_optimum(_optimum(0, bess, z, z)) == [] and dist.late_optima == 1  # the period before
    assert _closed(_answer(dist, 1, 1) + _answer(dist, 1, 2, figures=0.0)).objective_gap_pu is None


# --- live changes --------------------------------------------------------------------------------------------
def test_a_retune_takes_effect_at_the_next_period_boundary(cfg: SystemConfig, feeder: Feeder) -> None:
    """A retune applies at the next ``begin_period``: band, K on the plant (kept if None), ``retuned_at``."""
    rnd = _round(cfg, feeder, CENTRALIZED)
    assert rnd.retuned_at is None
    rnd.begin_period()
    new = rnd.settings.with_live(retuned(cfg, {"v_upper_pu": 1.0, "soc_weight_k": 7.0}))
    rnd.retune(new)
    assert rnd.settings.v_upper_pu == cfg.v_upper_pu and rnd.plant.soc_weight_k == cfg.soc_weight_k
    before = _closed(_answer(rnd, 0, 1))
    assert before.voltage_violations == count_outside(before.measurement.voltage_pu, cfg.v_lower_pu, cfg.v_upper_pu)
    rnd.begin_period()
    assert rnd.settings is new and rnd.retuned_at == 1 and rnd.plant.soc_weight_k == 7.0
    twin = _twin(rnd, cfg, feeder)
    closed = _closed(_answer(rnd, 1, 1))
    assert closed.voltage_violations == count_outside(closed.measurement.voltage_pu, cfg.v_lower_pu, 1.0) > 0
    assert closed.regulation_cost_pu == twin.regulation_cost_pu(closed.measurement.applied.p_pu)
    rnd.begin_period()
    assert rnd.retuned_at == 1  # nothing new: unchanged
    rnd.plant.soc_weight_k = 3.0
    rnd.retune(dataclasses.replace(new, soc_weight_k=None, v_upper_pu=1.04))
    _answer(rnd, 2, 1)
    rnd.begin_period()
    assert rnd.plant.soc_weight_k == 3.0 and rnd.retuned_at == 3 and rnd.settings.v_upper_pu == 1.04


def test_a_retune_cannot_change_the_mode_or_the_batteries(cfg: SystemConfig, feeder: Feeder) -> None:
    """The mode and the batteries of a running feeder cannot change."""
    rnd = _round(cfg, feeder)
    for change in ({"mode": CENTRALIZED}, {"bess_nodes": tuple(cfg.bess.nodes[:-1])}):
        with pytest.raises(ProtocolError, match=r"^retune: the mode and the BESS of a running feeder cannot change$"):
            rnd.retune(dataclasses.replace(rnd.settings, **change))
    rnd.retune(dataclasses.replace(rnd.settings, round_deadline_s=1.0))
    assert rnd._retuned is not None


# --- the centralised mode ------------------------------------------------------------------------------------
def test_a_centralised_period_closes_at_round_1_not_converged_with_a_battery_in_fallback(cfg: SystemConfig,
                                                                                         feeder: Feeder) -> None:
    """Centralised: close at 1 with the bus voltages sent first; converged unless a battery fell back."""
    rnd = _round(cfg, feeder, CENTRALIZED, round_deadline_s=1.0)
    rnd.begin_period(0.0)
    out = _answer(rnd, 0, 1)
    closed = _closed(out)
    assert (closed.iterations, closed.converged) == (1, True)
    (bus,) = _msgs(out, BusVoltage)  # the centralised plant sends its voltages at the close
    assert (bus.period, bus.iteration, bus.stamp_s, bus.bus_voltage_nodes) == (0, 1, 1e-3, list(range(1, 38)))
    np.testing.assert_array_equal(bus.bus_voltage_pu, closed.measurement.voltage_pu)
    assert out.index(next(a for a in out if isinstance(a, Send) and a.message is bus)) == 0
    rnd.begin_period(5.0)
    _answer(rnd, 1, 1, skip=(16,))
    out = rnd.on_tick(6.5)
    assert out[0] == DeadlineMissed(1, 1, (16,))
    closed = _closed(out)
    assert (closed.iterations, closed.converged, closed.bess_mode[2]) == (1, False, FALLBACK)


def test_the_fallback_uses_the_last_measured_voltages_flat_before_any_measurement(cfg: SystemConfig,
                                                                                  feeder: Feeder) -> None:
    """A centralised plant measures only at the close: its first period's fallback sees the flat 1 p.u. (Q = 0
    in the volt-var dead band), a later one the voltages of the last close."""
    rnd = _round(cfg, feeder, CENTRALIZED, round_deadline_s=1.0)
    rnd.begin_period(0.0)
    closed = _closed(rnd.on_tick(1.5))
    assert closed.bess_mode == (FALLBACK,) * 7 and not closed.measurement.applied.q_pu.any()
    rnd.fallback.clear()
    rnd.begin_period(2.0)
    first = _closed(_answer(rnd, 1, 1, p=np.full(7, 0.2), q=np.full(7, 0.15)))  # raises the voltages
    rnd.begin_period(4.0)
    twin = _twin(rnd, cfg, feeder)
    closed = _closed(rnd.on_tick(5.5))
    expected = twin.fallback(first.measurement.voltage_pu).q_pu
    assert expected.any() and (expected < 0).all()  # above the dead band: absorbing
    np.testing.assert_array_equal(closed.measurement.applied.q_pu, expected)


# --- the zone machine: a NaN figure leaves as +inf (control/rounds.py) ---------------------------------------
def test_a_nan_residual_of_the_dual_update_leaves_the_zone_as_inf(cfg: SystemConfig, feeder: Feeder) -> None:
    """A NaN base injection at a free node of zone 9 (node 4; handed over in process, the wire refuses it) makes
    the minimiser's P there NaN, so the primal residual of the next update is NaN (Python's ``max`` keeps a NaN
    first argument). The setpoint must carry ``+inf`` ("not yet converged"), never NaN."""
    from bess_dist_ctrl.control.inprocess import zone_rounds

    opening = _round(cfg, feeder).begin_period()
    m0 = next(a.message for a in opening if isinstance(a, Send) and a.topic == topics.zone_measurement(9))
    assert m0.zone_nodes[0] == 4 and 4 not in cfg.bess.nodes
    p_base = m0.p_base_pu.copy()
    p_base[0] = math.nan
    m = dataclasses.replace(m0, p_base_pu=p_base)
    zone = next(z for z in zone_rounds(cfg, feeder, DISTRIBUTED) if z.bess_node == 9)
    zone.neighbour_timeout_s = 1.0
    zone.on_measurement(m, 0.0)
    assert _msgs(zone.on_tick(2.0), Setpoint)  # round 1, both neighbours passed over
    out = zone.on_measurement(dataclasses.replace(m, iteration=1), 3.0)  # the first dual update
    assert math.isnan(zone.report[1])  # what update() returned
    (sp,) = _msgs(out, Setpoint)  # the silent neighbours are not waited for: it comes with the measurement
    assert sp.iteration == 2 and sp.primal_residual_pu == INF and sp.max_voltage_change_pu == INF
    assert math.isfinite(sp.p_setpoint_pu) and math.isfinite(sp.q_setpoint_pu)


def test_a_nan_minimiser_at_the_bess_node_is_not_reported_converged(cfg: SystemConfig, feeder: Feeder) -> None:
    """Zone 27 (one node, the BESS's, no free nodes) with a NaN base injection handed over in process: its
    minimiser's P is NaN (the limits send P = 0 and count it), and no figure of its updates meets the stop rule.
    Found by this campaign: the residual was Python's max() of its terms, which keeps a NaN only where it comes
    first, so this zone reported residual 0 and dV 0, converged."""
    from bess_dist_ctrl.control.inprocess import zone_rounds

    opening = _round(cfg, feeder).begin_period()
    m0 = next(a.message for a in opening if isinstance(a, Send) and a.topic == topics.zone_measurement(27))
    m = dataclasses.replace(m0, p_base_pu=np.full(1, math.nan))
    zone = next(z for z in zone_rounds(cfg, feeder, DISTRIBUTED) if z.bess_node == 27)
    zone.neighbour_timeout_s = 1.0
    zone.on_measurement(m, 0.0)
    sent = _msgs(zone.on_tick(2.0), Setpoint)
    for k in (1, 2):
        sent += _msgs(zone.on_measurement(dataclasses.replace(m, iteration=k), 3.0 + k), Setpoint)
    assert [sp.iteration for sp in sent] == [1, 2, 3] and zone.stats["non_finite_replaced"] == 3
    assert not any(cfg.control.stop_rule.met(sp.max_voltage_change_pu, sp.primal_residual_pu) for sp in sent)
