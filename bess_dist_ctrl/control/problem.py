"""The per-period optimisation problem (33)-(38), shared by the centralised and distributed controllers.

Decision variables: ``P`` and ``Q`` of each BESS (injection positive). With ``p = p_base + B P``:

    min  1/2 p^T R p + 1/2 q^T X q + K/2 (e + dT P)^T R_bb (e + dT P),   e = E_ref - E
    s.t. V_lower <= V0 + R p + X q <= V_upper
         P_min <= P <= P_max,  -Q_max <= Q <= Q_max,  E_min <= E - dT P <= E_max

(see docs/derivation.md for the sign conventions and the corrections to the printed equations).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grid_sim_node.battery import regulation_cost_pu
from grid_sim_node.config import SystemConfig
from grid_sim_node.numbering import reduced_index


@dataclass(frozen=True)
class PeriodProblem:
    """Data of one control period, per unit (energies in p.u.-hours)."""

    p_base: np.ndarray  # (m,) net injection without BESS at non-root nodes
    q_base: np.ndarray
    energy_puh: np.ndarray  # (k,) BESS energy at the start of the period
    v0: float
    v_lower: float
    v_upper: float
    bess_index: np.ndarray  # (k,) reduced node index of each BESS
    p_max: np.ndarray
    q_max: np.ndarray  # linearised, sqrt(S^2 - P_max^2)
    energy_min: np.ndarray
    energy_max: np.ndarray
    energy_ref: np.ndarray  # eq. (16)
    k_weight: float
    period_h: float

    @property
    def curvature(self) -> float:
        """``c = 1 + K dT^2``: curvature of the active-power part relative to R."""
        return 1.0 + self.k_weight * self.period_h**2

    @property
    def energy_gap(self) -> np.ndarray:
        """``e = E_ref - E`` at the start of the period."""
        return self.energy_ref - self.energy_puh


def period_problem(cfg: SystemConfig, p_base: np.ndarray, q_base: np.ndarray, energy_puh: np.ndarray) -> PeriodProblem:
    """Assemble the period problem from the configuration, the base injections and the BESS energies."""
    spec = cfg.bess
    return PeriodProblem(
        p_base=np.asarray(p_base, dtype=float),
        q_base=np.asarray(q_base, dtype=float),
        energy_puh=np.asarray(energy_puh, dtype=float),
        v0=cfg.source_voltage_pu,
        v_lower=cfg.v_lower_pu,
        v_upper=cfg.v_upper_pu,
        bess_index=reduced_index(spec.nodes),
        p_max=spec.p_max_pu,
        q_max=spec.q_max_pu,
        energy_min=spec.soc_min * spec.energy_capacity_puh,
        energy_max=spec.soc_max * spec.energy_capacity_puh,
        energy_ref=spec.soc_reference * spec.energy_capacity_puh,
        k_weight=cfg.soc_weight_k,
        period_h=cfg.control.period_h,
    )


def regulation_cost(problem: PeriodProblem, r_bb: np.ndarray, p_bess: np.ndarray) -> float:
    """BESS regulation cost EF of eq. (23), ``K w^T R_bb w`` with ``w = e + dT P``, for given active power.

    ``r_bb`` is R restricted to the BESS nodes (:meth:`grid_sim_node.feeder.Feeder.r_block`).
    """
    return regulation_cost_pu(problem.k_weight, problem.energy_gap, problem.period_h, r_bb, p_bess)
