"""Operating points that make each constraint bind, checked against a second formulation (issue 11, items 0-1).

Every point is derived from ``config/system.yaml`` (no number typed in): the static case's injections
(noon) and the day profile's peak-load minute (evening) are scaled so that the unconstrained optimum
of the period problem (the test's own nodal KKT solve, :mod:`nodal_qp`) sits at a chosen fraction of
the converter ratings, and the SoC, the source voltage or the PV rating are then moved from the
config's values just far enough past a limit that it must bind. For each point:

- the centralised solution (``central_qp`` over ``problem``) satisfies the KKT conditions of the nodal
  formulation assembled independently in :mod:`nodal_qp` (incidence matrix, not the path matrices);
- the constraint families that bind there (tight with a positive multiplier) are the expected ones;
- the distributed controller (``ModeRunner``, all seven zones' round machines) reaches that solution.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import nodal_qp as nq
import numpy as np
import pytest

from bess_dist_ctrl.control.central_qp import ELASTIC_CURVATURE, ELASTIC_PENALTY, CentralizedSolver
from bess_dist_ctrl.control.inprocess import ModeRunner
from bess_dist_ctrl.control.problem import period_problem, regulation_cost
from grid_sim_node.config import SystemConfig, stressed_variant
from grid_sim_node.feeder import Feeder
from grid_sim_node.scenario import period_injections, static_injections

INTERIOR_FRACTION = 0.5  # unconstrained optimum at half the nearest rating: nothing binds
BEYOND_FRACTION = 1.5  # ... at 1.5 times a rating: that rating binds
PRIMAL_TOL_PU = 1e-9
STATIONARITY_TOL = 1e-6  # relative to the largest gradient entry (OSQP unpolished at an interior point: 2e-8)
TIGHTER_STOP = 1e-3  # the distributed controller re-run with its stop thresholds this much tighter (and ten
GAP_PER_RESIDUAL = 20.0  # times the iterations) comes within this many of its primal residual threshold of the optimum


@dataclass(frozen=True)
class OperatingPoint:
    """One period to solve: a (possibly modified) config, base injections and BESS energies."""

    cfg: SystemConfig
    p_base: np.ndarray
    q_base: np.ndarray
    energy_puh: np.ndarray


def _reference_energy(cfg: SystemConfig) -> np.ndarray:
    return 0.5 * (cfg.bess.soc_min + cfg.bess.soc_max) * cfg.bess.energy_capacity_puh


def _optimum(point: OperatingPoint) -> tuple[nq.NodalQP, np.ndarray]:
    qp = nq.build(point.cfg, point.p_base, point.q_base, point.energy_puh)
    return qp, nq.unconstrained(qp)


def _q_limit(cfg: SystemConfig) -> np.ndarray:
    return np.sqrt(cfg.bess.s_max_pu**2 - cfg.bess.p_max_pu**2)


def _scaled(cfg: SystemConfig, p: np.ndarray, q: np.ndarray, p_fraction: float, q_fraction: float) -> OperatingPoint:
    """Injections ``p``, ``q`` scaled so the unconstrained optimum (SoC at reference) peaks at the given fractions
    of the P and the S rating. With the SoC at its reference the optimum is linear in the injections."""
    qp, z = _optimum(OperatingPoint(cfg, p, q, _reference_energy(cfg)))
    p_ratio = np.max(np.abs(qp.block(z, "p_bess")) / cfg.bess.p_max_pu)
    q_ratio = np.max(np.abs(qp.block(z, "q_bess")) / _q_limit(cfg))
    return OperatingPoint(cfg, p * p_fraction / p_ratio, q * q_fraction / q_ratio, _reference_energy(cfg))


def _noon(cfg: SystemConfig, p_fraction: float = INTERIOR_FRACTION, q_fraction: float = INTERIOR_FRACTION):
    return _scaled(cfg, *static_injections(cfg), p_fraction, q_fraction)


def _evening(cfg: SystemConfig) -> OperatingPoint:
    minute = int(np.argmax(cfg.load_fraction))  # the day profile's peak load
    return _scaled(cfg, *period_injections(cfg, minute), INTERIOR_FRACTION, INTERIOR_FRACTION)


def _near_energy_limit(point: OperatingPoint, floor: bool) -> OperatingPoint:
    """Every BESS this close to its SoC floor (ceiling) that the largest discharge (charge) of the optimum can
    only half happen within the period."""
    bess, dt = point.cfg.bess, point.cfg.control.period_h
    limit = (bess.soc_min if floor else bess.soc_max) * bess.energy_capacity_puh
    qp, z = _optimum(dataclasses.replace(point, energy_puh=limit))
    wanted = qp.block(z, "p_bess") * (1.0 if floor else -1.0)  # power towards the limit
    assert wanted.max() > 0
    headroom = 0.5 * dt * wanted.max()
    return dataclasses.replace(point, energy_puh=limit + (headroom if floor else -headroom))


def _past_voltage_limit(point: OperatingPoint, upper: bool, fraction: float) -> OperatingPoint:
    """The source voltage moved so the unconstrained optimum's extreme node voltage lies past the band by
    ``fraction`` of what the BESS can move it with half their ratings (all absorbing for the upper
    limit, all injecting for the lower). Only the band binds then; at the small injections of ``point`` the
    profile is flat, so for the upper limit the source (the slack, outside the band) ends slightly above it."""
    cfg = point.cfg
    qp, z = _optimum(point)
    v = qp.block(z, "v")
    node = int(np.argmax(v) if upper else np.argmin(v))
    sign = -1.0 if upper else 1.0
    moved = nq.complete(qp, qp.block(z, "p_bess") + sign * 0.5 * cfg.bess.p_max_pu,
                        qp.block(z, "q_bess") + sign * 0.5 * _q_limit(cfg))
    reach = abs(qp.block(moved, "v")[node] - v[node])
    limit = cfg.v_upper_pu if upper else cfg.v_lower_pu
    v0 = cfg.source_voltage_pu + (limit - v[node]) - sign * fraction * reach
    return dataclasses.replace(point, cfg=dataclasses.replace(cfg, source_voltage_pu=v0))


def _stressed_noon(cfg: SystemConfig) -> OperatingPoint:
    """Item 0: the config's stressed variant (PV at ``cases.stressed.pv_scale``) in the static case."""
    stressed = stressed_variant(cfg)
    return OperatingPoint(stressed, *static_injections(stressed), cfg.static.soc_initial * cfg.bess.energy_capacity_puh)


