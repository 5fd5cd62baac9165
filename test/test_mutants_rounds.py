"""Tests written for the survivors of the mutation campaign of the round machines (``control/rounds.py``).

ROS-free and fast: the machines are driven directly with hand-made messages and a hand-set clock; the
expectations come from the module docstring and the protocol rules, not from a run of the code."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bess_dist_ctrl.control.inprocess import ModeRunner, zone_rounds
from bess_dist_ctrl.control.rounds import (
    CentralReport,
    CentralRound,
    DualBounds,
    NeighboursMissing,
    PlantLost,
    ZonePeriodReport,
    ZoneRound,
)
from bess_msgs_py import topics
from bess_msgs_py.messages import GridState, Multipliers, Setpoint, ZoneMeasurement
from bess_msgs_py.protocol import HOLD_ITERATION
from grid_sim_node.feeder import Feeder
from grid_sim_node.rounds import Rejected, Send
from grid_sim_node.scenario import static_injections


@pytest.fixture(scope="module")
def first_measurements(cfg):
    """The plant's opening measurement of period 0 for every zone, keyed by BESS node."""
    runner = ModeRunner(cfg, Feeder(cfg.buses), "distributed", "lindistflow", cfg.static.soc_initial,
                        lambda t: static_injections(cfg), n_periods=1)
    return {a.topic: a.message for a in runner.round.begin_period() if isinstance(a, Send)}


def _zones(cfg, feeder) -> dict[int, ZoneRound]:
    return {z.bess_node: z for z in zone_rounds(cfg, feeder, "distributed")}


def _m(first_measurements, bess: int, period: int = 0, iteration: int = 0, **changes) -> ZoneMeasurement:
    m0 = first_measurements[topics.zone_measurement(bess)]
    return dataclasses.replace(m0, period=period, iteration=iteration, **changes)


def _packet(zone: ZoneRound, period: int, iteration: int, nu: float = 0.0, rho: float = 0.0) -> Multipliers:
    """A packet as ``zone`` sends it: its boundary nodes, the given values everywhere."""
    n = len(zone.model.boundary_node_numbers)
    return Multipliers(period, iteration, 0.0, list(zone.model.boundary_node_numbers), np.full(n, nu),
                       np.full(n, rho))


def _sends(actions, kind=None) -> list:
    return [a.message for a in actions if isinstance(a, Send) and (kind is None or isinstance(a.message, kind))]


def _rejected(actions) -> list:
    return [a for a in actions if isinstance(a, Rejected)]


# --- the zone: the plant's watchdog --------------------------------------------------------------------------
def test_the_plant_watchdog_fires_strictly_after_the_timeout_once_with_the_silence_measured(cfg, feeder,
                                                                                               first_measurements):
    zone = _zones(cfg, feeder)[27]
    zone.plant_timeout_s = 4.0
    zone.on_measurement(_m(first_measurements, 27), 10.0)
    assert zone.on_tick(14.0) == []  # silent exactly the timeout: not yet lost
    assert zone.on_tick(14.5) == [PlantLost(27, 0, 4.5)]
    assert zone.plant_lost and zone.on_tick(30.0) == []  # reported once


def test_a_repeated_measurement_feeds_the_watchdog(cfg, feeder, first_measurements):
    zone = _zones(cfg, feeder)[27]
    zone.plant_timeout_s = 4.0
    m0 = _m(first_measurements, 27)
    first = zone.on_measurement(m0, 0.0)
    assert zone.on_measurement(m0, 3.0) == first  # the plant repeats the round: heard at 3 s
    assert zone.on_tick(6.0) == []
    assert zone.on_tick(7.5) == [PlantLost(27, 0, 4.5)]


def test_a_deactivated_zone_runs_no_watchdog_and_no_deadline(cfg, feeder, first_measurements):
    zone = _zones(cfg, feeder)[27]
    zone.plant_timeout_s, zone.neighbour_timeout_s = 4.0, 1.0
    zone.on_measurement(_m(first_measurements, 27), 0.0)
    zone.deactivate(0.5)
    assert zone.on_tick(100.0) == []


