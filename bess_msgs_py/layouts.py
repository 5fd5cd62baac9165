"""Field layouts of the labelled ``std_msgs/Float64MultiArray`` messages (pure Python, no ROS).

Every labelled array starts with the same three meta fields, so runs are reproducible and bags
explain themselves:

    data[0] = control period index (0-based minute of the case)
    data[1] = iteration index within the period (1-based; 0 for per-period messages)
    data[2] = sim time in seconds (the plant's /clock)

``layout.dim[0]`` is labelled ``meta:period,iteration,stamp_s`` with size 3; each further
``dim[i]`` names one block of values as ``<field>:<unit>`` with its size, in order, and
``layout.data_offset`` is 0. A block that is indexed by node carries the node numbers in an
``<field>_nodes`` block before it (node numbers are the 1-based numbers of config/feeder_ieee37.csv).

This module is the single definition of those blocks; ``bess_msgs_py.messages`` turns them into
typed dataclasses and back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

META_LABEL = "meta:period,iteration,stamp_s"
META_SIZE = 3

# topic (relative to the node namespace) -> ordered (block name, unit) of a labelled array.
# "per node" blocks have a variable size given in the layout; scalar blocks have size 1.
LAYOUTS: dict[str, tuple[tuple[str, str], ...]] = {
    # plant -> everyone, every iteration: voltages at all nodes, the loss (eq. 13 and physical) and the
    # BESS regulation cost of eq. (23) for the setpoints applied in that iteration
    "grid/bus_voltage": (("bus_voltage_nodes", "node"), ("bus_voltage_pu", "pu"), ("loss_eq13_pu", "pu"),
                         ("loss_physical_pu", "pu"), ("regulation_cost_pu", "pu")),
    # plant -> one zone's controller, every iteration: what that controller may measure
    "grid/zone_measurement": (("zone_nodes", "node"), ("bus_voltage_pu", "pu"),
                              ("p_base_pu", "pu"), ("q_base_pu", "pu"), ("energy_puh", "puh")),
    # plant -> centralised controller, every period: the full state it needs
    "grid/state": (("state_nodes", "node"), ("p_base_pu", "pu"), ("q_base_pu", "pu"),
                   ("bess_nodes", "node"), ("energy_puh", "puh")),
    # controller -> plant and recorder: BESS setpoint plus the agent's convergence figures
    "bess/setpoint": (("p_setpoint_pu", "pu"), ("q_setpoint_pu", "pu"),
                      ("max_voltage_change_pu", "pu"), ("primal_residual_pu", "pu")),
    # controller -> adjacent zones: nu - dT*kappa and rho at the zone's boundary nodes
    "bess/multipliers": (("boundary_nodes", "node"), ("nu_effective", "pu"), ("rho", "pu")),
    # plant -> recorder/analysis, once per period after the last iteration
    "grid/period_summary": (("iterations", "count"), ("loss_eq13_pu", "pu"), ("loss_physical_pu", "pu"),
                            ("regulation_cost_pu", "pu"), ("v_max_pu", "pu"), ("v_min_pu", "pu"),
                            ("bess_nodes", "node"), ("p_applied_pu", "pu"), ("q_applied_pu", "pu"),
                            ("soc", "fraction"), ("bess_mode", "code"), ("converged", "flag"),
                            # against the centralised optimum of the period (central/period_optimum), both on
                            # the plant's model: empty blocks when no optimum arrived before the period closed
                            ("optimum_objective_pu", "pu"), ("objective_gap_pu", "pu")),
    # centralised controller in its reference role -> plant, once per period: the exact optimum's setpoints
    # (within the limits), for the period summary's gap; they move no battery
    "central/period_optimum": (("bess_nodes", "node"), ("p_optimum_pu", "pu"), ("q_optimum_pu", "pu")),
}


@dataclass(frozen=True)
class LabelledArray:
    """One labelled array split into its meta fields and its named blocks."""

    period: int
    iteration: int
    stamp_s: float
    blocks: dict[str, np.ndarray]

    def scalar(self, name: str) -> float:
        """The single value of a scalar block."""
        return float(self.blocks[name][0])