def _noon_full(cfg: SystemConfig) -> OperatingPoint:
    """The static case (the paper's noon) with every battery at its SoC ceiling: it cannot charge, so the
    converters' reactive power has to hold the band."""
    return OperatingPoint(cfg, *static_injections(cfg), cfg.bess.soc_max * cfg.bess.energy_capacity_puh)


def _stressed_day_noon(cfg: SystemConfig) -> OperatingPoint:
    """Item 0: the stressed day's period at the static case's minute, SoC at the day's start value."""
    stressed = stressed_variant(cfg)
    period = round(cfg.static.minute * 60.0 / cfg.control.period_s)
    return OperatingPoint(stressed, *period_injections(stressed, period),
                          cfg.day_soc_initial * cfg.bess.energy_capacity_puh)


def _evening_low_source(cfg: SystemConfig, feeder: Feeder) -> OperatingPoint:
    """The day's peak-load minute in full with the source voltage lowered half-way from where the band starts to
    bind (the band-free optimum's lowest voltage at the limit) to where the problem becomes infeasible (every
    BESS injecting at full rating)."""
    minute = int(np.argmax(cfg.load_fraction))
    point = OperatingPoint(cfg, *period_injections(cfg, minute), cfg.day_soc_initial * cfg.bess.energy_capacity_puh)
    qp = nq.build(cfg, point.p_base, point.q_base, point.energy_puh)
    full = nq.complete(qp, cfg.bess.p_max_pu, _q_limit(cfg))
    band_free = dataclasses.replace(period_problem(cfg, point.p_base, point.q_base, point.energy_puh),
                                    v_lower=-np.inf, v_upper=np.inf)
    sol = _solver(cfg, feeder).solve(band_free)
    free = nq.complete(qp, sol.p_pu, sol.q_pu)
    drop_infeasible = cfg.source_voltage_pu - qp.block(full, "v").min()
    drop_binding = cfg.source_voltage_pu - qp.block(free, "v").min()
    v0 = cfg.v_lower_pu + 0.5 * (drop_infeasible + drop_binding)
    return dataclasses.replace(point, cfg=dataclasses.replace(cfg, source_voltage_pu=v0))