# --- the zone: the neighbour deadline ----------------------------------------------------------------------
def test_the_neighbour_deadline_is_inclusive_and_each_miss_is_counted(cfg, feeder, first_measurements):
    """A one-node zone (BESS 27, its only neighbour BESS 25): the deadline passes a silent neighbour over, the
    next round does not wait for it, and once it speaks again it is waited for (and missed) again."""
    zone = _zones(cfg, feeder)[27]
    zone.neighbour_timeout_s = 5.0
    assert not _sends(zone.on_measurement(_m(first_measurements, 27), 100.0), Setpoint)
    assert zone.on_tick(105.0) == []  # exactly the timeout: still waiting
    out = zone.on_tick(105.5)
    assert out[0] == NeighboursMissing(27, 0, 1, (25,))
    (sp,) = _sends(out, Setpoint)
    assert (sp.period, sp.iteration) == (0, 1) and zone.stats["missing_neighbour_events"] == 1
    # the silent neighbour is not waited for: the next round's setpoint comes with its measurement
    (sp2,) = _sends(zone.on_measurement(_m(first_measurements, 27, iteration=1), 106.0), Setpoint)
    assert sp2.iteration == 2
    assert zone.on_multipliers(25, _packet(_zones(cfg, feeder)[25], 0, 2), 106.1) == []  # it speaks again
    assert not _sends(zone.on_measurement(_m(first_measurements, 27, iteration=2), 107.0), Setpoint)
    assert zone.on_tick(112.0) == []
    out = zone.on_tick(112.5)
    assert out[0] == NeighboursMissing(27, 0, 3, (25,)) and zone.stats["missing_neighbour_events"] == 2


def test_only_the_silent_neighbours_are_reported_missing(cfg, feeder, first_measurements):
    zones = _zones(cfg, feeder)
    zone = zones[9]  # neighbours 10 and 25
    zone.neighbour_timeout_s = 1.0
    zone.on_measurement(_m(first_measurements, 9), 0.0)
    assert zone.on_multipliers(10, _packet(zones[10], 0, 1), 0.1) == []  # 25 is still awaited
    out = zone.on_tick(2.0)
    assert out[0] == NeighboursMissing(9, 0, 1, (25,))
    assert [sp.iteration for sp in _sends(out, Setpoint)] == [1]


# --- the zone: neighbour packets ---------------------------------------------------------------------------
def test_a_packet_on_the_bounds_is_taken_and_one_beyond_them_is_rejected_with_its_topic(cfg, feeder,
                                                                                          first_measurements):
    zones = _zones(cfg, feeder)
    zone, sender = zones[27], zones[25]
    b = DualBounds.from_config(cfg, feeder)
    nu_bound = b.nu + cfg.control.period_h * b.kappa  # |nu - dT kappa| <= nu + dT kappa_max
    zone.on_measurement(_m(first_measurements, 27), 0.0)
    assert _sends(zone.on_multipliers(25, _packet(sender, 0, 1, nu=nu_bound, rho=-b.rho), 0.0), Setpoint)
    assert zone.rejected == 0
    zone.on_measurement(_m(first_measurements, 27, iteration=1), 0.0)
    # well inside nu + dT kappa, but beyond nu + dT / kappa
    assert _sends(zone.on_multipliers(25, _packet(sender, 0, 2, nu=-0.75 * nu_bound), 0.0), Setpoint)
    for nu, rho in ((math.nextafter(nu_bound, math.inf), 0.0), (0.0, math.nextafter(-b.rho, -math.inf))):
        (rej,) = zone.on_multipliers(25, _packet(sender, 0, 3, nu=nu, rho=rho), 0.0)
        assert rej.topic == topics.multipliers(25) and rej.reason.startswith("multipliers beyond the bounds")
    assert zone.rejected == 2 and zone.stats["rejected_this_period"] == 2


def test_a_packet_that_is_not_a_number_is_rejected_by_the_machine_itself(cfg, feeder, first_measurements):
    """A NaN handed over in process (no message decode in between) is refused by the bounds check too: every
    comparison with NaN is false, so the check asks "within", not "beyond"."""
    zones = _zones(cfg, feeder)
    zone, sender = zones[27], zones[25]
    zone.on_measurement(_m(first_measurements, 27), 0.0)
    for nu, rho in ((math.nan, 0.0), (0.0, math.nan)):
        (rej,) = zone.on_multipliers(25, _packet(sender, 0, 1, nu=nu, rho=rho), 0.0)
        assert isinstance(rej, Rejected) and rej.topic == topics.multipliers(25) and "not numbers" in rej.reason
    assert zone.rejected == 2 and not zone._packets


def test_packets_from_strangers_or_lacking_nodes_are_rejected_on_their_own_topic(cfg, feeder):
    zones = _zones(cfg, feeder)
    zone = zones[27]
    (rej,) = zone.on_multipliers(33, _packet(zones[33], 0, 1), 0.0)
    assert rej == Rejected(topics.multipliers(33), "BESS 33 is not a neighbour of zone 27")
    (rej,) = zone.on_multipliers(25, Multipliers(0, 1, 0.0, [3], np.zeros(1), np.zeros(1)), 0.0)
    assert rej.topic == topics.multipliers(25) and "lacks boundary nodes [25]" in rej.reason


