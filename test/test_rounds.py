"""The round machines driven directly, without DDS: normal rounds, and messages out of order,
duplicated, missing, stale or keyed in the future; holds; deadlines as events."""

from __future__ import annotations

import dataclasses
import math
import random

import numpy as np
import pytest

from bess_dist_ctrl.control.inprocess import ModeRunner, run_static
from bess_dist_ctrl.control.rounds import NeighboursMissing, PlantLost, ZonePeriodReport
from bess_msgs_py import topics
from bess_msgs_py.errors import ProtocolError
from bess_msgs_py.messages import BusVoltage, Multipliers, PeriodSummary, Setpoint, ZoneMeasurement
from grid_sim_node.feeder import Feeder
from grid_sim_node.rounds import CaseComplete, ClockTick, PeriodClosed, Rejected, Send
from grid_sim_node.scenario import static_injections


def _runner(cfg, mode: str = "distributed", n_periods: int | None = 1, soc: float | None = None) -> ModeRunner:
    return ModeRunner(cfg, Feeder(cfg.buses), mode, "lindistflow", cfg.static.soc_initial if soc is None else soc,
                      lambda t: static_injections(cfg), n_periods=n_periods)


def _drive(runner: ModeRunner, order: random.Random | None = None, tamper=None) -> tuple[PeriodClosed, list]:
    """Run one period, delivering pending messages in a random order (``order``) or first in, first out.

    ``tamper(send)`` may return extra actions to inject after each delivered message (duplicates, forgeries).
    Returns the close and every other action the machines produced (rejections, reports, ticks)."""
    pending = list(runner.round.begin_period())
    closed, others = None, []
    while pending:
        action = pending.pop(order.randrange(len(pending)) if order else 0)
        if isinstance(action, Send):
            pending += runner.deliver(action)
            if tamper is not None:
                pending += tamper(action)
        elif isinstance(action, PeriodClosed):
            closed = action
        else:
            others.append(action)
    assert closed is not None, "the period never closed"
    return closed, others


def _setpoints(closed: PeriodClosed) -> np.ndarray:
    return np.r_[closed.measurement.applied.p_pu, closed.measurement.applied.q_pu]


def test_any_delivery_order_gives_exactly_the_in_process_result(cfg):
    """The machines wait for every input of a round key, so shuffling every delivery changes nothing."""
    ref = run_static(cfg, "distributed", record=False)
    for seed in (1, 2, 3):
        closed, others = _drive(_runner(cfg), random.Random(seed))
        assert closed.iterations == ref.iterations and ref.converged
        np.testing.assert_array_equal(_setpoints(closed), np.r_[ref.p_pu, ref.q_pu])
        assert not [a for a in others if isinstance(a, Rejected)]
        assert any(isinstance(a, CaseComplete) for a in others) and any(isinstance(a, ClockTick) for a in others)


def test_duplicated_messages_are_rejected_and_change_nothing(cfg):
    ref = run_static(cfg, "distributed", record=False)
    seen: set[tuple[str, int, int]] = set()

    def duplicate(send: Send) -> list:
        key = (send.topic, getattr(send.message, "period", -1), getattr(send.message, "iteration", -1))
        if key in seen or not isinstance(send.message, Setpoint | ZoneMeasurement | Multipliers):
            return []
        seen.add(key)
        return [send]  # delivered twice

    runner = _runner(cfg)
    closed, others = _drive(runner, random.Random(7), duplicate)
    np.testing.assert_array_equal(_setpoints(closed), np.r_[ref.p_pu, ref.q_pu])
    rejected = [a for a in others if isinstance(a, Rejected)]
    reasons = " ".join(a.reason for a in rejected)
    assert rejected and runner.round.rejected > 0
    assert "duplicate" in reasons or "stale" in reasons or "unexpected round" in reasons


