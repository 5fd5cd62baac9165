"""Centralised optimum (KKT), the corrected dual-ascent derivation, the neighbour-only property, the bars."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bess_dist_ctrl.control.central_qp import CentralizedSolver, kkt_residuals
from bess_dist_ctrl.control.dual_ascent import StepRule, ZoneAgent
from bess_dist_ctrl.control.inprocess import ModeRunner, neighbour_packets, run_day, run_static
from bess_dist_ctrl.control.problem import period_problem
from bess_dist_ctrl.control.rounds import zone_period_data
from grid_sim_node.scenario import period_injections, static_injections
from grid_sim_node.zones import build_zone_models


def _solver(cfg, feeder):
    return CentralizedSolver(feeder, np.asarray(cfg.bess.nodes) - 2, cfg.soc_weight_k, cfg.control.period_h)


@pytest.mark.parametrize("minute", [None, 300, 690, 780, 1140])
def test_centralised_solution_satisfies_kkt(cfg, feeder, minute):
    p, q = static_injections(cfg) if minute is None else period_injections(cfg, minute)
    energy = np.linspace(0.15, 0.95, len(cfg.bess.nodes)) * cfg.bess.energy_capacity_puh
    problem = period_problem(cfg, p, q, energy)
    solver = _solver(cfg, feeder)
    sol = solver.solve(problem)
    assert sol.status == "solved" and not sol.elastic
    res = kkt_residuals(solver.qp_data(problem), np.r_[sol.p_pu, sol.q_pu], sol.dual)
    assert max(res.values()) < 1e-6, res


def test_voltage_limit_binds_when_bess_is_small_and_kkt_still_holds(cfg, feeder):
    small = dataclasses.replace(cfg, bess=dataclasses.replace(cfg.bess, p_max_pu=cfg.bess.p_max_pu * 0.5,
                                                              s_max_pu=cfg.bess.s_max_pu * 0.6))
    problem = period_problem(small, *static_injections(small), 0.5 * small.bess.energy_capacity_puh)
    solver = _solver(small, feeder)
    sol = solver.solve(problem)
    data = solver.qp_data(problem)
    m = feeder.m
    assert np.max(sol.dual[:m]) > 1e-6  # an upper voltage limit is active
    assert max(kkt_residuals(data, np.r_[sol.p_pu, sol.q_pu], sol.dual).values()) < 1e-6


def test_lagrangian_minimiser_of_the_agents_zeroes_the_gradient_of_the_lagrangian(cfg, feeder):
    """The corrected eqs. (52)-(54): dL/dP = dL/dQ = 0 at the agents' P, Q for arbitrary multipliers."""
    problem = period_problem(cfg, *static_injections(cfg), 0.3 * cfg.bess.energy_capacity_puh)
    models = build_zone_models(cfg, feeder)
    rng = np.random.default_rng(3)
    # the minimiser alone: the local step would first move each zone's own multipliers, while its neighbours'
    # packets hold the values from before theirs (test_local_step_... below)
    agents = [ZoneAgent(mdl, StepRule(local_step=False)) for mdl in models]
    for a in agents:
        a.begin_period(zone_period_data(a.model, problem))
        nz = len(a.model.nodes)
        for name in ("theta_upper", "theta_lower", "nu_upper", "rho_upper", "rho_lower"):
            setattr(a.y, name, rng.uniform(0, 0.05, nz))
        a.y.nu_lower = np.where(np.arange(nz) == a.model.bess_local, rng.uniform(0, 0.05), 0.0)
        a.y.kappa_upper, a.y.kappa_lower = rng.uniform(0, 0.5, 2)
    packets = neighbour_packets(agents)
    m = feeder.m
    p_all, q_all = np.zeros(m), np.zeros(m)
    theta, nu, rho, kappa = np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(m)
    for a in agents:
        it = a.compute_setpoint(a.remote_from_packets(packets))
        p_all[a.model.nodes], q_all[a.model.nodes] = it.p_pu, it.q_pu
        theta[a.model.nodes] = a.y.theta_upper - a.y.theta_lower
        nu[a.model.nodes] = a.y.nu_upper - a.y.nu_lower
        rho[a.model.nodes] = a.y.rho_upper - a.y.rho_lower
        kappa[a.model.nodes[a.model.bess_local]] = a.y.kappa_upper - a.y.kappa_lower
    a_inv = np.linalg.inv(feeder.incidence.toarray())
    r = a_inv @ np.diag(feeder.r) @ a_inv.T
    x = a_inv @ np.diag(feeder.x) @ a_inv.T
    gap = np.zeros(m)
    gap[problem.bess_index] = problem.energy_gap
    k, dt = problem.k_weight, problem.period_h
    # L = 1/2 p'Rp + 1/2 q'Xq + K/2 w'Rw + theta'(V - ...) + nu'P + rho'Q + kappa_up (E - dT P) - kappa_lo (...)
    grad_p = r @ (problem.p_base + p_all) + k * dt * r @ (gap + dt * p_all) + r @ theta + nu - dt * kappa
    grad_q = x @ (problem.q_base + q_all) + x @ theta + rho
    assert np.max(np.abs(grad_p)) < 1e-10 and np.max(np.abs(grad_q)) < 1e-10


