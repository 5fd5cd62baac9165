"""Tests that kill the surviving mutants of the control modules (issue 11 item 3, docs/mutation.md).

``bess_dist_ctrl.control.central_qp``: the OSQP settings that matter (polishing: the solution meets its
binding limits exactly; warm start; nothing on stdout, no warnings), the accepted statuses, the timing and
the other fields of :class:`CentralSolution`, the elastic fallback (its Hessian through the stationarity of
the elastic problem, its flags), and :func:`kkt_residuals` on small hand-made QPs whose residuals are known.
``bess_dist_ctrl.control.problem``: the period problem holds double-precision arrays.

The two operating points: the paper's static case (every converter charges at its P rating, several Q
ratings bind) and the stressed variant's noon with every battery full (the band cannot be held: elastic).
"""

from __future__ import annotations

import ctypes
import types
import warnings

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from bess_dist_ctrl.control import central_qp
from bess_dist_ctrl.control.central_qp import (
    ELASTIC_CURVATURE,
    ELASTIC_PENALTY,
    CentralizedSolver,
    QpData,
    kkt_residuals,
)
from bess_dist_ctrl.control.problem import PeriodProblem, period_problem
from grid_sim_node.battery import limit_setpoints
from grid_sim_node.config import SystemConfig, stressed_variant
from grid_sim_node.feeder import Feeder
from grid_sim_node.numbering import reduced_index
from grid_sim_node.powerflow import lindistflow
from grid_sim_node.scenario import period_injections, static_injections


def _static(cfg: SystemConfig) -> PeriodProblem:
    """The paper's static case at the config's initial SoC."""
    return period_problem(cfg, *static_injections(cfg), cfg.static.soc_initial * cfg.bess.energy_capacity_puh)


def _stressed_full(cfg: SystemConfig) -> PeriodProblem:
    """The stressed variant's noon with every battery at its SoC ceiling: no battery can charge, and absorbing
    every converter's full reactive rating does not bring the voltages under the upper limit (infeasible)."""
    stressed = stressed_variant(cfg)
    return period_problem(stressed, *static_injections(stressed), cfg.bess.soc_max * cfg.bess.energy_capacity_puh)


def _solver(cfg: SystemConfig, feeder: Feeder) -> CentralizedSolver:
    return CentralizedSolver(feeder, reduced_index(cfg.bess.nodes), cfg.soc_weight_k, cfg.control.period_h)


def _violations(cfg: SystemConfig, feeder: Feeder, problem: PeriodProblem, p: np.ndarray,
                q: np.ndarray) -> dict[str, float]:
    """How far setpoints exceed each limit family, recomputed from the config and the power flow (not from the
    QP's constraint matrix)."""
    spec = cfg.bess
    p_inj = problem.p_base.copy()
    q_inj = problem.q_base.copy()
    p_inj[problem.bess_index] += p
    q_inj[problem.bess_index] += q
    v = lindistflow(feeder, p_inj, q_inj, problem.v0).voltage_pu[1:]
    energy = problem.energy_puh - problem.period_h * p
    q_max = np.sqrt(spec.s_max_pu**2 - spec.p_max_pu**2)
    return {"v_upper": float(np.max(v - problem.v_upper)), "v_lower": float(np.max(problem.v_lower - v)),
            "p": float(np.max(np.abs(p) - spec.p_max_pu)), "q": float(np.max(np.abs(q) - q_max)),
            "e_max": float(np.max(energy - spec.soc_max * spec.energy_capacity_puh)),
            "e_min": float(np.max(spec.soc_min * spec.energy_capacity_puh - energy))}


# --- the hard problem --------------------------------------------------------------------------------------------