def test_plant_rejects_stale_future_and_foreign_setpoints_and_keeps_the_genuine_ones(cfg):
    runner = _runner(cfg)
    plant = runner.round
    actions = plant.begin_period()
    assert plant.iteration == 1
    forged = [
        (9, Setpoint(0, 5, 0.0, 0.2, 0.1, 0.0, 0.0)),  # iterations ahead of the round
        (9, Setpoint(1, 1, 0.0, 0.2, 0.1, 0.0, 0.0)),  # a future period
        (99, Setpoint(0, 1, 0.0, 0.2, 0.1, 0.0, 0.0)),  # no such BESS
    ]
    for bess, sp in forged:
        (rej,) = plant.on_setpoint(bess, sp)
        assert isinstance(rej, Rejected)
    assert plant.rejected == 3
    # the genuine round still completes and applies only genuine setpoints
    pending = list(actions)
    closed = None
    while pending:
        a = pending.pop(0)
        if isinstance(a, Send):
            pending += runner.deliver(a)
        elif isinstance(a, PeriodClosed):
            closed = a
    ref = run_static(cfg, "distributed", record=False)
    np.testing.assert_array_equal(_setpoints(closed), np.r_[ref.p_pu, ref.q_pu])
    (late,) = plant.on_setpoint(9, Setpoint(0, 3, 0.0, 0.0, 0.0, 0.0, 0.0))  # after the close
    assert isinstance(late, Rejected) and "no period" in late.reason


def test_plant_waits_for_a_missing_setpoint_and_a_hold_stands_in(cfg):
    runner = _runner(cfg, "centralized")
    plant = runner.round
    (_tick, state) = plant.begin_period()
    answers = runner.central.on_state(state.message)
    setpoints = [a for a in answers if isinstance(a, Send)]
    for a in setpoints[:-1]:  # the last BESS's setpoint is missing
        assert plant.on_setpoint(int(a.topic.split("_")[1].split("/")[0]), a.message) == []
    assert plant.open  # still waiting: nothing is applied with a setpoint missing
    last_bess = cfg.bess.nodes[-1]
    closed = [a for a in plant.on_setpoint(last_bess, Setpoint(0, 0, 0.0, 0.0, 0.0, 0.0, 0.0))
              if isinstance(a, PeriodClosed)]
    assert closed and closed[0].held_units == (last_bess,)
    assert closed[0].measurement.applied.p_pu[-1] == 0.0


def test_plant_refuses_a_second_begin_while_a_period_runs(cfg):
    runner = _runner(cfg)
    runner.round.begin_period()
    with pytest.raises(ProtocolError):
        runner.round.begin_period()


def _zone(runner: ModeRunner, bess: int):
    return next(z for z in runner.zones if z.bess_node == bess)


def _first_measurement(runner: ModeRunner, bess: int) -> ZoneMeasurement:
    actions = runner.round.begin_period()
    return next(a.message for a in actions if isinstance(a, Send) and a.topic == topics.zone_measurement(bess))


def test_zone_rejects_foreign_stale_and_out_of_round_measurements(cfg):
    runner = _runner(cfg)
    zone = _zone(runner, 9)
    m0 = _first_measurement(runner, 9)
    other = dataclasses.replace(m0, zone_nodes=[*m0.zone_nodes[:-1], 37])
    (rej,) = zone.on_measurement(other, 0.0)
    assert isinstance(rej, Rejected) and "not this zone" in rej.reason
    out = zone.on_measurement(m0, 0.0)
    assert [type(a) for a in out] == [Send] and isinstance(out[0].message, Multipliers)
    (again,) = zone.on_measurement(m0, 0.0)  # the plant repeats the round: the same answer, nothing else
    assert again == out[0] and zone.waiting == 1 and zone.rejected == 1 and zone.stats["repeats_answered"] == 1
    zone.on_measurement(dataclasses.replace(m0, iteration=1), 0.0)  # the round moves on
    (stale,) = zone.on_measurement(m0, 0.0)  # now the period start is two rounds old
    assert isinstance(stale, Rejected) and "stale" in stale.reason
    ahead = dataclasses.replace(m0, period=3, iteration=4)
    (rej,) = zone.on_measurement(ahead, 0.0)
    assert isinstance(rej, Rejected) and "beyond the next" in rej.reason
    absurd = dataclasses.replace(m0, iteration=1, bus_voltage_pu=m0.bus_voltage_pu * 3)
    (rej,) = zone.on_measurement(absurd, 0.0)
    assert isinstance(rej, Rejected) and "plausible" in rej.reason
    assert zone.rejected == 4
    zone.authenticated = True  # a verified tag: the zone lost track of its plant and follows it
    jumped = zone.on_measurement(ahead, 0.0)
    assert zone.period == 3 and not [a for a in jumped if isinstance(a, Rejected)]


