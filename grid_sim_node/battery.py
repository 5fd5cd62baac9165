"""BESS model: Coulomb counting (eqs. 3 and 15) and the inverter's hardware limits.

Sign convention: ``p`` and ``q`` are injections into the grid; ``p < 0`` charges the battery.
With that convention eq. (15) reads ``E^{n+1} = E^n - dT * P`` (the paper prints ``+``, which is
its charging-positive convention leaking into an injection-positive power balance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grid_sim_node.config import BessSpec, VoltVarCurve


@dataclass(frozen=True)
class LimitedSetpoints:
    """Setpoints after the hardware limits, and which units had to be clipped."""

    p_pu: np.ndarray
    q_pu: np.ndarray
    clipped: np.ndarray  # bool per unit


def power_bounds(p_max: np.ndarray | float, energy_puh: np.ndarray | float, energy_min_puh: np.ndarray | float,
                 energy_max_puh: np.ndarray | float, period_h: float) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on P for one period: converter rating (eq. 29) and SoC range after the period (eq. 32).

    A battery that starts outside its energy range (not reachable from a valid start) is sent back
    at full rating.
    """
    energy = np.asarray(energy_puh, dtype=float)
    lower = np.maximum(-np.asarray(p_max), (energy - energy_max_puh) / period_h)
    upper = np.minimum(np.asarray(p_max), (energy - energy_min_puh) / period_h)
    stuck = lower > upper
    back = np.clip(np.where(energy > energy_max_puh, lower, upper), -np.asarray(p_max), p_max)
    return np.where(stuck, back, lower), np.where(stuck, back, upper)


def active_power_bounds(spec: BessSpec, energy_puh: np.ndarray, period_h: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`power_bounds` for a whole fleet."""
    return power_bounds(spec.p_max_pu, energy_puh, spec.soc_min * spec.energy_capacity_puh,
                        spec.soc_max * spec.energy_capacity_puh, period_h)


def limit_setpoints(spec: BessSpec, energy_puh: np.ndarray, p_cmd: np.ndarray, q_cmd: np.ndarray,
                    period_h: float, tol: float = 1e-12) -> LimitedSetpoints:
    """Apply the limits an inverter enforces: P range, SoC headroom, ``|Q| <= sqrt(S^2 - P^2)`` (eq. 30).

    Non-finite commands are replaced by 0 (a safe setpoint) and reported as clipped.
    """
    p_cmd = np.asarray(p_cmd, dtype=float)
    q_cmd = np.asarray(q_cmd, dtype=float)
    bad = ~(np.isfinite(p_cmd) & np.isfinite(q_cmd))
    p_in = np.where(bad, 0.0, p_cmd)
    q_in = np.where(bad, 0.0, q_cmd)
    lower, upper = active_power_bounds(spec, energy_puh, period_h)
    p = np.clip(p_in, lower, upper)
    q_limit = np.sqrt(np.maximum(spec.s_max_pu**2 - p**2, 0.0))
    q = np.clip(q_in, -q_limit, q_limit)
    clipped = bad | (np.abs(p - p_in) > tol) | (np.abs(q - q_in) > tol)
    return LimitedSetpoints(p, q, clipped)


def advance_energy(energy_puh: np.ndarray, p_pu: np.ndarray, period_h: float) -> np.ndarray:
    """Eq. (15) with injection-positive P: ``E^{n+1} = E^n - dT * P``."""
    return energy_puh - period_h * p_pu


def regulation_cost_pu(k_weight: float, energy_gap_puh: np.ndarray, period_h: float, r_bb: np.ndarray,
                       p_pu: np.ndarray) -> float:
    """BESS regulation cost EF of eq. (23), ``K w^T R_bb w`` with ``w = e + dT P``.

    ``energy_gap_puh`` is ``e = E_ref - E`` at the start of the period; ``r_bb`` is R restricted to
    the BESS nodes (:meth:`grid_sim_node.feeder.Feeder.r_block`); ``p_pu`` the applied active power.
    """
    w = np.asarray(energy_gap_puh) + period_h * np.asarray(p_pu)
    return float(k_weight * w @ r_bb @ w)


def fallback_setpoints(spec: BessSpec, energy_puh: np.ndarray, voltage_pu: np.ndarray, curve: VoltVarCurve,
                       period_h: float) -> LimitedSetpoints:
    """What an inverter does without a controller: autonomous volt-var from its own node voltage.

    ``Q = curve(V) * S_rating`` (IEEE 1547-2018 volt-var, injection positive), ``P`` held at 0; both
    through the inverter limits (a battery outside its SoC range is sent back inside, as
    :func:`power_bounds` says).
    """
    q = curve.q_fraction_at(np.asarray(voltage_pu, dtype=float)) * spec.s_max_pu
    return limit_setpoints(spec, energy_puh, np.zeros_like(q), q, period_h)