def test_the_centralised_solution_meets_its_binding_limits_exactly(cfg: SystemConfig, feeder: Feeder) -> None:
    """Polished (the active-set solution), the static case's optimum charges every battery at exactly its P
    rating and breaks no limit by more than rounding; the ADMM iterate alone is only 1e-10 accurate."""
    problem = _static(cfg)
    sol = _solver(cfg, feeder).solve(problem)
    assert sol.status == "solved" and sol.elastic is False
    np.testing.assert_allclose(sol.p_pu, -cfg.bess.p_max_pu, rtol=0, atol=1e-14)
    worst = _violations(cfg, feeder, problem, sol.p_pu, sol.q_pu)
    assert max(worst.values()) <= 1e-14, worst


def test_a_repeated_period_starts_from_the_previous_solution(cfg: SystemConfig, feeder: Feeder) -> None:
    """The workspace is kept and warm-started: solving the same period again takes fewer iterations than the
    cold solve (the warm start is already optimal) and gives the same setpoints."""
    solver = _solver(cfg, feeder)
    problem = _static(cfg)
    cold = solver.solve(problem)
    warm = solver.solve(problem)
    assert isinstance(cold.iterations, int) and isinstance(warm.iterations, int)
    assert 0 < warm.iterations < cold.iterations
    np.testing.assert_allclose(warm.p_pu, cold.p_pu, atol=1e-12)
    np.testing.assert_allclose(warm.q_pu, cold.q_pu, atol=1e-12)


def _c_flush() -> None:
    """Flush the C library's stdio buffers, so what OSQP printed reaches the captured file descriptors."""
    ctypes.CDLL(None).fflush(None)


@pytest.mark.parametrize("point", [_static, _stressed_full], ids=["hard", "elastic"])
def test_the_solver_writes_nothing_and_warns_nothing(cfg: SystemConfig, feeder: Feeder, capfd: pytest.CaptureFixture,
                                                     point) -> None:
    """stdout carries the studies' JSON: set-up and solve (the hard one, and the elastic one when the hard one is
    infeasible) must print nothing there nor on stderr, and raise no warning (OSQP warns when it has to convert
    a matrix or when ``raise_error`` is left to its default)."""
    problem = point(cfg)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sol = _solver(cfg, feeder).solve(problem)
        _c_flush()
    out, err = capfd.readouterr()
    assert (out, err) == ("", "")
    assert [str(w.message) for w in caught] == []
    assert sol.elastic is (point is _stressed_full)


class _InaccurateOSQP(osqp.OSQP):
    """OSQP whose results say "solved inaccurate" (what it reports when it stops at its iteration limit with the
    looser tolerances met)."""

    def solve(self, raise_error: bool | None = None) -> types.SimpleNamespace:
        result = super().solve(raise_error=raise_error)
        result.info.status = "solved inaccurate"
        return result


