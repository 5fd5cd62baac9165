"""Fault tolerance of the round machines: deadlines, local fallback, rejoin, watchdogs, plausibility, and the
in-process fault campaign over the PV peak."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from bess_dist_ctrl.control.inprocess import ModeRunner
from bess_dist_ctrl.control.rounds import DualBounds, PlantLost
from bess_dist_ctrl.studies import faults
from bess_msgs_py import topics
from bess_msgs_py.messages import Multipliers, Setpoint
from bess_msgs_py.protocol import FALLBACK, HELD, OPTIMISED
from grid_sim_node.battery import fallback_setpoints
from grid_sim_node.feeder import Feeder
from grid_sim_node.rounds import DeadlineMissed, PeriodClosed, Rejected, Send
from grid_sim_node.scenario import static_injections

ROOT = faults.__file__.rsplit("/bess_dist_ctrl/", 1)[0]


def test_volt_var_fallback_follows_the_ieee_1547_category_b_curve_with_p_held_at_zero(cfg):
    spec, curve = cfg.bess, cfg.fallback_volt_var
    assert curve.v_pu == (0.92, 0.98, 1.02, 1.08) and curve.q_fraction == (0.44, 0.0, 0.0, -0.44)
    energy = 0.5 * spec.energy_capacity_puh
    for v, q_frac in ((0.90, 0.44), (0.95, 0.22), (1.0, 0.0), (1.05, -0.22), (1.10, -0.44)):
        out = fallback_setpoints(spec, energy, np.full(len(spec.nodes), v), curve, cfg.control.period_h)
        np.testing.assert_allclose(out.q_pu, q_frac * spec.s_max_pu, atol=1e-12)
        assert not out.p_pu.any()
    # a battery below its SoC floor is sent back inside even in fallback
    low = fallback_setpoints(spec, 0.05 * spec.energy_capacity_puh, np.ones(len(spec.nodes)), curve,
                             cfg.control.period_h)
    assert np.all(low.p_pu < 0) and np.all(np.hypot(low.p_pu, low.q_pu) <= spec.s_max_pu + 1e-12)


def _runner(cfg, deadline_s: float = 2.0) -> ModeRunner:
    runner = ModeRunner(cfg, Feeder(cfg.buses), "distributed", "lindistflow", cfg.static.soc_initial,
                        lambda t: static_injections(cfg), n_periods=None)
    runner.round.settings = dataclasses.replace(runner.round.settings, round_deadline_s=deadline_s)
    for zone in runner.zones:  # a zone passes a silent neighbour over well before the plant's deadline
        zone.neighbour_timeout_s = deadline_s / 4
    return runner


def test_a_dead_controller_misses_the_deadline_its_bess_falls_back_and_periods_go_on(cfg):
    runner = _runner(cfg)
    plant, dead = runner.round, 27
    pending = list(plant.begin_period(now_s=0.0))
    closed = None
    now = 0.0
    while closed is None:
        while pending:
            a = pending.pop(0)
            if isinstance(a, Send) and a.topic not in (topics.zone_measurement(dead), topics.multipliers(dead)):
                pending += runner.deliver(a, now)
            elif isinstance(a, PeriodClosed):
                closed = a
            elif isinstance(a, DeadlineMissed):
                assert a.bess_nodes == (dead,) and a.iteration == 1
        if closed is None:
            assert plant.open and plant.iteration == 1  # the round waits for the dead controller...
            now += 0.5
            for zone in runner.zones:
                pending += zone.on_tick(now)
            pending += plant.on_tick(now)  # ...until its deadline
            assert now < 10.0, "the deadline never fired"
    z = cfg.bess.nodes.index(dead)
    assert closed.bess_mode[z] == FALLBACK and all(m == OPTIMISED for i, m in enumerate(closed.bess_mode) if i != z)
    assert closed.measurement.applied.p_pu[z] == 0.0  # volt-var: P held at 0, Q from its own node voltage
    v = closed.measurement.voltage_pu[dead - 1]
    assert closed.measurement.applied.q_pu[z] == pytest.approx(
        float(cfg.fallback_volt_var.q_fraction_at(v)) * cfg.bess.s_max_pu[z], abs=5e-3)
    assert closed.iterations > 1  # the other zones went on optimising after the deadline


def test_plant_takes_a_fallback_bess_back_when_its_controller_speaks_again(cfg):
    runner = _runner(cfg)
    plant = runner.round
    plant.begin_period(now_s=0.0)
    plant.fallback.add(27)
    plant._awaited.discard(27)
    # a setpoint of the round under way: taken at once
    assert plant.on_setpoint(27, Setpoint(0, 1, 0.0, 0.0, 0.01, 1.0, 1.0), 0.1) == []
    assert 27 not in plant.fallback
    plant.fallback.add(27)
    plant.iteration = 3
    # a late one of the same period: not a rejection, awaited from the next round on
    assert plant.on_setpoint(27, Setpoint(0, 2, 0.0, 0.0, 0.01, 1.0, 1.0), 0.1) == []
    plant._new_round(0.2)
    assert 27 in plant._awaited and 27 not in plant.fallback and plant.rejected == 0


def test_plant_rejects_setpoints_beyond_ratings_and_holds_no_controller_would_send(cfg):
    runner = _runner(cfg)
    plant = runner.round
    plant.begin_period()
    for bess, sp in ((25, Setpoint(0, 1, 0.0, 50.0, 0.0, 0.0, 0.0)),  # P beyond the converter
                     (25, Setpoint(0, 0, 0.0, 50.0, 50.0, 0.0, 0.0)),  # a hold that drives the battery
                     (25, Setpoint(7, 0, 0.0, 0.0, 0.0, 0.0, 0.0))):  # a hold keyed to a later period
        (rej,) = plant.on_setpoint(bess, sp)
        assert isinstance(rej, Rejected)
    assert plant.rejected == 3 and not plant.held
    assert plant.on_setpoint(25, Setpoint(0, 0, 0.0, 0.0, 0.0, 0.0, 0.0)) == []  # the genuine hold
    assert 25 in plant.held


def test_zone_watchdog_reports_a_silent_plant_once_and_follows_a_restarted_one(cfg):
    runner = _runner(cfg)
    zone = runner.zones[0]
    zone.plant_timeout_s, zone.neighbour_timeout_s = 10.0, float("inf")
    m0 = next(a.message for a in runner.round.begin_period() if isinstance(a, Send)
              and a.topic == topics.zone_measurement(zone.bess_node))
    zone.on_measurement(dataclasses.replace(m0, period=500), now_s=0.0)
    assert zone.on_tick(9.0) == []
    (lost,) = zone.on_tick(10.5)
    assert isinstance(lost, PlantLost) and lost.period == 500
    assert zone.on_tick(20.0) == []  # reported once
    out = zone.on_measurement(m0, now_s=21.0)  # the restarted plant begins at period 0 again
    assert out and isinstance(out[0], Send) and out[0].message.period == 0 and zone.rejected == 0


@pytest.mark.parametrize("box_fraction", [0.05, 1.0])
def test_a_plausible_forged_packet_does_not_knock_the_feeder_out_of_convergence(cfg, feeder, box_fraction):
    """One forged multiplier packet within the bounds (a twentieth of the dual box, or at its edge) once drove every
    later period to the iteration cap. The step back-off ended that; since the local step
    (``control.local_step``) the ascent recovers by itself too, with or without the back-off, and every later
    period converges."""
    value = box_fraction * DualBounds.from_config(cfg, feeder).nu
    forged = faults.Schedule(inject=lambda t, k: [(topics.multipliers(21), Multipliers(
        t, k + 40, 0.0, [19], np.full(1, value), np.zeros(1)))] if t == 0 else [])
    off = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, divergence_residual_pu=float("inf")))
    for config, backs_off in ((cfg, True), (off, False)):
        sim = faults.SimulatedFeeder(config, forged, seed=1)
        outcomes = [sim.run_period(t) for t in range(4)]
        assert all(o.converged for o in outcomes[1:]), [o.iterations for o in outcomes]
        assert max(o.iterations for o in outcomes[1:]) < 120, [o.iterations for o in outcomes]
        assert (sum(z.agent.backoffs for z in sim.zones.values()) >= 1) == backs_off


def test_packets_beyond_the_dual_bounds_are_rejected(cfg):
    runner = _runner(cfg)
    zone = next(z for z in runner.zones if z.bess_node == 16)
    (rej,) = zone.on_multipliers(21, Multipliers(0, 1, 0.0, [19], np.full(1, 1e6), np.zeros(1)), 0.0)
    assert isinstance(rej, Rejected) and "bounds" in rej.reason


@pytest.fixture(scope="module")
def campaign(cfg):
    return faults.campaign(cfg, list(faults.scenarios(cfg, 30)), periods=30, seed=1)


def test_fault_campaign_meets_every_goal(campaign):
    names = {r["name"] for r in campaign}
    assert {"controller_kill_restart", "plant_kill_restart", "neighbour_silent", "drop_10pct", "delay_50ms",
            "duplicate_reorder", "future_packet", "absurd_values", "forged_hold", "lifecycle_cycle", "unsigned_packet",
            "replayed_packet"} <= names
    for r in campaign:
        assert r["periods"] == 30 and not r["stalled"], r
        assert r["setpoints_beyond_ratings"] == 0, r
        assert r["overvoltage_minutes"] <= r["fallback_overvoltage_minutes"], r
        assert r["rejoin_periods"] is None or r["rejoin_periods"] <= 1, r
    by = {r["name"]: r for r in campaign}
    assert by["controller_kill_restart"]["fallback_overvoltage_minutes"] > 0  # fallback alone would not hold 1.05
    assert by["controller_kill_restart"]["deadlines_missed"] >= 1  # the fault did happen
    assert by["forged_hold"]["rejected"] >= 30 and by["absurd_values"]["rejected"] >= 60
    # a lost message costs a repeat of its round, not a deadline: the plant never needed the fallback
    assert by["drop_10pct"]["resent_rounds"] > 30 and by["drop_10pct"]["deadlines_missed"] == 0
    assert by["drop_10pct"]["fallback_bess_periods"] == 0 and by["drop_10pct"]["overvoltage_minutes"] == 0
    assert by["unsigned_packet"]["rejected"] >= 60 and by["replayed_packet"]["rejected"] >= 60  # 2 a period
    assert by["duplicate_reorder"]["duplicate_or_late_setpoints"] > 0  # seen and counted, never applied twice


def test_fault_cli_prints_one_json_object(tmp_path):
    out = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.faults", "--transport", "inprocess", "--scenario",
                          "forged_hold", "--periods", "3", "--json"], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    (row,) = json.loads(out.stdout)["scenarios"]
    keys = {"name", "transport", "periods", "stalled", "setpoints_beyond_ratings", "overvoltage_minutes",
            "undervoltage_minutes", "baseline_overvoltage_minutes", "fallback_overvoltage_minutes", "rejoin_periods",
            "rejected"}
    assert keys <= set(row) and row["transport"] == "inprocess" and row["periods"] == 3
    bad = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.faults", "--scenario", "nonsense"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "nonsense" in bad.stderr


def test_held_mode_is_reported_and_the_others_carry_on(cfg):
    sim = faults.SimulatedFeeder(cfg, faults.Schedule(deactivate=(27, 1, 99)), seed=1)
    closed = [sim.run_period(t) for t in range(3)]
    z = cfg.bess.nodes.index(27)
    assert [c.bess_mode[z] for c in closed] == [OPTIMISED, HELD, HELD]
    assert all(c.measurement.applied.p_pu[z] == 0.0 for c in closed[1:])
    assert closed[2].converged  # the other zones converge without it (its last multipliers stand in)


def test_a_strangers_well_formed_setpoint_moves_a_battery_only_without_authentication(cfg):
    """The same forged hold for BESS 25 (P = Q = 0 within the limits: exactly what its controller would
    leave when stepping out, so no plausibility check can tell): it stops the battery for the rest of
    the run when nothing is authenticated, and is rejected by the wire when every packet must carry
    its link's tag."""
    z = cfg.bess.nodes.index(25)

    def forged(t: int, k: int, raw: bool):
        sp = Setpoint(t, 0, 0.0, 0.0, 0.0, 0.0, 0.0)
        return [(topics.setpoint(25), sp.to_cdr() if raw else sp)]

    def applied_p(schedule) -> tuple[list[float], int]:
        sim = faults.SimulatedFeeder(cfg, schedule, seed=1)
        return [float(sim.run_period(t).measurement.applied.p_pu[z]) for t in range(3)], sim.rejected_extra

    open_p, _ = applied_p(faults.Schedule(inject=lambda t, k: forged(t, k, raw=False)))
    tagged_p, wire_rejected = applied_p(faults.Schedule(inject=lambda t, k: forged(t, k, raw=True),
                                                        authenticated=True))
    baseline_p, _ = applied_p(faults.Schedule())
    assert open_p == [0.0, 0.0, 0.0] and min(baseline_p) < -0.1  # the stranger stopped the battery...
    assert tagged_p == baseline_p and wire_rejected == 3  # ...not with authentication: exactly the undisturbed run
