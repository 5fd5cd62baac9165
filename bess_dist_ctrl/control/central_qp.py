"""Exact centralised solution of the period problem (33)-(38) with OSQP.

Why OSQP: the problem's matrices (Hessian and constraint matrix) are the same every period and
only the linear term and the bounds change, which is exactly what OSQP's ``update`` + warm start
are built for; with solution polishing it returns the exact active-set solution (KKT residuals
~1e-10 here), so it serves as the reference optimum. Clarabel (interior point) is as accurate but
cannot warm-start.

Rows of the constraint matrix, in order: node voltages (m), P bounds (k), Q bounds (k), energy
after the period (k). OSQP's dual ``y`` is positive where an upper bound is active and negative
where a lower bound is; stationarity reads ``H u + f + A^T y = 0``.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from bess_dist_ctrl.control.problem import PeriodProblem
from grid_sim_node.battery import power_bounds
from grid_sim_node.feeder import Feeder

ELASTIC_PENALTY = 1.0e3  # cost per p.u. of voltage-limit violation when the hard problem is infeasible
ELASTIC_CURVATURE = ELASTIC_PENALTY * 1e-3  # and a small quadratic cost 1/2 c s^2 on it: strictly convex


@dataclass(frozen=True)
class CentralSolution:
    p_pu: np.ndarray
    q_pu: np.ndarray
    dual: np.ndarray
    status: str
    solve_ms: float
    elastic: bool  # True when the hard problem was infeasible and voltage limits were relaxed
    iterations: int


@dataclass(frozen=True)
class QpData:
    """The QP of one period in OSQP form: min 1/2 u^T H u + f^T u  s.t.  l <= A u <= u_."""

    hessian: sp.csc_matrix
    linear: np.ndarray
    constraints: sp.csc_matrix
    lower: np.ndarray
    upper: np.ndarray


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence the C library's own prints (OSQP writes 'Polishing not needed' to fd 1 even when quiet).

    stdout carries the studies' JSON, so nothing else may reach it.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class CentralizedSolver:
    """Solve each period's problem exactly; keeps the OSQP workspace for warm starts."""

    def __init__(self, feeder: Feeder, bess_index: np.ndarray, k_weight: float, period_h: float) -> None:
        self.feeder = feeder
        self.bess_index = np.asarray(bess_index)
        k = len(self.bess_index)
        self.r_b = feeder.r_columns(self.bess_index)  # (m, k)
        self.x_b = feeder.x_columns(self.bess_index)
        self.r_bb = self.r_b[self.bess_index]  # = feeder.r_block(bess_index), from the columns already solved
        self.x_bb = self.x_b[self.bess_index]
        self.curvature = 1.0 + k_weight * period_h**2
        self.k_weight = k_weight
        self.period_h = period_h
        h = np.zeros((2 * k, 2 * k))
        h[:k, :k] = self.curvature * self.r_bb
        h[k:, k:] = self.x_bb
        self.hessian = sp.csc_matrix(np.triu(h))
        self._hessian_full = sp.csc_matrix(h)
        energy_rows = np.hstack([-period_h * np.eye(k), np.zeros((k, k))])
        self.constraints = sp.csc_matrix(np.vstack([np.hstack([self.r_b, self.x_b]), np.eye(2 * k), energy_rows]))
        self._hard: osqp.OSQP | None = None

    def qp_data(self, problem: PeriodProblem) -> QpData:
        """The period's QP (linear term and bounds) for ``problem``."""
        v_base = problem.v0 + self.feeder.apply_r(problem.p_base) + self.feeder.apply_x(problem.q_base)
        f = np.r_[self.r_b.T @ problem.p_base + self.k_weight * self.period_h * (self.r_bb @ problem.energy_gap),
                  self.x_b.T @ problem.q_base]
        m = self.feeder.m
        # the energy rows (-dT P, the change of E over the period) are the P range of battery.power_bounds, the one
        # copy of the rule the plant and the agents clip with: within the SoC range after the period (eq. 32) and the
        # rating, and a battery that starts outside its range by more than one period at full rating sent back at
        # full rating (its range as stated would make the problem infeasible)
        p_low, p_high = power_bounds(problem.p_max, problem.energy_puh, problem.energy_min, problem.energy_max,
                                     self.period_h)
        lower = np.r_[np.full(m, problem.v_lower) - v_base, -problem.p_max, -problem.q_max, -self.period_h * p_high]
        upper = np.r_[np.full(m, problem.v_upper) - v_base, problem.p_max, problem.q_max, -self.period_h * p_low]
        return QpData(self._hessian_full, f, self.constraints, lower, upper)

    def solve(self, problem: PeriodProblem) -> CentralSolution:
        """Solve the period exactly; fall back to an elastic voltage formulation if infeasible."""
        data = self.qp_data(problem)
        start = time.perf_counter()
        if self._hard is None:
            self._hard = osqp.OSQP()
            self._hard.setup(self.hessian, data.linear, self.constraints, data.lower, data.upper,
                             eps_abs=1e-10, eps_rel=1e-10, max_iter=50000, polishing=True,
                             warm_starting=True, verbose=False)
        else:
            self._hard.update(q=data.linear, l=data.lower, u=data.upper)
        with _quiet_stdout():
            result = self._hard.solve(raise_error=False)
        status = result.info.status
        k = len(self.bess_index)
        if status in ("solved", "solved inaccurate"):
            ms = (time.perf_counter() - start) * 1e3
            return CentralSolution(result.x[:k].copy(), result.x[k:].copy(), result.y.copy(), status, ms, False,
                                   int(result.info.iter))
        sol = self._solve_elastic(data)
        ms = (time.perf_counter() - start) * 1e3
        if sol.info.status not in ("solved", "solved inaccurate"):
            # no answer: OSQP's x then holds placeholders (2**31), which the limits would turn into every converter's
            # full injection; NaN is what limit_setpoints makes a safe setpoint of (P = Q = 0 within the SoC limits)
            nan = np.full(k, np.nan)
            return CentralSolution(nan, nan.copy(), np.full(len(data.lower), np.nan), sol.info.status, ms, True,
                                   int(sol.info.iter))
        return CentralSolution(sol.x[:k].copy(), sol.x[k:2 * k].copy(), sol.y.copy(), sol.info.status, ms, True,
                               int(sol.info.iter))

    def _solve_elastic(self, data: QpData) -> object:
        """Voltage rows become ``l - s <= V <= u + s`` with ``s >= 0`` penalised; P/Q/E stay hard."""
        m = self.feeder.m
        k2 = 2 * len(self.bess_index)
        hessian = sp.block_diag([self.hessian, sp.identity(m) * ELASTIC_CURVATURE], format="csc")
        f = np.r_[data.linear, np.full(m, ELASTIC_PENALTY)]
        a = data.constraints
        voltage = a[:m]
        rest = a[m:]
        rows = sp.vstack([
            sp.hstack([voltage, -sp.identity(m)]),   # V - s <= u
            sp.hstack([voltage, sp.identity(m)]),    # V + s >= l
            sp.hstack([rest, sp.csc_matrix((rest.shape[0], m))]),
            sp.hstack([sp.csc_matrix((m, k2)), sp.identity(m)]),  # s >= 0
        ], format="csc")
        inf = np.full(m, np.inf)
        lower = np.r_[-inf, data.lower[:m], data.lower[m:], np.zeros(m)]
        upper = np.r_[data.upper[:m], inf, data.upper[m:], inf]
        solver = osqp.OSQP()
        solver.setup(hessian, f, rows, lower, upper, eps_abs=1e-9, eps_rel=1e-9, max_iter=50000,
                     polishing=True, verbose=False)
        with _quiet_stdout():
            return solver.solve(raise_error=False)


def kkt_residuals(data: QpData, u: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """KKT residuals of ``(u, y)`` for the QP in OSQP form (all should be ~0 at the optimum)."""
    au = data.constraints @ u
    stationarity = data.hessian @ u + data.linear + data.constraints.T @ y
    primal = np.maximum(np.maximum(data.lower - au, au - data.upper), 0.0)
    y_upper = np.maximum(y, 0.0)
    y_lower = np.minimum(y, 0.0)
    # dual feasibility: y may be positive only on rows with a finite upper bound, negative on a finite lower
    dual = np.where(np.isfinite(data.upper), 0.0, y_upper) + np.where(np.isfinite(data.lower), 0.0, -y_lower)
    comp = np.abs(y_upper * np.where(np.isfinite(data.upper), data.upper - au, 0.0)) + np.abs(
        y_lower * np.where(np.isfinite(data.lower), au - data.lower, 0.0))
    return {
        "stationarity": float(np.max(np.abs(stationarity))),
        "primal_feasibility": float(np.max(primal)),
        "dual_feasibility": float(np.max(dual)),
        "complementarity": float(np.max(comp)),
    }