def test_zone_waits_for_its_neighbours_then_passes_a_silent_one_over_at_the_deadline(cfg):
    runner = _runner(cfg)
    zone = _zone(runner, 9)
    zone.neighbour_timeout_s = 5.0
    m0 = _first_measurement(runner, 9)
    assert not [a for a in zone.on_measurement(m0, now_s=100.0) if isinstance(a.message, Setpoint)]
    assert zone.on_tick(104.9) == []  # before the deadline: still waiting
    out = zone.on_tick(105.1)
    missing = [a for a in out if isinstance(a, NeighboursMissing)]
    sent = [a for a in out if isinstance(a, Send)]
    assert missing and set(missing[0].missing) == set(zone.neighbours)
    assert sent and isinstance(sent[0].message, Setpoint) and sent[0].message.iteration == 1
    sp = sent[0].message
    assert abs(sp.p_setpoint_pu) <= cfg.bess.p_max_pu[0] and abs(sp.q_setpoint_pu) <= cfg.bess.q_max_pu[0]
    assert zone.on_tick(200.0) == []  # computed: nothing more to do for this round


def test_zone_takes_neighbour_packets_that_arrive_before_its_own_measurement(cfg):
    """A neighbour a round ahead (it got its measurement first) is kept, not rejected."""
    runner = _runner(cfg)
    actions = runner.round.begin_period()
    meas = {a.topic: a.message for a in actions if isinstance(a, Send)}
    zone9 = _zone(runner, 9)
    nb = zone9.neighbours[0]
    packet = next(a.message for a in _zone(runner, nb).on_measurement(meas[topics.zone_measurement(nb)], 0.0)
                  if isinstance(a, Send))
    assert zone9.on_multipliers(nb, packet, 0.0) == []  # stored: zone 9 has not begun the period
    assert zone9.rejected == 0
    out = zone9.on_measurement(meas[topics.zone_measurement(9)], 0.0)
    if len(zone9.neighbours) == 1:
        assert any(isinstance(a, Send) and isinstance(a.message, Setpoint) for a in out)


def test_zone_rejects_a_packet_lacking_its_boundary_nodes_and_one_from_a_non_neighbour(cfg):
    runner = _runner(cfg)
    zone = _zone(runner, 9)
    nb = zone.neighbours[0]
    bad = Multipliers(0, 1, 0.0, [37], np.zeros(1), np.zeros(1))
    (rej,) = zone.on_multipliers(nb, bad, 0.0)
    assert isinstance(rej, Rejected) and "lacks boundary nodes" in rej.reason
    stranger = next(b for b in cfg.bess.nodes if b not in zone.neighbours and b != 9)
    (rej,) = zone.on_multipliers(stranger, bad, 0.0)
    assert isinstance(rej, Rejected) and "not a neighbour" in rej.reason


def test_deactivated_zone_holds_within_limits_and_stops_answering(cfg):
    runner = _runner(cfg, soc=cfg.bess.soc_max[0])  # full: P = 0 is allowed, charging is not
    zone = _zone(runner, 9)
    m0 = _first_measurement(runner, 9)
    zone.on_measurement(m0, 0.0)
    (hold,) = zone.deactivate(stamp_s=1.0)
    assert hold.topic == topics.setpoint(9) and hold.message.iteration == 0
    assert hold.message.p_setpoint_pu == 0.0 and hold.message.q_setpoint_pu == 0.0
    assert zone.on_measurement(dataclasses.replace(m0, period=1), 0.0) == []
    (report,) = zone.activate()  # the account of the period it stepped out of
    assert isinstance(report, ZonePeriodReport) and report.period == 0
    later = zone.on_measurement(dataclasses.replace(m0, period=5), 0.0)  # whatever period the plant is in by now
    assert isinstance(later[0], Send) and later[0].message.period == 5


def test_period_report_carries_the_stop_rule_verdict(cfg):
    runner = _runner(cfg)
    _drive(runner)
    for zone in runner.zones:
        report = zone.period_report()
        assert report.converged == cfg.control.stop_rule.met(report.max_voltage_change_pu, report.primal_residual_pu)
        assert report.converged and math.isfinite(report.max_voltage_change_pu)


