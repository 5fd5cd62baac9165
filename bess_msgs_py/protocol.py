"""The rules of the round protocol that both sides obey (pure Python, no ROS).

A control period ``t`` is a sequence of synchronous rounds keyed by ``(period, iteration)``:

- the plant sends the zone measurements ``(t, 0)`` (voltages without BESS action, the period data);
- a zone controller answers measurement ``(t, k)`` with its boundary multipliers ``(t, k + 1)``;
  once it holds its neighbours' multipliers ``(t, k + 1)`` it sends its setpoint ``(t, k + 1)``,
  carrying the figures (max |dV|, primal residual) of its dual update ``k``;
- the plant, holding every setpoint ``(t, k + 1)``, ends the period at ``k`` if every controller's
  figures meet :class:`StopRule` (or ``k`` reached the cap); else it applies them and sends the
  measurements ``(t, k + 1)``.

Iteration 0 of a setpoint is a *hold* (the controller stepped out; see :data:`HOLD_ITERATION`).
The plant's side is :class:`grid_sim_node.rounds.PlantRound`, the zone controller's
:class:`bess_dist_ctrl.control.rounds.ZoneRound`; this module is what they share.
"""

from __future__ import annotations

from dataclasses import dataclass

from bess_msgs_py.errors import MessageRejected

RoundKey = tuple[int, int]  # (period, iteration)

HOLD_ITERATION = 0  # a setpoint keyed (t, 0) holds the BESS: its controller has stepped out
ITERATION_STAMP_S = 1e-3  # sim time between the stamps of two iterations of one period, s
CLOSE_STAMP_S = ITERATION_STAMP_S / 2  # end-of-period messages: half an iteration after the last one, s

# what drove a BESS in a period (``bess_mode`` of grid/period_summary)
OPTIMISED = 0  # its controller's setpoints, every round
FALLBACK = 1  # its controller missed a round deadline: the inverter's own volt-var, P = 0
HELD = 2  # its controller stepped out (deactivated) and left a hold
BESS_MODES = {OPTIMISED: "optimised", FALLBACK: "fallback", HELD: "held"}


@dataclass(frozen=True)
class StopRule:
    """When a period ends: every controller's last dual update moved no voltage by more than
    ``voltage_change_pu`` and left a primal residual below ``primal_residual_pu``; or the
    period reached ``max_iterations``."""

    voltage_change_pu: float
    primal_residual_pu: float
    max_iterations: int

    def met(self, max_voltage_change_pu: float, primal_residual_pu: float) -> bool:
        """True if one controller's figures meet the rule."""
        return max_voltage_change_pu < self.voltage_change_pu and primal_residual_pu < self.primal_residual_pu


def stamp_s(period: int, iteration: int, period_s: float) -> float:
    """Sim time of the messages of ``(period, iteration)``, s."""
    return period * period_s + iteration * ITERATION_STAMP_S


def check_fresh(topic: str, key: RoundKey, current: RoundKey) -> None:
    """Reject a message whose (period, iteration) is older than ``current``."""
    if key < current:
        raise MessageRejected(topic, f"stale: (period, iteration) {key} is older than {current}")
