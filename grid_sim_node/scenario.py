"""Operating points: PV and load per node for a minute of the day or the static case."""

from __future__ import annotations

import numpy as np

from grid_sim_node.config import SystemConfig


def injections(cfg: SystemConfig, pv_fraction: float, load_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Net injections (PV minus load) at the non-root nodes, without BESS, in per unit."""
    pv = np.zeros(cfg.buses.n_nodes)
    pv[np.asarray(cfg.pv_nodes) - 1] = cfg.pv_rating_pu * pv_fraction
    p = pv - load_fraction * cfg.buses.p_load_peak_pu
    q = -load_fraction * cfg.buses.q_load_peak_pu
    return p[1:], q[1:]


def minute_injections(cfg: SystemConfig, minute: int) -> tuple[np.ndarray, np.ndarray]:
    """Net injections at ``minute`` (0..1439) of the 24-hour profiles."""
    return injections(cfg, float(cfg.pv_fraction[minute]), float(cfg.load_fraction[minute]))


def static_injections(cfg: SystemConfig) -> tuple[np.ndarray, np.ndarray]:
    """Net injections of the static case (paper sec. 5.1)."""
    return injections(cfg, cfg.static.pv_fraction, cfg.static.load_fraction)