def test_a_packet_two_periods_ahead_is_rejected_from_period_0_on_and_the_next_period_is_kept(cfg, feeder,
                                                                                           first_measurements):
    zones = _zones(cfg, feeder)
    zone = zones[27]
    assert zone.on_multipliers(25, _packet(zones[25], 7, 1), 0.0) == []  # no period yet: anything is kept
    zone.on_measurement(_m(first_measurements, 27), 0.0)
    (rej,) = zone.on_multipliers(25, _packet(zones[25], 2, 1), 0.0)
    assert rej == Rejected(topics.multipliers(25), "keyed to period 2, beyond the next one (1)")
    assert zone.on_multipliers(25, _packet(zones[25], 1, 1), 0.0) == [] and zone.rejected == 1


# --- the zone: holds, activation, reports ------------------------------------------------------------------
def test_a_hold_before_any_measurement_is_zero_for_period_0(cfg, feeder):
    zone = _zones(cfg, feeder)[27]
    assert zone.deactivate(3.5) == [Send(topics.setpoint(27), Setpoint(0, HOLD_ITERATION, 3.5, 0.0, 0.0, 0.0, 0.0))]
    assert zone.active is False and zone.period_report().period == -1
    assert zone.activate() == []  # no period to report


def test_a_hold_of_a_battery_far_above_its_ceiling_sends_it_back_at_full_rating(cfg, feeder, first_measurements):
    """P = 0 is outside the limits of a battery two periods' worth of its rating above its SoC ceiling: the hold
    is P clipped into them, the full discharge rating (``power_bounds``: both bounds are +P_max)."""
    zone = _zones(cfg, feeder)[27]
    z = cfg.bess.nodes.index(27)
    lim = zone.limits
    energy = lim.energy_max_puh + 2 * lim.p_max * cfg.control.period_h
    zone.on_measurement(_m(first_measurements, 27, period=4, energy_puh=energy), 0.0)
    (hold,) = zone.deactivate(9.0)
    assert hold == Send(topics.setpoint(27), Setpoint(4, HOLD_ITERATION, 9.0, float(cfg.bess.p_max_pu[z]), 0.0,
                                                      0.0, 0.0))


def test_the_period_report_names_the_zone_and_counts_its_rejections(cfg, feeder, first_measurements):
    zone = _zones(cfg, feeder)[27]
    zone.on_measurement(_m(first_measurements, 27), 0.0)
    for _ in range(2):
        (rej,) = zone.on_measurement(_m(first_measurements, 27, iteration=1, bus_voltage_pu=np.array([2.0])), 0.0)
        assert rej.topic == topics.zone_measurement(27)
    report = zone.period_report()
    assert (report.bess_node, report.period, report.rejected_messages) == (27, 0, 2)
    assert report.stats["rejected_this_period"] == 2 and report.stats is not zone.stats
    assert isinstance(report, ZonePeriodReport) and report.stats == zone.stats
    zone.activate()
    assert zone.period == -1 and zone.period_report().period == -1


# --- the zone: catch-up and retune -------------------------------------------------------------------------
def test_the_catch_up_ends_at_its_deadline_and_the_zone_then_keeps_its_deadlines(cfg, feeder, first_measurements):
    zone = _zones(cfg, feeder)[27]
    zone.plant_timeout_s, zone.catch_up_s, zone.neighbour_timeout_s = 4.0, 0.5, 1.0
    zone.on_measurement(_m(first_measurements, 27), 0.0)
    assert zone.on_tick(5.0) == [PlantLost(27, 0, 5.0)]
    assert zone.on_measurement(_m(first_measurements, 27, period=3, iteration=1), 6.0) == []
    followed = zone.on_tick(6.5)  # exactly catch_up_s after the first: follow it
    assert [(m.period, m.iteration) for m in _sends(followed)] == [(3, 2)] and zone.period == 3
    assert zone.on_tick(7.5) == []  # 1 s after the measurement: not past the neighbour deadline
    assert zone.on_tick(7.6)[0] == NeighboursMissing(27, 3, 2, (25,))
    assert zone.on_tick(10.0) == []  # heard at 6.5 s: the watchdog is fed by the measurement followed
    assert zone.on_tick(10.6) == [PlantLost(27, 3, pytest.approx(4.1))]


