"""Operating points: PV and load per node for a control period of a case."""

from __future__ import annotations

import numpy as np

from grid_sim_node.config import SystemConfig
from grid_sim_node.numbering import full_index


def injections(cfg: SystemConfig, pv_fraction: float, load_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Net injections (PV minus load) at the non-root nodes, without BESS, in per unit."""
    pv = np.zeros(cfg.buses.n_nodes)
    pv[full_index(cfg.pv_nodes)] = cfg.pv_rating_pu * pv_fraction
    p = pv - load_fraction * cfg.buses.p_load_peak_pu
    q = -load_fraction * cfg.buses.q_load_peak_pu
    return p[1:], q[1:]


def period_injections(cfg: SystemConfig, period: int) -> tuple[np.ndarray, np.ndarray]:
    """Net injections in control period ``period`` (0 .. periods_per_day - 1) of the 24-hour profiles."""
    return injections(cfg, float(cfg.pv_fraction[period]), float(cfg.load_fraction[period]))


def static_injections(cfg: SystemConfig) -> tuple[np.ndarray, np.ndarray]:
    """Net injections of the static case (paper sec. 5.1)."""
    return injections(cfg, cfg.static.pv_fraction, cfg.static.load_fraction)


def case_injections(cfg: SystemConfig, case: str, period: int) -> tuple[np.ndarray, np.ndarray]:
    """Net injections of period ``period`` of ``case`` (the static case has one period)."""
    return static_injections(cfg) if case == "static" else period_injections(cfg, period)