def test_a_stop_rule_that_never_holds_closes_at_the_cap(cfg):
    capped = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, max_iterations=7,
                                                                  stop_voltage_change_pu=0.0))
    closed, _ = _drive(_runner(capped), random.Random(5))
    assert closed.iterations == 7 and not closed.converged


@pytest.mark.parametrize("lost", [ZoneMeasurement, Multipliers, Setpoint])
def test_a_lost_message_costs_a_repeat_of_its_round_and_the_result_is_that_of_a_loss_free_run(cfg, lost):
    """A seeded 15 % of the messages of one kind vanish; the plant repeats a late round's opening after
    resend_after_s and the zones answer a repeat with what they sent: no deadline fires and the iterates are the
    loss-free ones."""
    ref = run_static(cfg, "distributed", record=False)
    runner = _runner(cfg)
    plant = runner.round
    plant.settings = dataclasses.replace(plant.settings, round_deadline_s=2.0, resend_after_s=0.25)
    now, dropped, rng = 0.0, 0, random.Random(3)
    pending = list(plant.begin_period(now))
    closed, missed = None, []
    while closed is None:
        if not pending:  # nothing in flight: time passes until the plant's next deadline check
            now += 0.05
            pending += plant.on_tick(now)
            continue
        action = pending.pop(0)
        if isinstance(action, Send):
            if isinstance(action.message, lost) and rng.random() < 0.15:
                dropped += 1
                continue
            pending += runner.deliver(action, now)
        elif isinstance(action, PeriodClosed):
            closed = action
        elif type(action).__name__ == "DeadlineMissed":
            missed.append(action)
    assert dropped > 10 and plant.resent_rounds >= 1 and not missed
    assert closed.iterations == ref.iterations
    np.testing.assert_array_equal(_setpoints(closed), np.r_[ref.p_pu, ref.q_pu])
    assert closed.bess_mode == tuple([0] * len(cfg.bess.nodes))


def test_when_every_bess_is_in_fallback_a_controller_that_speaks_between_periods_rejoins_at_the_next(cfg):
    """With every controller cut off, a period awaits nobody and closes at once, so a returning controller's
    setpoint always arrives after its period closed: it must still count as the controller being back."""
    runner = _runner(cfg, n_periods=None)
    plant = runner.round
    plant.fallback = set(cfg.bess.nodes)
    first = plant.begin_period(0.0)
    closed = [a for a in first if isinstance(a, PeriodClosed)]
    assert closed and closed[0].bess_mode == tuple([1] * len(cfg.bess.nodes)) and not plant.open
    assert plant.on_setpoint(9, Setpoint(0, 1, 0.0, 0.0, 0.0, math.inf, math.inf), 0.1) == []  # not rejected
    assert plant.rejected == 0
    second = plant.begin_period(0.2)
    assert plant.open and not [a for a in second if isinstance(a, PeriodClosed)]  # it waits for BESS 9 again
    assert 10 in plant.fallback and 9 not in plant.fallback  # only the one that spoke


def test_a_zone_that_lost_its_plant_skips_a_backlog_and_follows_the_newest_measurement(cfg):
    """After a partition heals, the plant's queued measurements of the periods the zone missed may arrive
    first; within catch_up_s the zone keeps only the newest and begins there, it does not replay the rest."""
    runner = _runner(cfg)
    zone = _zone(runner, 9)
    zone.plant_timeout_s, zone.catch_up_s = 4.0, 0.3
    m0 = _first_measurement(runner, 9)
    zone.on_measurement(m0, 0.0)
    assert [type(a) for a in zone.on_tick(5.0)] == [PlantLost] and zone.plant_lost
    backlog = [dataclasses.replace(m0, period=p, iteration=k) for p in (1, 2, 3) for k in (0, 1)]
    newest = dataclasses.replace(m0, period=6, iteration=2)
    for m in [*backlog[:3], newest, *backlog[3:]]:
        assert zone.on_measurement(m, 6.0) == []  # collected, not acted on
    assert zone.on_tick(6.2) == [] and zone.period == 0  # still collecting
    followed = zone.on_tick(6.31)
    assert zone.period == 6 and not zone.plant_lost and zone.waiting == 3
    assert [a.message.period for a in followed if isinstance(a, Send)] == [6]
    assert zone.stats["skipped_rounds"] == 2 and zone.rejected == 0