def test_a_retune_keeps_the_timeouts_not_given_and_takes_the_stop_rule_at_the_next_period(cfg, feeder,
                                                                                         first_measurements):
    from grid_sim_node.config import retuned

    zone = _zones(cfg, feeder)[27]
    zone.neighbour_timeout_s, zone.plant_timeout_s = 5.0, 9.0
    zone.on_measurement(_m(first_measurements, 27), 0.0)
    assert zone.retuned_at is None  # never retuned
    new = retuned(cfg, {"max_iterations": 50})
    zone.retune(new)
    assert zone.stop == cfg.control.stop_rule  # not before the period boundary
    zone.on_measurement(_m(first_measurements, 27, period=1), 0.0)
    assert zone.stop == new.control.stop_rule and zone.stop.max_iterations == 50 and zone.retuned_at == 1
    assert (zone.neighbour_timeout_s, zone.plant_timeout_s) == (5.0, 9.0)
    zone.retune(new, plant_timeout_s=2.0)
    zone.on_measurement(_m(first_measurements, 27, period=2), 0.0)
    assert (zone.neighbour_timeout_s, zone.plant_timeout_s) == (5.0, 2.0)


# --- the central controller --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def grid_state(cfg):
    runner = ModeRunner(cfg, Feeder(cfg.buses), "centralized", "lindistflow", cfg.static.soc_initial,
                        lambda t: static_injections(cfg), n_periods=1)
    return next(a.message for a in runner.round.begin_period() if isinstance(a, Send)
                and isinstance(a.message, GridState))


def _central(cfg, feeder, reference: bool = False) -> CentralRound:
    return CentralRound(cfg, feeder, reference=reference)


def test_the_central_watchdog_fires_strictly_after_the_timeout_once_and_then_follows_any_period(cfg, feeder,
                                                                                                grid_state):
    central = _central(cfg, feeder)
    central.plant_timeout_s = 4.0
    assert central.on_tick(1e9) == []  # never heard of a plant: nothing lost
    assert central.rejected == 0 and central.repeats_answered == 0 and not central.plant_lost
    central.on_state(dataclasses.replace(grid_state, period=5), 10.0)
    assert central.on_tick(14.0) == []  # silent exactly the timeout
    assert central.on_tick(14.5) == [PlantLost(0, -1, 4.5)]
    assert central.plant_lost and central.on_tick(30.0) == []  # once
    out = central.on_state(dataclasses.replace(grid_state, period=0), 31.0)  # a restarted plant: period 0 again
    assert not _rejected(out) and not central.plant_lost and central.last_period == 0
    assert central.on_tick(35.0) == [] and central.on_tick(35.5) == [PlantLost(0, -1, 4.5)]
    central.on_state(dataclasses.replace(grid_state, period=1), 40.0)
    central.deactivate(41.0)
    assert central.on_tick(100.0) == []  # a deactivated controller watches nothing
    assert central.activate() == [] and central.active is True


def test_the_central_answers_setpoints_keyed_to_the_state_and_reports_the_solve(cfg, feeder, grid_state):
    central = _central(cfg, feeder)
    st = dataclasses.replace(grid_state, period=0, stamp_s=12.5)
    out = central.on_state(st, 1.0)
    sends = [a for a in out if isinstance(a, Send)]
    assert [s.topic for s in sends] == [topics.setpoint(b) for b in cfg.bess.nodes]
    for z, s in enumerate(sends):
        sp = s.message
        assert (sp.period, sp.iteration, sp.stamp_s, sp.max_voltage_change_pu, sp.primal_residual_pu) == (
            0, 1, 12.5, 0.0, 0.0)
        assert abs(sp.p_setpoint_pu) <= cfg.bess.p_max_pu[z] + 1e-12
    (report,) = [a for a in out if isinstance(a, CentralReport)]
    assert (report.period, report.status, report.elastic, report.clipped_units, report.rejected_messages) == (
        0, "solved", False, 0, 0)
    assert out[-1] is report and report.solve_ms > 0
    # the plant repeats the period: the same setpoints, no report, no new solve
    assert central.on_state(st, 2.0) == sends and central.repeats_answered == 1
    assert central.on_state(st, 2.0) == sends and central.repeats_answered == 2
    (rej,) = central.on_state(dataclasses.replace(st, period=-3), 3.0)
    assert rej.topic == topics.GRID_STATE and rej.reason.startswith("stale: period -3")
    (rej,) = central.on_state(dataclasses.replace(st, period=1, bess_nodes=list(cfg.bess.nodes)[:-1]), 3.0)
    assert rej == Rejected(topics.GRID_STATE, "node or BESS list differs from the configuration")
    (rej,) = central.on_state(dataclasses.replace(st, period=1, state_nodes=list(range(1, cfg.buses.n_nodes))), 3.0)
    assert central.rejected == 3
    report = [a for a in central.on_state(dataclasses.replace(st, period=1), 4.0) if isinstance(a, CentralReport)]
    assert report[0].rejected_messages == 3