def test_an_inaccurate_solution_of_the_hard_problem_is_accepted(cfg: SystemConfig, feeder: Feeder,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """"solved inaccurate" is a solution: returned as the hard one (not sent to the elastic fallback)."""
    problem = _static(cfg)
    exact = _solver(cfg, feeder).solve(problem)
    monkeypatch.setattr(central_qp, "osqp", types.SimpleNamespace(OSQP=_InaccurateOSQP))
    sol = _solver(cfg, feeder).solve(problem)
    assert sol.status == "solved inaccurate"
    assert sol.elastic is False
    np.testing.assert_allclose(sol.p_pu, exact.p_pu, atol=1e-12)
    np.testing.assert_allclose(sol.q_pu, exact.q_pu, atol=1e-12)


class _Clock:
    """A stand-in for ``time``: ``perf_counter`` returns the given readings in turn (seconds)."""

    def __init__(self, *readings: float) -> None:
        self.readings = list(readings)

    def perf_counter(self) -> float:
        return self.readings.pop(0)


@pytest.mark.parametrize("point", [_static, _stressed_full], ids=["hard", "elastic"])
def test_solve_ms_is_the_time_between_the_clock_readings_around_the_solve(
        cfg: SystemConfig, feeder: Feeder, monkeypatch: pytest.MonkeyPatch, point) -> None:
    """The clock is read once before the solver starts and once after the last solve (hard, or elastic when
    the hard problem is infeasible): 0.375 s between the readings is 375 ms."""
    solver = _solver(cfg, feeder)
    clock = _Clock(1000.0, 1000.375)
    monkeypatch.setattr(central_qp, "time", clock)
    sol = solver.solve(point(cfg))
    assert clock.readings == []
    assert sol.solve_ms == pytest.approx(375.0, rel=1e-9)


# --- the elastic fallback ---------------------------------------------------------------------------------------

def _elastic_qp(data: QpData, m: int) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix]:
    """The elastic problem as the docstring of ``_solve_elastic`` states it, variables ``[u, s]``: voltage rows
    ``V - s <= u_v`` and ``V + s >= l_v``, then the P, Q and energy rows unchanged, then ``s >= 0``; cost
    ``1/2 u^T H u + f^T u + penalty * sum(s) + 1/2 c s^T s``."""
    n = data.hessian.shape[0]
    voltage, rest = data.constraints[:m], data.constraints[m:]
    eye = sp.identity(m)
    rows = sp.vstack([sp.hstack([voltage, -eye]), sp.hstack([voltage, eye]),
                      sp.hstack([rest, sp.csc_matrix((rest.shape[0], m))]),
                      sp.hstack([sp.csc_matrix((m, n)), eye])], format="csc")
    hessian = sp.block_diag([data.hessian, ELASTIC_CURVATURE * eye], format="csc")
    return hessian, np.r_[data.linear, np.full(m, ELASTIC_PENALTY)], rows


def test_the_elastic_fallback_solves_the_elastic_problem(cfg: SystemConfig, feeder: Feeder) -> None:
    """At the infeasible point: status solved, flagged elastic, every battery holds P = 0 (full, and discharging
    would raise the voltage) and absorbs exactly its reactive rating; its dual makes the elastic problem's
    Lagrangian stationary (with the slacks recomputed from the voltages), a check that fails if the
    quadratic cost of P and Q is dropped."""
    problem = _stressed_full(cfg)
    solver = _solver(cfg, feeder)
    sol = solver.solve(problem)
    assert sol.status == "solved" and sol.elastic is True
    assert isinstance(sol.iterations, int) and sol.iterations > 0
    q_max = np.sqrt(cfg.bess.s_max_pu**2 - cfg.bess.p_max_pu**2)
    np.testing.assert_allclose(sol.p_pu, 0.0, atol=1e-14)
    np.testing.assert_allclose(sol.q_pu, -q_max, rtol=0, atol=1e-14)
    m = feeder.m
    data = solver.qp_data(problem)
    u = np.r_[sol.p_pu, sol.q_pu]
    voltage_row = data.constraints[:m] @ u
    slack = np.maximum(np.maximum(voltage_row - data.upper[:m], data.lower[:m] - voltage_row), 0.0)
    assert slack.max() > 1e-3  # the band is broken, by more than a millivolt
    hessian, linear, rows = _elastic_qp(data, m)
    z = np.r_[u, slack]
    assert sol.dual.shape == (rows.shape[0],)
    stationarity = hessian @ z + linear + rows.T @ sol.dual
    assert np.max(np.abs(stationarity)) < 1e-9 * ELASTIC_PENALTY


