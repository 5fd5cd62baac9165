"""The gap to the centralised optimum in each period summary (a reference centralised controller).

The plant evaluates the reference optimum's setpoints on its own model, so a period that converged has
no gap to speak of and one cut short by the iteration cap has a positive one; the reference changes
nothing that is applied, and an optimum that comes too late or for another feeder is not used.
"""

from __future__ import annotations

import numpy as np
import pytest

from bess_dist_ctrl.control.inprocess import ModeRunner, case_injections, run_static
from bess_dist_ctrl.control.rounds import CentralRound
from bess_msgs_py import cdr, topics
from bess_msgs_py.errors import MessageRejected
from bess_msgs_py.messages import GridState, PeriodOptimum, PeriodSummary
from grid_sim_node.config import SystemConfig, load_system, retuned
from grid_sim_node.feeder import Feeder
from grid_sim_node.rounds import PeriodClosed, Rejected, Send


@pytest.fixture(scope="module")
def cfg() -> SystemConfig:
    return load_system()


def static_runner(cfg: SystemConfig, reference: bool, plant_model: str = "lindistflow") -> ModeRunner:
    return ModeRunner(cfg, Feeder(cfg.buses), "distributed", plant_model, cfg.static.soc_initial,
                      lambda t: case_injections(cfg, "static", t), n_periods=1, reference=reference)


def test_a_converged_period_has_no_gap_and_the_reference_changes_nothing(cfg: SystemConfig) -> None:
    with_ref = static_runner(cfg, reference=True).run_period()
    without = static_runner(cfg, reference=False).run_period()
    central = run_static(cfg, "centralized", record=False)
    assert without.objective_gap_pu is None
    assert with_ref.iterations == without.iterations
    np.testing.assert_array_equal(with_ref.p_pu, without.p_pu)
    np.testing.assert_array_equal(with_ref.q_pu, without.q_pu)
    # converged to the stop rule: within a millionth of the objective of the centralised mode's own run
    assert abs(with_ref.objective_gap_pu) < 1e-6 * central.total_cost_pu
    optimum = with_ref.total_cost_pu - with_ref.objective_gap_pu
    assert optimum == pytest.approx(central.total_cost_pu, rel=1e-9)


@pytest.mark.parametrize("cap", [3, 20])
def test_a_period_cut_short_has_a_positive_gap(cfg: SystemConfig, cap: int) -> None:
    short = retuned(cfg, {"max_iterations": cap})
    out = static_runner(short, reference=True).run_period()
    central = run_static(cfg, "centralized", record=False)
    assert out.iterations == cap and not out.converged
    assert out.objective_gap_pu > 1e-6
    assert out.total_cost_pu - out.objective_gap_pu == pytest.approx(central.total_cost_pu, rel=1e-9)


def test_the_gap_is_taken_on_the_plants_model(cfg: SystemConfig) -> None:
    """On the DistFlow plant both objectives are the plant's: the optimum of the linear model need not be
    the plant's optimum, so the gap may have either sign, but it is small and the same setpoints apply."""
    out = static_runner(cfg, reference=True, plant_model="distflow").run_period()
    assert out.objective_gap_pu is not None and abs(out.objective_gap_pu) < 1e-3 * out.total_cost_pu


def test_an_optimum_too_late_ahead_or_for_other_batteries_is_not_used(cfg: SystemConfig) -> None:
    runner = static_runner(cfg, reference=False)
    plant = runner.round
    actions = plant.begin_period()
    assert not any(isinstance(a, Send) and a.topic == topics.GRID_STATE for a in actions)  # not asked for
    bess = list(cfg.bess.nodes)
    zeros = np.zeros(len(bess))
    wrong = plant.on_optimum(PeriodOptimum(0, 0, 0.0, bess[:-1], zeros[:-1], zeros[:-1]))
    ahead = plant.on_optimum(PeriodOptimum(5, 0, 0.0, bess, zeros, zeros))
    assert [type(a) for a in wrong + ahead] == [Rejected, Rejected] and plant.rejected == 2
    # the reference answers after the period closed: counted, the summary without a gap
    reference = CentralRound(cfg, Feeder(cfg.buses), reference=True)
    state = GridState(0, 0, 0.0, list(range(2, cfg.buses.n_nodes + 1)), plant.plant.p_base, plant.plant.q_base,
                      bess, plant.plant.energy_puh.copy())
    (answer,) = [a for a in reference.on_state(state) if isinstance(a, Send)]
    assert answer.topic == topics.PERIOD_OPTIMUM and reference.deactivate(0.0) == []  # it holds nothing
    closed = [a for a in _run_to_close(runner, actions) if isinstance(a, PeriodClosed)]
    assert closed and closed[0].objective_gap_pu is None
    assert plant.on_optimum(answer.message) == [] and plant.late_optima == 1


def _run_to_close(runner: ModeRunner, actions: list) -> list:
    queue, seen = list(actions), []
    while queue:
        action = queue.pop(0)
        seen.append(action)
        if isinstance(action, Send):
            queue += runner.deliver(action)
    return seen


def test_the_summary_carries_the_gap_or_nothing(cfg: SystemConfig) -> None:
    n = len(cfg.bess.nodes)
    base = dict(period=4, iteration=0, stamp_s=240.0, iterations=9, loss_eq13_pu=0.02, loss_physical_pu=0.021,
                regulation_cost_pu=0.001, v_max_pu=1.04, v_min_pu=0.99, bess_nodes=list(cfg.bess.nodes),
                p_applied_pu=np.zeros(n), q_applied_pu=np.zeros(n), soc=np.full(n, 0.5), bess_mode=np.zeros(n))
    for optimum, gap in ((None, None), (0.0209, 0.0001)):
        s = PeriodSummary(**base, converged=False, optimum_objective_pu=optimum, objective_gap_pu=gap)
        back = PeriodSummary.from_msg(s.to_cdr(), topics.PERIOD_SUMMARY)
        assert (back.optimum_objective_pu, back.objective_gap_pu) == (optimum, gap)
    dims, data = PeriodSummary(**base, optimum_objective_pu=1.0, objective_gap_pu=0.5).dims_and_data()
    two = tuple((label, 2, 2) if label.startswith("objective_gap_pu") else (label, size, stride)
                for label, size, stride in dims)
    with pytest.raises(MessageRejected, match="objective_gap_pu"):
        PeriodSummary.from_msg(cdr.encode(two, np.append(data, 0.1)), topics.PERIOD_SUMMARY)