def test_real_time_a_period_closes_when_its_time_is_up_with_the_last_round_applied(cfg):
    """real_time_factor F: a period lasts period_s / F of the steady clock; the rounds iterate until then and
    the period closes on time, not converged, with what the last round applied; the summary says so."""
    runner = _runner(cfg, n_periods=None)
    plant = runner.round
    plant.settings = dataclasses.replace(plant.settings, period_budget_s=cfg.control.period_s / 6000.0)  # 10 ms
    pending = list(plant.begin_period(0.0))
    rounds = 0
    while pending and rounds < 40:  # 40 rounds (of 117 to converge), all within the first 5 ms
        action = pending.pop(0)
        if isinstance(action, Send):
            pending += runner.deliver(action, 0.005)
            rounds += isinstance(action.message, BusVoltage)
    assert plant.open and plant.on_tick(0.009) == []  # time not up yet
    closing = plant.on_tick(0.0101)
    (closed,) = [a for a in closing if isinstance(a, PeriodClosed)]
    (summary,) = [a.message for a in closing if isinstance(a, Send) and isinstance(a.message, PeriodSummary)]
    assert not closed.converged and not summary.converged and closed.iterations == plant.total_iterations >= 30
    assert closed.bess_mode == tuple([0] * len(cfg.bess.nodes))  # optimised, only not to the end
    assert PeriodSummary.from_msg(summary.to_cdr(), "t").converged is False


def test_a_live_change_takes_effect_at_the_next_period_in_every_machine(cfg):
    from grid_sim_node.config import retuned

    runner = _runner(cfg, n_periods=None)
    plant, zone = runner.round, _zone(runner, 9)
    new = retuned(cfg, {"v_upper_pu": 1.04, "max_iterations": 50})
    plant.begin_period(0.0)
    plant.retune(plant.settings.with_live(new))
    zone.retune(new, 1.0, 10.0)
    assert plant.settings.v_upper_pu == cfg.v_upper_pu and zone.limits.v_upper == cfg.v_upper_pu  # not mid-period
    plant.open = False  # the period ends
    m = next(a.message for a in plant.begin_period(1.0)
             if isinstance(a, Send) and a.topic == topics.zone_measurement(9))
    assert plant.settings.v_upper_pu == 1.04 and plant.settings.stop.max_iterations == 50 and plant.retuned_at == 1
    zone.on_measurement(m, 1.0)
    assert zone.limits.v_upper == 1.04 and zone.data.v_upper == 1.04 and zone.retuned_at == 1
    assert (zone.neighbour_timeout_s, zone.plant_timeout_s) == (1.0, 10.0)
    with pytest.raises(ProtocolError):
        plant.retune(dataclasses.replace(plant.settings, mode="centralized"))


def test_a_soc_weight_changed_live_reaches_the_plants_regulation_cost(cfg, feeder):
    """An operator's K (soc_weight_k, a live parameter of every node) is what the plant's summary prices from
    the next period on, as the controllers optimise with it; it used to keep the system file's K."""
    from grid_sim_node.battery import regulation_cost_pu
    from grid_sim_node.config import retuned
    from grid_sim_node.scenario import period_injections

    noon = round(cfg.static.minute * 60.0 / cfg.control.period_s)
    runner = ModeRunner(cfg, feeder, "centralized", "lindistflow", cfg.day_soc_initial,
                        lambda t: period_injections(cfg, noon + t), n_periods=2)
    runner.run_period()
    live = retuned(cfg, {"soc_weight_k": 20 * cfg.soc_weight_k})
    runner.retune(live)
    spec, plant = cfg.bess, runner.plant
    gap = spec.soc_reference * spec.energy_capacity_puh - plant.energy_puh
    second = runner.run_period()
    assert runner.round.retuned_at == 1
    priced = [regulation_cost_pu(k, gap, cfg.control.period_h, plant.r_bb, second.p_pu)
              for k in (live.soc_weight_k, cfg.soc_weight_k)]
    assert abs(priced[0] - priced[1]) > 1e-6 * abs(priced[0])
    assert second.regulation_cost_pu == pytest.approx(priced[0], rel=1e-12)