def test_neighbour_only_next_update_ignores_non_adjacent_zones(cfg, feeder):
    problem = period_problem(cfg, *static_injections(cfg), 0.5 * cfg.bess.energy_capacity_puh)
    models = build_zone_models(cfg, feeder)

    def agents_after(perturb_zone: int | None):
        agents = [ZoneAgent(mdl, StepRule()) for mdl in models]
        for a in agents:
            a.begin_period(zone_period_data(a.model, problem))
        if perturb_zone is not None:
            target = agents[perturb_zone]
            target.y.nu_upper = target.y.nu_upper + 0.37
            target.y.theta_upper = target.y.theta_upper + 1.5
        return agents

    for zone, model in enumerate(models):
        far = [z for z in range(len(models)) if z != zone and z not in model.neighbour_zones]
        if not far:
            continue
        results = []
        for perturb in (None, far[0]):
            agents = agents_after(perturb)
            packets = neighbour_packets(agents)
            agent = agents[zone]
            it = agent.compute_setpoint(agent.remote_from_packets(packets))
            agent.update(np.full(len(model.nodes), 1.04))
            results.append((it.p_pu.tobytes(), it.q_pu.tobytes(), agent.y.stacked().tobytes()))
        assert results[0] == results[1], f"zone {zone} depends on non-adjacent zone {far[0]}"
        # and it does depend on an adjacent one (the test can fail)
        agents = agents_after(model.neighbour_zones[0])
        it = agents[zone].compute_setpoint(agents[zone].remote_from_packets(neighbour_packets(agents)))
        assert it.p_pu.tobytes() != results[0][0], f"zone {zone} ignores its neighbour"


def test_static_bar_distributed_matches_centralised_from_cold_start(cfg):
    central = run_static(cfg, "centralized")
    dist = run_static(cfg, "distributed")
    assert dist.converged and dist.iterations <= 150
    gap = max(np.abs(dist.p_pu - central.p_pu).max(), np.abs(dist.q_pu - central.q_pu).max())
    assert gap <= 1e-3
    assert abs(dist.loss_eq13_pu / central.loss_eq13_pu - 1.0) <= 0.01
    assert dist.measurement.voltage_pu.max() <= cfg.v_upper_pu + 1e-6
    ratio = central.total_cost_pu / central.loss_eq13_pu
    assert 1.04 <= ratio <= 1.07  # the paper's 1.056-1.058


def test_paper_exact_is_far_from_the_optimum(cfg):
    central = run_static(cfg, "centralized")
    paper = run_static(cfg, "paper_exact")
    assert paper.loss_eq13_pu > 1.05 * central.loss_eq13_pu


def test_step_rule_rejects_unknown_mode():
    with pytest.raises(ValueError, match="unknown"):
        StepRule(mode="fast")


def test_24_hour_bars(cfg):
    none = run_day(cfg, "none")
    central = run_day(cfg, "centralized")
    dist = run_day(cfg, "distributed")
    tol = 1e-9
    assert (none.v_max_pu > cfg.v_upper_pu + tol).sum() > 60  # overvoltage for all to see
    assert (central.v_max_pu > cfg.v_upper_pu + tol).sum() == 0
    assert (central.v_min_pu < cfg.v_lower_pu - tol).sum() == 0
    assert (dist.v_max_pu > cfg.v_upper_pu + tol).sum() <= 5
    for run in (central, dist):
        assert run.soc.min() >= cfg.bess.soc_min[0] - 1e-9 and run.soc.max() <= cfg.bess.soc_max[0] + 1e-9
    assert central.seconds + dist.seconds + none.seconds < 60


def test_setpoints_that_leave_the_zone_rounds_are_within_the_limits(cfg, feeder):
    """Near-full batteries at noon: every setpoint the zone machines send (each iteration) is within the limits."""
    runner = ModeRunner(cfg, feeder, "distributed", "lindistflow", 0.99)
    energy = runner.plant.energy_puh.copy()
    out = runner.run_period(*period_injections(cfg, 720), record=True)
    assert out.history
    for rec in out.history:
        p, q = rec.p_setpoint_pu, rec.q_setpoint_pu
        assert np.all(np.abs(p) <= cfg.bess.p_max_pu + 1e-12)
        assert np.all(np.abs(q) <= cfg.bess.q_max_pu + 1e-12)
        # near-full batteries may not charge beyond SoC max in one period
        assert np.all(energy - cfg.control.period_h * p <= cfg.bess.soc_max * cfg.bess.energy_capacity_puh + 1e-12)
    assert np.any(np.abs(out.p_pu) > 1e-6)  # the batteries do act (the limits are not met by doing nothing)


def test_momentum_carried_across_minutes_saves_iterations_and_keeps_the_optimum(cfg):
    """Evening (PV gone, load ramping): the drift of the optimum is carried by the momentum into each new minute."""
    from grid_sim_node.feeder import Feeder

    results = {}
    for carry in (False, True):
        c = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, momentum_across_periods=carry))
        runner = ModeRunner(c, Feeder(c.buses), "distributed", "lindistflow", 0.5)
        central = ModeRunner(c, Feeder(c.buses), "centralized", "lindistflow", 0.5)
        its, gaps = [], []
        for t in range(1050, 1140):  # evening; the first 30 minutes only leave the cold start behind
            out = runner.run_period(*period_injections(c, t))
            ref = central.run_period(*period_injections(c, t))
            if t < 1080:
                continue
            its.append(out.iterations)
            gaps.append(np.max(np.abs(out.p_pu - ref.p_pu)))
            assert out.converged
        results[carry] = (sum(its), max(gaps))
    assert results[True][0] < 0.8 * results[False][0]
    assert results[True][1] < 5e-3 and results[False][1] < 5e-3
