"""The batched kernel (control/batched.py) against the per-agent reference (issue 12, item 3).

The per-agent ZoneAgent code is what the ROS nodes run; the batched kernel must give its iterates to
1e-12: multipliers, minimisers and setpoints per iteration, the per-zone figures the stop rule reads, the
restart of the momentum and the divergence back-off; and its runner the studies' results.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from kernelfixtures import agents_and_kernel, begin_period

from bess_dist_ctrl.control.batched import BatchedRunner, BatchedZones, ZoneBlocks, _LinearResponse
from bess_dist_ctrl.control.dual_ascent import ZoneAgent
from bess_dist_ctrl.control.inprocess import (
    ModeRunner,
    mode_runner,
    neighbour_packets,
    run_day,
    run_static,
)
from bess_dist_ctrl.studies.study import day_study, static_study
from grid_sim_node.choices import DAY
from grid_sim_node.config import ConfigError, SystemConfig
from grid_sim_node.feeder import Feeder, synthetic_system
from grid_sim_node.plant import Plant
from grid_sim_node.scenario import case_injections, injections, static_injections

TOL = 1e-12


def _lockstep(cfg: SystemConfig, feeder: Feeder, agents: list[ZoneAgent], batched: BatchedZones, plant: Plant,
              iterations: int) -> dict[str, float]:
    """Run both for one period in lock step, the plant measuring the agents' setpoints; return the largest gaps."""
    begin_period(cfg, agents, batched, plant.p_base, plant.q_base, plant.energy_puh)
    gaps = dict.fromkeys(("setpoint", "minimiser", "multipliers", "figures"), 0.0)
    for _ in range(iterations):
        packets = neighbour_packets(agents)
        its = [a.compute_setpoint(a.remote_from_packets(packets)) for a in agents]
        p_ref = np.array([it.p_setpoint_pu for it in its])
        q_ref = np.array([it.q_setpoint_pu for it in its])
        p_b, q_b = batched.compute_setpoints()
        gaps["setpoint"] = max(gaps["setpoint"], np.abs(p_b - p_ref).max(), np.abs(q_b - q_ref).max())
        pq = batched.minimiser()
        for z, it in enumerate(its):
            sl = slice(batched.offsets[z], batched.offsets[z + 1])
            gaps["minimiser"] = max(gaps["minimiser"], np.abs(pq[0, sl] - it.p_pu).max(),
                                    np.abs(pq[1, sl] - it.q_pu).max())
        v = plant.measure(p_ref, q_ref).voltage_pu
        figures = np.array([a.update(v[a.model.nodes + 1]) for a in agents])
        dv, res = batched.update(v[batched.nodes + 1])
        finite = np.isfinite(figures[:, 0])
        assert np.array_equal(finite, np.isfinite(dv))
        gaps["figures"] = max(gaps["figures"], np.abs(dv[finite] - figures[finite, 0]).max(initial=0.0),
                              np.abs(res - figures[:, 1]).max())
        for z, a in enumerate(agents):
            gaps["multipliers"] = max(gaps["multipliers"], np.abs(batched.zone_multipliers(z) - a.y.data).max())
    return gaps


@pytest.mark.parametrize(("mode", "momentum_kept"), [("distributed", True), ("distributed", False),
                                                    ("paper_exact", True)])
def test_iterates_equal_the_agents_over_two_periods(cfg: SystemConfig, feeder: Feeder, mode: str,
                                                    momentum_kept: bool) -> None:
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, momentum_across_periods=momentum_kept))
    agents, batched = agents_and_kernel(cfg, feeder, mode)
    plant = Plant(cfg, feeder, "lindistflow", cfg.static.soc_initial)
    plant.set_operating_point(*static_injections(cfg))
    gaps = _lockstep(cfg, feeder, agents, batched, plant, 150)
    # the period's close: its speculative setpoints, computed by both (each takes its local step with them)
    packets = neighbour_packets(agents)
    for a in agents:
        a.compute_setpoint(a.remote_from_packets(packets))
    plant.advance(plant.measure(*batched.compute_setpoints()).applied)  # a second period: warm start
    plant.set_operating_point(*case_injections(cfg, DAY, 800))
    gaps2 = _lockstep(cfg, feeder, agents, batched, plant, 60)
    assert max(gaps.values()) < TOL and max(gaps2.values()) < TOL, (gaps, gaps2)
    assert np.abs(batched.y).max() > 1e-3  # the multipliers moved: the comparison is not of zeros


