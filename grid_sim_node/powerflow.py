"""Power flow of the radial feeder: LinDistFlow (eqs. 8-10) and full DistFlow (eqs. 5-7).

Both take net injections into the grid at the non-root nodes (reduced vectors, see
:mod:`grid_sim_node.feeder`) and the slack voltage, and return node voltages, branch flows and
losses. DistFlow is solved by a backward/forward sweep; each sweep is two sparse triangular
solves, so the cost is linear in the feeder size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bess_msgs_py.errors import PowerFlowError
from grid_sim_node.feeder import Feeder

__all__ = ["SOLVERS", "PowerFlowError", "PowerFlowResult", "distflow", "lindistflow"]


@dataclass(frozen=True)
class PowerFlowResult:
    """Steady state of the feeder for one set of injections (per unit)."""

    voltage_pu: np.ndarray  # (n,) node voltage magnitudes, node 0 the root
    p_branch_pu: np.ndarray  # (m,) active flow on each branch towards its node (sending end)
    q_branch_pu: np.ndarray  # (m,) reactive flow on each branch
    loss_eq13_pu: float  # the paper's eq. (13): sum r P^2 + x Q^2 (V ~ 1)
    loss_physical_pu: float  # sum r (P^2 + Q^2) / V_sending^2
    sweeps: int
    # active power the substation supplies into the feeder, so that supply + sum of injections = loss_physical_pu:
    # DistFlow's root-branch flows (they carry the losses); LinDistFlow's flows are lossless, so its root flows
    # plus loss_physical_pu
    substation_p_pu: float


def _losses(feeder: Feeder, p_branch: np.ndarray, q_branch: np.ndarray, v_sending: np.ndarray) -> tuple[float, float]:
    eq13 = float(feeder.r @ p_branch**2 + feeder.x @ q_branch**2)
    physical = float(feeder.r @ ((p_branch**2 + q_branch**2) / v_sending**2))
    return eq13, physical


def lindistflow(feeder: Feeder, p_inj: np.ndarray, q_inj: np.ndarray, v0: float) -> PowerFlowResult:
    """LinDistFlow: lossless flows, ``V_parent - V_node = r P + x Q``."""
    flows = feeder.branch_flows(np.column_stack((p_inj, q_inj)))  # P and Q in one solve
    p_branch, q_branch = flows[:, 0].copy(), flows[:, 1].copy()
    v = v0 - feeder.path_sum(feeder.r * p_branch + feeder.x * q_branch)
    voltage = np.r_[v0, v]
    v_sending = voltage[feeder.parent_reduced + 1]
    eq13, physical = _losses(feeder, p_branch, q_branch, v_sending)
    supply = float(p_branch[feeder.parent_reduced < 0].sum()) + physical
    return PowerFlowResult(voltage, p_branch, q_branch, eq13, physical, 1, supply)


def distflow(feeder: Feeder, p_inj: np.ndarray, q_inj: np.ndarray, v0: float,
             tol_pu: float = 1e-10, max_sweeps: int = 100) -> PowerFlowResult:
    """Full DistFlow branch-flow model by backward/forward sweep to ``tol_pu`` in voltage.

    Backward: ``A^T P = -p + r l`` (eq. 5), ``A^T Q = -q + x l`` (eq. 6) with the squared current
    ``l = (P^2 + Q^2) / V_sending^2`` of the previous sweep. Forward: squared voltages
    ``V_node^2 = V_sending^2 - 2 (r P + x Q) + (r^2 + x^2) l`` (eq. 7). P and Q go through each solve
    as the two columns of one array.
    """
    r, x = feeder.r, feeder.x
    injection = np.column_stack((p_inj, q_inj))
    rx = np.column_stack((r, x))
    z_sq = r**2 + x**2
    sending = feeder.parent_reduced + 1
    voltage = np.full(feeder.n_nodes, float(v0))
    current_sq = np.zeros(feeder.m)
    for sweep in range(1, max_sweeps + 1):
        flows = feeder.branch_flows(injection, rx * current_sq[:, None])
        p_branch, q_branch = flows[:, 0], flows[:, 1]
        v_sending = voltage[sending]
        current_sq = (p_branch**2 + q_branch**2) / v_sending**2
        drop = 2.0 * (r * p_branch + x * q_branch) - z_sq * current_sq
        v_sq = v0**2 - feeder.path_sum(drop)
        if v_sq.min() <= 0:
            raise PowerFlowError("DistFlow sweep diverged: a squared voltage became non-positive")
        v_new = np.sqrt(v_sq)
        change = np.abs(v_new - voltage[1:]).max()
        voltage[1:] = v_new
        if change < tol_pu:
            flows = feeder.branch_flows(injection, rx * current_sq[:, None])
            p_branch, q_branch = flows[:, 0], flows[:, 1]
            v_sending = voltage[sending]
            eq13, physical = _losses(feeder, p_branch, q_branch, v_sending)
            supply = float(p_branch[feeder.parent_reduced < 0].sum())
            return PowerFlowResult(voltage, p_branch.copy(), q_branch.copy(), eq13, physical, sweep, supply)
    raise PowerFlowError(f"DistFlow sweep did not reach {tol_pu:g} p.u. in {max_sweeps} sweeps")


SOLVERS = {"lindistflow": lindistflow, "distflow": distflow}