def test_a_first_state_of_period_0_is_solved_not_taken_for_a_repeat(cfg, feeder, grid_state):
    central = _central(cfg, feeder)
    out = central.on_state(dataclasses.replace(grid_state, period=0), 0.0)
    assert any(isinstance(a, CentralReport) for a in out) and central.repeats_answered == 0


def test_the_central_hold_is_zero_for_every_battery_keyed_to_the_last_period(cfg, feeder, grid_state):
    central = _central(cfg, feeder)
    holds = central.deactivate(2.5)
    assert holds == [Send(topics.setpoint(b), Setpoint(0, HOLD_ITERATION, 2.5, 0.0, 0.0, 0.0, 0.0))
                     for b in cfg.bess.nodes]
    assert central.active is False and central.on_state(grid_state, 3.0) == []
    central.activate()
    central.on_state(dataclasses.replace(grid_state, period=6), 4.0)
    assert [s.message.period for s in central.deactivate(5.0)] == [6] * len(cfg.bess.nodes)
    reference = _central(cfg, feeder, reference=True)
    assert reference.deactivate(1.0) == [] and reference.active is False


def test_a_central_retune_takes_effect_at_the_next_period(cfg, feeder, grid_state):
    from grid_sim_node.config import retuned

    live = retuned(cfg, {"soc_weight_k": 20 * cfg.soc_weight_k})
    central, fresh = _central(cfg, feeder), _central(live, feeder)
    central.on_state(dataclasses.replace(grid_state, period=0), 0.0)
    central.retune(live)
    assert central.cfg is cfg and central.retuned_at is None
    st = dataclasses.replace(grid_state, period=1)
    out = [a.message for a in central.on_state(st, 1.0) if isinstance(a, Send)]
    ref = [a.message for a in fresh.on_state(st, 1.0) if isinstance(a, Send)]
    assert central.cfg is live and central.retuned_at == 1
    np.testing.assert_allclose([m.p_setpoint_pu for m in out], [m.p_setpoint_pu for m in ref], atol=1e-9)


def test_a_reference_answers_the_optimum_keyed_to_round_0_with_the_states_stamp(cfg, feeder, grid_state):
    reference, central = _central(cfg, feeder, reference=True), _central(cfg, feeder)
    st = dataclasses.replace(grid_state, period=2, stamp_s=7.25)
    out = reference.on_state(st, 0.0)
    (opt,) = _sends(out)
    assert out[0].topic == topics.PERIOD_OPTIMUM and (opt.period, opt.iteration, opt.stamp_s) == (2, 0, 7.25)
    assert opt.bess_nodes == list(cfg.bess.nodes)
    setpoints = _sends(central.on_state(st, 0.0))
    np.testing.assert_array_equal(opt.p_optimum_pu, [s.p_setpoint_pu for s in setpoints])
    np.testing.assert_array_equal(opt.q_optimum_pu, [s.q_setpoint_pu for s in setpoints])


# --- the zone: measurements --------------------------------------------------------------------------------
def test_the_plausible_voltage_range_is_inclusive_and_rejections_name_the_zones_topic(cfg, feeder,
                                                                                      first_measurements):
    zone = _zones(cfg, feeder)[9]
    n = len(zone.zone_nodes)
    m0 = _m(first_measurements, 9)
    (rej,) = zone.on_measurement(dataclasses.replace(m0, zone_nodes=[*m0.zone_nodes[:-1], 37]), 0.0)
    assert rej.topic == topics.zone_measurement(9)
    for bad in (0.5 - 1e-9, 1.5 + 1e-9):
        (rej,) = zone.on_measurement(dataclasses.replace(m0, bus_voltage_pu=np.full(n, bad)), 0.0)
        assert rej.topic == topics.zone_measurement(9) and "plausible" in rej.reason
    edges = np.linspace(0.5, 1.5, n)  # both ends of the plausible range: a (strange) feeder's, not rejected
    assert not _rejected(zone.on_measurement(dataclasses.replace(m0, bus_voltage_pu=edges), 0.0))
    assert zone.period == 0 and zone.rejected == 3