def test_sparse_operators_equal_the_agents(cfg: SystemConfig, feeder: Feeder) -> None:
    """The sparse path that large feeders take, on IEEE 37."""
    agents, batched = agents_and_kernel(cfg, feeder, "distributed", dense_below=0)
    assert not isinstance(batched._minimiser, np.ndarray)
    assert isinstance(batched._block, ZoneBlocks)  # each zone's block dense, applied size by size
    plant = Plant(cfg, feeder, "lindistflow", cfg.static.soc_initial)
    plant.set_operating_point(*static_injections(cfg))
    gaps = _lockstep(cfg, feeder, agents, batched, plant, 120)
    assert max(gaps.values()) < TOL, gaps


@pytest.mark.parametrize("dense_below", [200, 0])
def test_divergence_back_off_equals_the_agents(cfg: SystemConfig, feeder: Feeder, dense_below: int) -> None:
    """A multiplier far out of place (a forged packet's effect) halves one zone's steps in both codes alike, with
    the dense and with the large feeders' operators (the zone blocks by size: their rows in their own order)."""
    agents, batched = agents_and_kernel(cfg, feeder, "distributed", dense_below=dense_below)
    plant = Plant(cfg, feeder, "lindistflow", cfg.static.soc_initial)
    plant.set_operating_point(*static_injections(cfg))
    _lockstep(cfg, feeder, agents, batched, plant, 30)
    zone, node = 3, 2
    agents[zone].y.data[2 * len(agents[zone].model.nodes) + node] += 0.5  # nu upper of a free node
    batched.y[2 * batched.n + batched.offsets[zone] + node] += 0.5
    gaps = _lockstep(cfg, feeder, agents, batched, plant, 80)
    assert max(gaps.values()) < TOL, gaps
    backoffs = np.array([a.backoffs for a in agents])
    assert backoffs.sum() > 0 and np.array_equal(backoffs, batched.backoffs)


def test_zone_blocks_are_the_block_diagonal_operator_in_their_order() -> None:
    """``ZoneBlocks``: blocks of mixed sizes, applied size by size, give the block-diagonal product in the
    operator's order (``order``), each block's rows alone: a NaN in one block's input stays in that block."""
    rng = np.random.default_rng(7)
    blocks = [rng.normal(size=(f, f)) for f in (3, 1, 2, 3, 1, 4)]
    op = ZoneBlocks(blocks)
    ordered = [blocks[i] for i in op.order]
    assert [b.shape[0] for b in ordered] == sorted(b.shape[0] for b in blocks)
    dense = np.zeros(op.shape)
    at = np.cumsum([0] + [b.shape[0] for b in ordered])
    for b, a in zip(ordered, at[:-1], strict=True):
        dense[a:a + b.shape[0], a:a + b.shape[0]] = b
    x = rng.normal(size=op.shape[1])
    assert np.allclose(op @ x, dense @ x, rtol=0, atol=1e-14)
    x[at[3]] = np.nan  # the first entry of the fourth block in order
    nan = np.isnan(op @ x)
    assert nan[at[3]:at[4]].all() and nan.sum() == at[4] - at[3]


def test_a_large_feeders_response_walks_the_tree(cfg: SystemConfig) -> None:
    """By default the voltages of a feeder with many nodes and batteries come from the tree walk, not from a dense
    sensitivity matrix (at 10,000 buses and 1,164 BESS that would hold 23 million entries), and equal the plant's."""
    syn, feeder = _synthetic(cfg, 2000, 25)
    plant = Plant(syn, feeder, "lindistflow", 0.5)
    plant.set_operating_point(*injections(syn, 0.0, 0.2))
    nodes = np.arange(feeder.m)
    response = _LinearResponse(plant, nodes)
    assert len(nodes) * len(syn.bess.nodes) >= 40_000 and not response.dense
    response.begin_period()
    p, q = np.random.default_rng(11).uniform(-0.05, 0.05, (2, len(syn.bess.nodes)))
    assert np.abs(response.voltage(p, q) - plant.measure(p, q).voltage_pu[nodes + 1]).max() < TOL