def test_every_elastic_period_of_the_stressed_noon_with_full_batteries_is_solved_exactly(
        cfg: SystemConfig, feeder: Feeder) -> None:
    """The stressed day from 10:00 to 14:00 with every battery at its ceiling, one warm-started solver as the
    central controller uses it: in every period the band cannot be held (elastic), the optimum is the vertex
    P = 0 (full), Q = -Q_max (absorb all it can), and the solver returns it exactly (polished from a tightly
    converged iterate; with OSQP's default tolerances the polish fails in some of these periods and the
    setpoints are off by up to 4e-6)."""
    stressed = stressed_variant(cfg)
    spec = cfg.bess
    q_max = np.sqrt(spec.s_max_pu**2 - spec.p_max_pu**2)
    solver = _solver(stressed, feeder)
    elastic = 0
    for period in range(600, 840):
        problem = period_problem(stressed, *period_injections(stressed, period),
                                 spec.soc_max * spec.energy_capacity_puh)
        sol = solver.solve(problem)
        if not sol.elastic:
            continue
        elastic += 1
        assert sol.status == "solved"
        np.testing.assert_allclose(sol.p_pu, 0.0, rtol=0, atol=1e-13, err_msg=f"period {period}")
        np.testing.assert_allclose(sol.q_pu, -q_max, rtol=0, atol=1e-13, err_msg=f"period {period}")
    assert elastic >= 60  # most of the window (on this feeder 116 of its 240 periods)


def test_a_battery_outside_its_soc_range_is_sent_back_at_full_rating_and_the_rest_optimised(
        cfg: SystemConfig, feeder: Feeder) -> None:
    """One battery two periods' worth of full-rating energy above its ceiling (power_bounds: sent back at full
    rating). The energy rows are widened to that, so the problem stays feasible: the battery discharges at its
    rating and the others get the optimum of the rest. (Found by mutation testing: the hard and the elastic
    problem were both infeasible, and OSQP's 2**31 placeholders reached the limits as every converter's full
    injection.)"""
    spec = cfg.bess
    energy = cfg.static.soc_initial * spec.energy_capacity_puh
    energy[0] = spec.soc_max[0] * spec.energy_capacity_puh[0] + 2.0 * spec.p_max_pu[0] * cfg.control.period_h
    sol = _solver(cfg, feeder).solve(period_problem(cfg, *static_injections(cfg), energy))
    assert sol.status == "solved" and sol.elastic is False
    assert sol.p_pu[0] == pytest.approx(spec.p_max_pu[0], abs=1e-7)
    assert np.all(np.abs(sol.p_pu) <= spec.p_max_pu + 1e-7)
    assert np.all(np.abs(sol.q_pu) <= np.sqrt(spec.s_max_pu**2 - spec.p_max_pu**2) + 1e-7)