# --- the bounds of the multipliers -------------------------------------------------------------------------
def test_the_dual_bounds_are_factor_times_the_physical_scales(cfg, feeder):
    """theta: the largest total injection (every load, every PV, every BESS rating); nu and rho: voltages, the
    largest path resistance or reactance times the P or Q scale; kappa: nu over the period (it enters as dT kappa)."""
    f = cfg.control.dual_bound_factor
    p_scale = (sum(abs(float(x)) for x in cfg.buses.p_load_peak_pu) + len(cfg.pv_nodes) * cfg.pv_rating_pu
               + sum(float(x) for x in cfg.bess.p_max_pu))
    q_scale = sum(abs(float(x)) for x in cfg.buses.q_load_peak_pu) + sum(float(x) for x in cfg.bess.s_max_pu)
    r_max = max(float(x) for x in feeder.path_resistance())
    x_max = max(float(x) for x in feeder.path_reactance())
    b = DualBounds.from_config(cfg, feeder)
    assert b.theta == pytest.approx(f * p_scale, rel=1e-12)
    assert b.nu == pytest.approx(f * r_max * p_scale, rel=1e-12)
    assert b.rho == pytest.approx(f * x_max * q_scale, rel=1e-12)
    assert b.kappa == pytest.approx(f * r_max * p_scale / cfg.control.period_h, rel=1e-12)
    assert DualBounds() == DualBounds(math.inf, math.inf, math.inf, math.inf)
    # a load of the other sign counts by its size, as does a reactive one
    flipped = dataclasses.replace(cfg, buses=dataclasses.replace(cfg.buses, p_load_peak_pu=-cfg.buses.p_load_peak_pu,
                                                                 q_load_peak_pu=-cfg.buses.q_load_peak_pu))
    assert DualBounds.from_config(flipped, feeder) == b


def test_zone_period_data_is_the_zones_slice_of_the_period(cfg, feeder):
    from bess_dist_ctrl.control.problem import period_problem
    from bess_dist_ctrl.control.rounds import zone_period_data

    zones = _zones(cfg, feeder)
    m = len(cfg.buses.p_load_peak_pu)
    p, q = np.linspace(-0.1, 0.1, m), np.linspace(0.05, -0.05, m)
    energy = np.linspace(0.3, 0.7, len(cfg.bess.nodes)) * cfg.bess.energy_capacity_puh
    problem = period_problem(cfg, p, q, energy)
    for z, bess in enumerate(cfg.bess.nodes):
        model = zones[bess].model
        data = zone_period_data(model, problem)
        np.testing.assert_array_equal(data.p_base, p[model.nodes])
        np.testing.assert_array_equal(data.q_base, q[model.nodes])
        assert data.energy_puh == float(energy[z]) and type(data.energy_puh) is float
        assert data.p_max == float(cfg.bess.p_max_pu[z])


def test_a_measurement_two_periods_ahead_is_rejected_and_stale_ones_name_the_zones_topic(cfg, feeder,
                                                                                         first_measurements):
    zone = _zones(cfg, feeder)[27]
    topic = topics.zone_measurement(27)
    zone.on_measurement(_m(first_measurements, 27), 0.0)
    (rej,) = zone.on_measurement(_m(first_measurements, 27, period=2), 0.0)
    assert rej == Rejected(topic, "keyed to period 2, beyond the next one (1)")
    zone.on_measurement(_m(first_measurements, 27, iteration=1), 0.0)
    zone.on_measurement(_m(first_measurements, 27, iteration=2), 0.0)
    (rej,) = zone.on_measurement(_m(first_measurements, 27), 0.0)  # the period's start, long past
    assert rej.topic == topic and rej.reason == "stale: period 0 already started"
    (rej,) = zone.on_measurement(_m(first_measurements, 27, iteration=1), 0.0)  # two rounds old
    assert rej.topic == topic and rej.reason.startswith("stale")
    for _ in range(2):  # the round it waits for, repeated twice: answered twice
        assert _sends(zone.on_measurement(_m(first_measurements, 27, iteration=2), 0.0), Multipliers)
    assert zone.stats["repeats_answered"] == 2 and zone.rejected == 3
    assert _sends(zone.on_measurement(_m(first_measurements, 27, period=1), 0.0))  # the next period: taken