def test_linear_response_equals_the_plant(cfg: SystemConfig, feeder: Feeder) -> None:
    """The runner's LinDistFlow voltages, dense and sparse, equal Plant.measure's, also for clipped setpoints."""
    plant = Plant(cfg, feeder, "lindistflow", 0.15)  # near the SoC floor: the P range binds
    plant.set_operating_point(*static_injections(cfg))
    nodes = np.arange(feeder.m)[::-1]
    rng = np.random.default_rng(3)
    for dense_entries in (40_000, 0):
        response = _LinearResponse(plant, nodes, dense_entries)
        assert response.dense == (dense_entries > 0)
        response.begin_period()
        for _ in range(20):
            p, q = rng.uniform(-0.4, 0.4, (2, len(cfg.bess.nodes)))
            ref = plant.measure(p, q)
            assert ref.applied.clipped.any()
            assert np.abs(response.voltage(p, q) - ref.voltage_pu[nodes + 1]).max() < TOL


def test_static_and_day_runs_equal_the_round_machines(cfg: SystemConfig) -> None:
    for mode in ("distributed", "paper_exact"):
        a, b = run_static(cfg, mode), run_static(cfg, mode, kernel="batched")
        assert a.iterations == b.iterations and a.converged == b.converged
        assert np.abs(a.p_pu - b.p_pu).max() < TOL and np.abs(a.q_pu - b.q_pu).max() < TOL
        assert abs(a.loss_eq13_pu - b.loss_eq13_pu) < TOL and abs(a.regulation_cost_pu - b.regulation_cost_pu) < TOL
        assert len(a.history) == len(b.history) == a.iterations
        for ra, rb in zip(a.history, b.history, strict=True):
            assert ra.iteration == rb.iteration
            assert abs(ra.v_max_pu - rb.v_max_pu) < TOL and abs(ra.loss_eq13_pu - rb.loss_eq13_pu) < TOL
            assert np.abs(ra.p_setpoint_pu - rb.p_setpoint_pu).max() < TOL
            for name in ("max_voltage_change_pu", "primal_residual_pu"):
                x, y = getattr(ra, name), getattr(rb, name)
                assert (x == y == np.inf) or abs(x - y) < TOL
    a = run_day(cfg, "distributed", periods=12)
    b = run_day(cfg, "distributed", periods=12, kernel="batched")
    assert np.array_equal(a.iterations, b.iterations)
    assert np.abs(a.soc - b.soc).max() < TOL and np.abs(a.voltage_pu - b.voltage_pu).max() < TOL


# how far the kernels' days may drift apart once an adaptive restart is decided at a rounding tie (below)
TIE_DRIFT_PU = 1e-5


def test_the_whole_day_equals_the_round_machines(cfg: SystemConfig) -> None:
    """All 1440 periods (about 20 s): the same iteration count in every period, setpoints and SoC within
    TIE_DRIFT_PU (the static case, 12 day periods and the noon periods are held to 1e-12 above and below).

    What parts them is an adaptive restart decided at a tie no order of the arithmetic can keep together: a
    zone's step so small that the restart's inner product is 0.0 in one kernel and -5e-32 in the other (traced on
    one host: 2 such splits among the day's 83,363 zone updates, the second at period 650, after which the
    setpoints stay 6.3e-6 p.u. apart; on another host the whole day agreed to 6.3e-14). A form of the local step
    with its operations reordered once flipped a restart at period 627 the same way (8e-6 p.u.)."""
    a = run_day(cfg, "distributed")
    b = run_day(cfg, "distributed", kernel="batched")
    assert np.array_equal(a.iterations, b.iterations)
    gap = np.maximum(np.abs(a.p_pu - b.p_pu).max(axis=1), np.abs(a.q_pu - b.q_pu).max(axis=1))
    soc_gap = np.abs(a.soc - b.soc).max(axis=1)[1:]  # the SoC at the end of each period
    parted = np.flatnonzero((gap >= TOL) | (soc_gap >= TOL))  # the periods after the kernels first part
    assert gap.max() < TIE_DRIFT_PU and soc_gap.max() < TIE_DRIFT_PU, (
        f"the kernels part by {gap.max():.3g} p.u. from period {parted[0]}: more than a restart tie's drift")