# name -> (how the point is made from the config and the feeder, the constraint families expected to bind there)
CASES = {
    "interior": (lambda c, f: _noon(c), set()),
    "p_rating": (lambda c, f: _noon(c, p_fraction=BEYOND_FRACTION), {"p_rating"}),
    "s_rating": (lambda c, f: _noon(c, q_fraction=BEYOND_FRACTION), {"s_rating"}),
    "soc_floor": (lambda c, f: _near_energy_limit(_evening(c), floor=True), {"soc_floor"}),
    "soc_ceiling": (lambda c, f: _near_energy_limit(_noon(c), floor=False), {"soc_ceiling"}),
    "v_upper": (lambda c, f: _past_voltage_limit(_noon(c), upper=True, fraction=0.1), {"v_upper"}),
    "v_lower": (lambda c, f: _past_voltage_limit(_evening(c), upper=False, fraction=0.05), {"v_lower"}),
    "v_upper_flat": (lambda c, f: _past_voltage_limit(_noon(c), upper=True, fraction=0.05), {"v_upper"}),
    "v_lower_flat": (lambda c, f: _past_voltage_limit(_evening(c), upper=False, fraction=0.1), {"v_lower"}),
    "evening_low_source": (_evening_low_source, {"v_lower", "p_rating", "s_rating"}),
    "noon_full_batteries": (lambda c, f: _noon_full(c), {"v_upper", "s_rating", "soc_ceiling"}),
    "stressed_static": (lambda c, f: _stressed_noon(c), {"v_upper", "p_rating", "s_rating"}),
    "stressed_day_noon": (lambda c, f: _stressed_day_noon(c), {"v_upper", "p_rating", "s_rating"}),
}


def _solver(cfg: SystemConfig, feeder: Feeder) -> CentralizedSolver:
    return CentralizedSolver(feeder, np.asarray(cfg.bess.nodes) - 2, cfg.soc_weight_k, cfg.control.period_h)


def _central(point: OperatingPoint, feeder: Feeder):
    cfg = point.cfg
    return _solver(cfg, feeder).solve(period_problem(cfg, point.p_base, point.q_base, point.energy_puh))


def _distributed(point: OperatingPoint, feeder: Feeder):
    soc = point.energy_puh / point.cfg.bess.energy_capacity_puh
    runner = ModeRunner(point.cfg, feeder, "distributed", "lindistflow", soc,
                        lambda t: (point.p_base, point.q_base), n_periods=1)
    return runner.run_period()


@pytest.fixture(scope="module")
def points(cfg, feeder):
    return {name: make(cfg, feeder) for name, (make, _) in CASES.items()}


@pytest.mark.parametrize("name", CASES)
def test_centralised_optimum_is_a_kkt_point_of_the_nodal_formulation_with_the_expected_active_set(
        name, points, feeder):
    point = points[name]
    sol = _central(point, feeder)
    assert sol.status == "solved" and not sol.elastic
    qp = nq.build(point.cfg, point.p_base, point.q_base, point.energy_puh)
    report = nq.kkt(qp, nq.complete(qp, sol.p_pu, sol.q_pu))
    assert report.primal < PRIMAL_TOL_PU, report
    assert report.stationarity < STATIONARITY_TOL * report.gradient_scale, report
    assert report.binding_families == CASES[name][1], (report.tight, report.binding)


# The two flat band-only points (v_upper_flat, v_lower_flat) did not converge while the voltage multipliers took
# the same step fraction as the others (0.45): with a flat profile many nearly parallel voltage rows turn active
# together and the per-node steps add up (setpoint gap 1e-2 p.u. after 3000 iterations). Found by issue 11; fixed by
# control.voltage_step_scale (docs/derivation.md), and these two points are what shows it.
# noon_full_batteries (the paper's static case with every battery at its SoC ceiling, found by the property tests at
# a neighbouring point) was reached too slowly: from a cold start the config's stop rule was met only at iteration
# 437, past the config's cap of 300, so it was a strict xfail here (issue 12, item 4). With the local step
# (control.local_step, docs/derivation.md) it meets the rule at iteration 265 and is an ordinary point again.


def _tighter(cfg: SystemConfig) -> SystemConfig:
    c = cfg.control
    return dataclasses.replace(cfg, control=dataclasses.replace(
        c, stop_voltage_change_pu=c.stop_voltage_change_pu * TIGHTER_STOP,
        stop_primal_residual_pu=c.stop_primal_residual_pu * TIGHTER_STOP,
        max_iterations=round(c.max_iterations * 10)))


@pytest.mark.parametrize("name", CASES)
def test_distributed_controller_meets_the_stop_rule_within_the_cap_and_holds_the_band(name, points, feeder):
    """With the config's stop rule: converged within the config's iteration cap, and inside the band (held at a
    binding limit) up to what a setpoint error of the stop rule's primal residual moves a voltage."""
    point = points[name]
    cfg = point.cfg
    qp = nq.build(cfg, point.p_base, point.q_base, point.energy_puh)
    k = len(cfg.bess.nodes)
    reach = np.max(np.abs(qp.block(nq.complete(qp, np.ones(k), np.ones(k)) - nq.complete(qp, np.zeros(k),
                                                                                       np.zeros(k)), "v")))
    dist = _distributed(point, feeder)
    assert dist.converged and dist.iterations <= cfg.control.max_iterations
    v = dist.measurement.voltage_pu[1:]  # the band is on the non-root nodes
    tol = reach * cfg.control.stop_primal_residual_pu
    assert cfg.v_lower_pu - tol < v.min() and v.max() < cfg.v_upper_pu + tol, (v.min(), v.max(), tol)
    if "v_upper" in CASES[name][1]:
        assert v.max() > cfg.v_upper_pu - tol
    if "v_lower" in CASES[name][1]:
        assert v.min() < cfg.v_lower_pu + tol