def test_a_solve_without_an_answer_gives_safe_setpoints(cfg: SystemConfig, feeder: Feeder,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """If even the elastic problem has no solution, the setpoints are NaN (which the limits make P = Q = 0), never
    OSQP's placeholder x."""
    solver = _solver(cfg, feeder)
    failed = types.SimpleNamespace(x=np.full(64, 2.0**31), y=np.zeros(64),
                                   info=types.SimpleNamespace(status="primal infeasible", iter=25))
    monkeypatch.setattr(solver, "_solve_elastic", lambda data: failed)
    problem = period_problem(cfg, *static_injections(cfg), cfg.static.soc_initial * cfg.bess.energy_capacity_puh)
    solver._hard = types.SimpleNamespace(update=lambda **kw: None, solve=lambda raise_error: failed)  # no answer
    sol = solver.solve(problem)
    assert sol.elastic and sol.status == "primal infeasible"
    assert np.isnan(sol.p_pu).all() and np.isnan(sol.q_pu).all()
    rows = solver.constraints.shape[0]
    assert sol.dual.dtype == np.float64 and sol.dual.shape == (rows,) and np.isnan(sol.dual).all()
    assert isinstance(sol.solve_ms, float) and sol.solve_ms >= 0.0 and sol.iterations == 25
    limited = limit_setpoints(cfg.bess, problem.energy_puh, sol.p_pu, sol.q_pu, cfg.control.period_h)
    np.testing.assert_array_equal(limited.p_pu, 0.0)
    np.testing.assert_array_equal(limited.q_pu, 0.0)


def test_an_infeasible_solve_does_not_drive_the_other_batteries_to_full_injection(cfg: SystemConfig,
                                                                                  feeder: Feeder) -> None:
    """Same point: the setpoints of a failed solve must not be finite numbers outside every rating (they end up
    as each converter's full active and reactive injection at the paper's noon, which is overvoltage)."""
    spec = cfg.bess
    energy = cfg.static.soc_initial * spec.energy_capacity_puh
    energy[0] = spec.soc_max[0] * spec.energy_capacity_puh[0] + 2.0 * spec.p_max_pu[0] * cfg.control.period_h
    sol = _solver(cfg, feeder).solve(period_problem(cfg, *static_injections(cfg), energy))
    assert not np.any(np.isfinite(sol.p_pu) & (np.abs(sol.p_pu) > spec.p_max_pu + 1e-7))  # OSQP's accuracy
    assert not np.any(np.isfinite(sol.q_pu) & (np.abs(sol.q_pu) > spec.s_max_pu + 1e-7))


# --- the period problem -----------------------------------------------------------------------------------------

def test_the_period_problem_holds_double_precision_arrays(cfg: SystemConfig) -> None:
    """Base injections and energies given as single precision (as a bag may store them) or as plain lists are
    kept as float64 arrays of the same values."""
    p, q = static_injections(cfg)
    energy = cfg.static.soc_initial * cfg.bess.energy_capacity_puh
    for convert in (lambda a: a.astype(np.float32), lambda a: [round(v) for v in a.tolist()]):
        args = [convert(a) for a in (p, q, energy)]
        problem = period_problem(cfg, *args)  # type: ignore[arg-type]
        for name, given in zip(("p_base", "q_base", "energy_puh"), args, strict=True):
            value = getattr(problem, name)
            assert value.dtype == np.float64, name
            np.testing.assert_array_equal(value, np.asarray(given, dtype=np.float64))


# --- kkt_residuals ----------------------------------------------------------------------------------------------

def _box_qp(lower: list[float], upper: list[float]) -> QpData:
    """``min 1/2 |u|^2 + f^T u`` with ``f = 0`` over two variables, rows ``lower <= u <= upper``."""
    eye = sp.csc_matrix(np.eye(2))
    return QpData(eye, np.zeros(2), eye, np.array(lower, dtype=float), np.array(upper, dtype=float))


RESIDUAL_NAMES = {"stationarity", "primal_feasibility", "dual_feasibility", "complementarity"}


def test_kkt_residuals_are_zero_at_a_kkt_point_and_named() -> None:
    """u = (1, -1) with bounds u_0 >= 1 (lower active, y_0 = -1) and u_1 <= -1 (upper active, y_1 = +1):
    ``u + y = 0``, feasible, right signs, complementary."""
    data = _box_qp([1.0, -np.inf], [np.inf, -1.0])
    res = kkt_residuals(data, np.array([1.0, -1.0]), np.array([-1.0, 1.0]))
    assert set(res) == RESIDUAL_NAMES
    assert res == {name: 0.0 for name in RESIDUAL_NAMES}


def test_kkt_residuals_measure_a_bound_violation() -> None:
    """u_0 = 0.5 below its lower bound 1 by 0.5 (u_1 inside its finite box)."""
    data = _box_qp([1.0, -2.0], [3.0, 2.0])
    res = kkt_residuals(data, np.array([0.5, 0.0]), np.array([-0.5, 0.0]))
    assert res["primal_feasibility"] == pytest.approx(0.5)
    assert res["stationarity"] == pytest.approx(0.0)


@pytest.mark.parametrize(("y", "wrong"), [((1.0, 0.0), 1.0), ((0.0, -2.0), 2.0)])
def test_kkt_residuals_measure_a_multiplier_of_the_wrong_sign(y: tuple[float, float], wrong: float) -> None:
    """Row 0 has no upper bound (a positive multiplier is infeasible), row 1 no lower bound (a negative one is);
    u = 0 inside both rows; no complementarity residual, since the infinite side has no slack to pair with."""
    data = _box_qp([-1.0, -np.inf], [np.inf, 1.0])
    res = kkt_residuals(data, np.zeros(2), np.array(y))
    assert res["dual_feasibility"] == pytest.approx(wrong)
    assert res["complementarity"] == pytest.approx(0.0)


@pytest.mark.parametrize(("y", "gap"), [((0.5, 0.0), 0.5 * 2.0), ((0.0, -0.25), 0.25 * 3.0)])
def test_kkt_residuals_measure_a_multiplier_on_a_slack_bound(y: tuple[float, float], gap: float) -> None:
    """u = 0, row 0 upper bound 2 (slack 2), row 1 lower bound -3 (slack 3), the other sides infinite: a
    multiplier on a bound that is not tight gives |y| times its slack."""
    data = _box_qp([-np.inf, -3.0], [2.0, np.inf])
    res = kkt_residuals(data, np.zeros(2), np.array(y))
    assert res["complementarity"] == pytest.approx(gap)
    assert res["dual_feasibility"] == pytest.approx(0.0)


def test_kkt_residuals_with_both_bounds_finite_and_a_slack_one() -> None:
    """Both rows finite on both sides, u = 0: row 0's lower bound -1 is 1 away and carries y = -0.5, row 1's upper
    bound 2 is 2 away and carries y = 0.5; complementarity is the largest product, 1.0."""
    data = _box_qp([-1.0, -4.0], [1.0, 2.0])
    res = kkt_residuals(data, np.zeros(2), np.array([-0.5, 0.5]))
    assert res["complementarity"] == pytest.approx(1.0)
    assert res["dual_feasibility"] == 0.0


def test_an_inaccurate_elastic_answer_is_used(cfg: SystemConfig, feeder: Feeder,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """The elastic solve's "solved inaccurate" is an answer (as for the hard solve): its setpoints are kept, not
    replaced by the NaN of a solve without one."""
    solver = _solver(cfg, feeder)
    k = len(cfg.bess.nodes)
    x = np.r_[np.full(k, -0.1), np.full(k, 0.05), np.zeros(64)]
    inaccurate = types.SimpleNamespace(x=x, y=np.zeros(64),
                                       info=types.SimpleNamespace(status="solved inaccurate", iter=7))
    failed = types.SimpleNamespace(x=np.full(64, 2.0**31), y=np.zeros(64),
                                   info=types.SimpleNamespace(status="primal infeasible", iter=25))
    solver._hard = types.SimpleNamespace(update=lambda **kw: None, solve=lambda raise_error: failed)
    monkeypatch.setattr(solver, "_solve_elastic", lambda data: inaccurate)
    problem = period_problem(cfg, *static_injections(cfg), cfg.static.soc_initial * cfg.bess.energy_capacity_puh)
    sol = solver.solve(problem)
    assert sol.elastic and sol.status == "solved inaccurate"
    np.testing.assert_array_equal(sol.p_pu, -0.1)
    np.testing.assert_array_equal(sol.q_pu, 0.05)


def test_the_elastic_solve_reports_a_problem_without_a_point_instead_of_raising(cfg: SystemConfig,
                                                                                 feeder: Feeder) -> None:
    """Energy rows that ask every battery for one and a half times its rating of discharge: no point meets the P,
    Q and energy rows, which the elastic form keeps hard. The elastic solve says so in its status (and ``solve``
    then answers NaN); it does not raise."""
    solver = _solver(cfg, feeder)
    k = len(cfg.bess.nodes)
    data = solver.qp_data(period_problem(cfg, *static_injections(cfg),
                                         cfg.static.soc_initial * cfg.bess.energy_capacity_puh))
    upper = data.upper.copy()
    upper[-k:] = -cfg.control.period_h * 1.5 * cfg.bess.p_max_pu  # -dT P <= -1.5 dT P_max: P >= 1.5 P_max
    lower = np.minimum(data.lower, upper)
    result = solver._solve_elastic(QpData(data.hessian, data.linear, data.constraints, lower, upper))
    assert result.info.status not in ("solved", "solved inaccurate")