# --- the zone: the period's account of its rounds ----------------------------------------------------------
def test_the_stats_count_skipped_rounds_updates_and_voltage_violations(cfg, feeder, first_measurements):
    zones = _zones(cfg, feeder)
    zone, sender = zones[27], zones[25]
    high = np.array([cfg.v_upper_pu + 0.05])  # one node above the band
    # a zone that comes up in round 1 of the period: round 0 skipped, then no minimiser yet for two rounds
    zone.on_measurement(_m(first_measurements, 27, iteration=1), 0.0)
    assert zone.stats["skipped_rounds"] == 1
    zone.on_measurement(_m(first_measurements, 27, iteration=2), 0.0)
    zone.on_measurement(_m(first_measurements, 27, iteration=3), 0.0)
    assert zone.stats["skipped_rounds"] == 3 and zone.stats["iterations"] == 0
    assert _sends(zone.on_multipliers(25, _packet(sender, 0, 4), 0.0), Setpoint)
    zone.on_measurement(_m(first_measurements, 27, iteration=7, bus_voltage_pu=high), 0.0)  # 5, 6 lost
    assert zone.stats["skipped_rounds"] == 3 + 3 and zone.stats["iterations"] == 7
    assert _sends(zone.on_multipliers(25, _packet(sender, 0, 8), 0.0), Setpoint)
    zone.on_measurement(_m(first_measurements, 27, iteration=8, bus_voltage_pu=high), 0.0)
    assert zone.stats["skipped_rounds"] == 6 and zone.stats["iterations"] == 8
    assert zone.stats["voltage_violations"] == 2
    # the next period begins with the account of this one
    out = zone.on_measurement(_m(first_measurements, 27, period=1), 0.0)
    assert isinstance(out[0], ZonePeriodReport) and out[0].period == 0 and out[0].stats["iterations"] == 8
    assert zone.stats["skipped_rounds"] == 0


def test_a_packet_of_the_next_period_that_arrives_first_is_kept_across_the_boundary(cfg, feeder,
                                                                                   first_measurements):
    zones = _zones(cfg, feeder)
    zone = zones[27]
    zone.on_measurement(_m(first_measurements, 27, period=1), 0.0)
    assert zone.on_multipliers(25, _packet(zones[25], 2, 1, nu=1e-3), 0.0) == []  # ahead of this zone
    out = zone.on_measurement(_m(first_measurements, 27, period=2), 0.0)
    (sp,) = _sends(out, Setpoint)  # no wait: the neighbour's packet is in
    assert (sp.period, sp.iteration) == (2, 1)


def test_a_late_packet_of_a_round_already_computed_changes_nothing(cfg, feeder, first_measurements):
    zones = _zones(cfg, feeder)
    zone = zones[9]
    zone.neighbour_timeout_s = 1.0
    zone.on_measurement(_m(first_measurements, 9), 0.0)
    assert _sends(zone.on_tick(2.0), Setpoint)  # both neighbours passed over
    assert zone.on_multipliers(25, _packet(zones[25], 0, 1), 2.1) == []  # the round is computed: no second setpoint
    assert zone.on_multipliers(10, _packet(zones[10], 0, 1), 2.2) == []


def test_a_silent_neighbours_last_packet_stands_in_not_zeros(cfg, feeder, first_measurements):
    """Round 2 of BESS 27 with its neighbour silent: the neighbour's packet of round 1 stands in, so the setpoint
    is the one computed with that same packet keyed to round 2 (and not the one with zero multipliers)."""
    value = 0.05 * DualBounds.from_config(cfg, feeder).nu

    def run(second_packet: bool, first_value: float) -> Setpoint:
        zones = _zones(cfg, feeder)
        zone = zones[27]
        zone.neighbour_timeout_s = 1.0
        zone.on_measurement(_m(first_measurements, 27), 0.0)
        zone.on_multipliers(25, _packet(zones[25], 0, 1, nu=first_value, rho=-first_value / 4), 0.0)
        out = zone.on_measurement(_m(first_measurements, 27, iteration=1), 1.0)
        if second_packet:
            out += zone.on_multipliers(25, _packet(zones[25], 0, 2, nu=first_value, rho=-first_value / 4), 1.0)
        else:
            assert not _sends(out, Setpoint)
            out = zone.on_tick(3.0)
        (sp,) = _sends(out, Setpoint)
        return sp

    stood_in, delivered, zero = run(False, value), run(True, value), run(True, 0.0)
    assert (stood_in.p_setpoint_pu, stood_in.q_setpoint_pu) == (delivered.p_setpoint_pu, delivered.q_setpoint_pu)
    assert (stood_in.p_setpoint_pu, stood_in.q_setpoint_pu) != (zero.p_setpoint_pu, zero.q_setpoint_pu)