@pytest.mark.parametrize("name", CASES)
def test_distributed_controller_reaches_the_centralised_optimum(name, points, feeder):
    """With the stop thresholds a thousand times tighter and ten times the cap: the centralised solution, every
    point (noon_full_batteries included: 1001 iterations)."""
    point = points[name]
    central = _central(point, feeder)
    tight = _tighter(point.cfg)
    dist = _distributed(dataclasses.replace(point, cfg=tight), feeder)
    assert dist.converged
    gap = max(np.abs(dist.p_pu - central.p_pu).max(), np.abs(dist.q_pu - central.q_pu).max())
    assert gap < GAP_PER_RESIDUAL * tight.control.stop_primal_residual_pu, gap


def test_the_kkt_check_rejects_a_point_off_the_optimum(points, feeder):
    """The check can fail: the optimum moved by a small step along a feasible direction is no KKT point."""
    point = points["interior"]
    sol = _central(point, feeder)
    qp = nq.build(point.cfg, point.p_base, point.q_base, point.energy_puh)
    step = 1e-3 * point.cfg.bess.p_max_pu
    report = nq.kkt(qp, nq.complete(qp, sol.p_pu + step, sol.q_pu))
    assert report.primal < PRIMAL_TOL_PU
    assert report.stationarity > 100 * STATIONARITY_TOL * report.gradient_scale


def _infeasible_noon(cfg: SystemConfig) -> OperatingPoint:
    """The static case with PV scaled past where even every BESS absorbing at full rating leaves a node above the
    band (by a fifth of that scale): the hard problem is infeasible and the elastic formulation answers."""
    p, q = static_injections(cfg)
    p_pv = static_injections(dataclasses.replace(cfg, pv_rating_pu=0.0))[0]
    energy = _reference_energy(cfg)
    absorb_p, absorb_q = -cfg.bess.p_max_pu, -_q_limit(cfg)
    qp_none = nq.build(cfg, p_pv, q, energy)
    qp_pv = nq.build(cfg, p, q, energy)
    v_none = qp_none.block(nq.complete(qp_none, absorb_p, absorb_q), "v")
    rise = qp_pv.block(nq.complete(qp_pv, absorb_p, absorb_q), "v") - v_none  # voltage rise per unit of PV scale
    scale = 1.2 * np.min((cfg.v_upper_pu - v_none)[rise > 0] / rise[rise > 0])
    return OperatingPoint(cfg, p_pv + scale * (p - p_pv), q, energy)


def test_elastic_solution_is_a_kkt_point_of_the_elastic_nodal_formulation(cfg, feeder):
    point = _infeasible_noon(cfg)
    sol = _central(point, feeder)
    assert sol.elastic
    qp = nq.elastic(nq.build(cfg, point.p_base, point.q_base, point.energy_puh), ELASTIC_PENALTY, ELASTIC_CURVATURE)
    z = nq.complete_elastic(qp, cfg, sol.p_pu, sol.q_pu)
    assert z[-qp.m:].max() > 1e3 * PRIMAL_TOL_PU  # the band is violated: infeasible indeed
    report = nq.kkt(qp, z)
    assert report.primal < PRIMAL_TOL_PU, report
    assert report.stationarity < STATIONARITY_TOL * report.gradient_scale, report


def test_regulation_cost_is_the_soc_term_of_the_nodal_objective(cfg, feeder, points):
    """EF of eq. (23), as the plant reports it, is K w^T R_bb w with w = E_ref - E + dT P: twice the SoC term of
    the nodal objective (R_bb walked from the bus table, E_ref the SoC median of eq. 4)."""
    from grid_sim_node.plant import Plant

    point = points["soc_floor"]  # far from the SoC reference, so the term is large
    sol = _central(point, feeder)
    plant = Plant(cfg, feeder, "lindistflow", point.energy_puh / cfg.bess.energy_capacity_puh)
    w = _reference_energy(cfg) - point.energy_puh + cfg.control.period_h * sol.p_pu
    r_bb = nq.shared_path_resistance(cfg, cfg.bess.nodes)
    expected = cfg.soc_weight_k * w @ r_bb @ w
    assert expected > 0
    assert abs(plant.regulation_cost_pu(sol.p_pu) - expected) < 1e-12 * expected
    problem = period_problem(cfg, point.p_base, point.q_base, point.energy_puh)
    assert abs(regulation_cost(problem, r_bb, sol.p_pu) - expected) < 1e-12 * expected