@pytest.mark.parametrize("plant_model", ["lindistflow", "distflow"])
def test_noon_periods_equal_the_round_machines(cfg: SystemConfig, feeder: Feeder, plant_model: str) -> None:
    """Consecutive periods around the PV peak (the band and the SoC limits bind), on both plants."""
    first = 700

    def noon(t: int) -> tuple[np.ndarray, np.ndarray]:
        return case_injections(cfg, DAY, first + t)

    ref = ModeRunner(cfg, feeder, "distributed", plant_model, 0.3, noon)
    fast = BatchedRunner(cfg, feeder, "distributed", plant_model, 0.3, noon)
    for _ in range(6):
        a, b = ref.run_period(), fast.run_period()
        assert a.iterations == b.iterations and a.converged == b.converged
        assert np.abs(a.p_pu - b.p_pu).max() < TOL and np.abs(a.q_pu - b.q_pu).max() < TOL
        assert np.abs(a.measurement.voltage_pu - b.measurement.voltage_pu).max() < TOL
    assert np.abs(ref.plant.energy_puh - fast.plant.energy_puh).max() < TOL


def _synthetic(cfg: SystemConfig, n: int, zone_size: int) -> tuple[SystemConfig, Feeder]:
    """A radial feeder of ``n`` buses in connected zones of ``zone_size`` (as bench/bench_core.py cuts them)."""
    return synthetic_system(dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, max_iterations=60)),
                            n, zone_size)


@pytest.mark.parametrize("dense_below", [10_000, 0])
def test_synthetic_feeder_equals_the_round_machines(cfg: SystemConfig, dense_below: int) -> None:
    """Many zones with several neighbours each, dense and sparse operators."""
    syn, feeder = _synthetic(cfg, 120, 10)

    def load(t: int) -> tuple[np.ndarray, np.ndarray]:
        return injections(syn, 0.0, 0.2 + 0.05 * t)

    ref = ModeRunner(syn, feeder, "distributed", "lindistflow", 0.5, load)
    fast = BatchedRunner(syn, feeder, "distributed", "lindistflow", 0.5, load, dense_below=dense_below)
    assert len(ref.zones) > 10
    for _ in range(2):
        a, b = ref.run_period(), fast.run_period()
        assert a.iterations == b.iterations
        assert np.abs(a.p_pu - b.p_pu).max() < TOL and np.abs(a.q_pu - b.q_pu).max() < TOL


def test_kernel_choice(cfg: SystemConfig, feeder: Feeder) -> None:
    with pytest.raises(ConfigError):
        mode_runner(cfg, feeder, "distributed", "lindistflow", 0.5, kernel="gpu")
    assert isinstance(mode_runner(cfg, feeder, "distributed", "lindistflow", 0.5, kernel="batched"), BatchedRunner)
    assert isinstance(mode_runner(cfg, feeder, "centralized", "lindistflow", 0.5, kernel="batched"), ModeRunner)
    assert isinstance(mode_runner(cfg, feeder, "distributed", "lindistflow", 0.5), ModeRunner)
    with pytest.raises(ConfigError):
        BatchedRunner(cfg, feeder, "centralized", "lindistflow", 0.5)


def _close(a: object, b: object, path: str = "") -> None:
    """Nested JSON summaries equal, numbers to 1e-12 relative (timings excepted)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for key in a:
            if key not in ("seconds", "solve_ms"):
                _close(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert b == pytest.approx(a, rel=1e-12, abs=1e-14), path
    else:
        assert a == b, path


def test_studies_with_the_batched_kernel(cfg: SystemConfig, monkeypatch: pytest.MonkeyPatch) -> None:
    """``study --kernel batched`` gives the studies' summaries of the default kernel, and runs the batched one."""
    periods: list[int] = []
    run_period = BatchedRunner.run_period

    def counted(self: BatchedRunner, *args: object, **kwargs: object) -> object:
        periods.append(self.period + 1)
        return run_period(self, *args, **kwargs)

    monkeypatch.setattr(BatchedRunner, "run_period", counted)
    _close(static_study(cfg, "lindistflow"), static_study(cfg, "lindistflow", kernel="batched"))
    assert len(periods) == 2  # distributed and paper_exact
    _close(day_study(cfg, "lindistflow", progress=False, periods=20),
           day_study(cfg, "lindistflow", progress=False, periods=20, kernel="batched"))
    assert len(periods) == 2 + 20