def test_a_non_finite_minimiser_is_counted_and_never_sent(cfg, feeder, first_measurements):
    """An infinite base injection at the BESS node (only P of the minimiser is infinite, Q is not): the
    setpoint sent is finite and within the limits, and the replacement is counted once per round."""
    zones = _zones(cfg, feeder)
    zone = zones[27]
    zone.neighbour_timeout_s = 1.0
    m0 = _m(first_measurements, 27)
    zone.on_measurement(dataclasses.replace(m0, p_base_pu=np.full(len(m0.p_base_pu), math.inf)), 0.0)
    inf_m = dataclasses.replace(m0, p_base_pu=np.full(len(m0.p_base_pu), math.inf))
    out = zone.on_tick(5.0)  # round 1, the silent neighbour passed over
    for k in (1, 2):
        (sp,) = _sends(out, Setpoint)
        assert sp.iteration == k and math.isfinite(sp.p_setpoint_pu) and math.isfinite(sp.q_setpoint_pu)
        assert abs(sp.p_setpoint_pu) <= zone.limits.p_max and abs(sp.q_setpoint_pu) <= zone.limits.q_max
        assert zone.stats["non_finite_replaced"] == k and zone.stats["clipped"] == 0
        assert not any(math.isnan(x) for x in (sp.max_voltage_change_pu, sp.primal_residual_pu))  # NaN never leaves
        out = zone.on_measurement(dataclasses.replace(inf_m, iteration=k), 6.0)  # round 2: not waited for


def test_every_period_begins_with_an_empty_account(cfg, feeder, first_measurements):
    zone = _zones(cfg, feeder)[27]
    keys = {"clipped", "voltage_violations", "missing_neighbour_events", "iterations", "late_packets",
            "rejected_this_period", "non_finite_replaced", "skipped_rounds", "repeats_answered"}
    assert zone.stats == dict.fromkeys(keys, 0)
    zone.on_measurement(_m(first_measurements, 27, iteration=2), 0.0)
    zone.on_measurement(_m(first_measurements, 27, period=1), 0.0)
    assert zone.stats == dict.fromkeys(keys, 0)


def test_a_packet_beyond_the_iteration_cap_is_rejected_and_late_ones_are_counted(cfg, feeder, first_measurements):
    zones = _zones(cfg, feeder)
    zone = zones[27]
    cap = cfg.control.stop_rule.max_iterations
    (rej,) = zone.on_multipliers(25, _packet(zones[25], 0, cap + 2), 0.0)
    assert rej == Rejected(topics.multipliers(25), f"keyed to iteration {cap + 2}, beyond the cap of a period ({cap})")
    assert zone.on_multipliers(25, _packet(zones[25], 0, cap + 1), 0.0) == [] and zone.rejected == 1
    zone.on_measurement(_m(first_measurements, 27, period=1), 0.0)
    for k in (1, 2):  # a speculative packet of the period that ended: late, not wrong
        assert zone.on_multipliers(25, _packet(zones[25], 0, 5), 0.0) == []
        assert zone.stats["late_packets"] == k
    assert zone.rejected == 1


def test_a_deactivated_zone_stores_packets_but_sends_no_setpoint(cfg, feeder, first_measurements):
    zones = _zones(cfg, feeder)
    zone = zones[27]
    zone.on_measurement(_m(first_measurements, 27), 0.0)
    zone.deactivate(0.1)
    assert zone.on_multipliers(25, _packet(zones[25], 0, 1), 0.2) == []


def test_the_default_timeouts_never_fire(cfg, feeder, first_measurements, grid_state):
    zone, central = _zones(cfg, feeder)[27], _central(cfg, feeder)
    zone.on_measurement(_m(first_measurements, 27), 0.0)
    central.on_state(grid_state, 0.0)
    assert zone.on_tick(1e12) == [] and central.on_tick(1e12) == []


def test_only_a_setpoint_the_limits_moved_counts_as_clipped(cfg, feeder, first_measurements):
    """With zero multipliers the minimiser is ``P = -(p_base + K dT e) / c``, ``Q = -q_base``: a base injection
    of 100 p.u. at every node drives P alone far below the rating (clipped, once per round); a small one does not."""
    for scale, clipped in ((100.0, (1, 2)), (1e-3, (0, 0))):
        zone = _zones(cfg, feeder)[27]
        zone.neighbour_timeout_s = 1.0
        m0 = _m(first_measurements, 27)
        n = len(m0.p_base_pu)
        m = dataclasses.replace(m0, p_base_pu=np.full(n, scale), q_base_pu=np.full(n, -1e-4))  # Q inside
        zone.on_measurement(m, 0.0)
        out = zone.on_tick(5.0)
        for k in (1, 2):
            (sp,) = _sends(out, Setpoint)
            assert sp.p_setpoint_pu != 0.0 and sp.q_setpoint_pu != 0.0
            assert zone.stats["clipped"] == clipped[k - 1]
            out = zone.on_measurement(dataclasses.replace(m, iteration=k), 6.0)


def test_a_state_without_a_clock_reading_counts_as_heard_at_time_0(cfg, feeder, grid_state):
    central = _central(cfg, feeder)
    central.plant_timeout_s = 4.0
    central.on_state(grid_state)
    assert central.on_tick(4.5) == [PlantLost(0, -1, 4.5)]
