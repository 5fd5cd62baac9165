"""Tests written for the surviving mutants of the dual-ascent update (issue 11; docs/mutation.md).

Each test pins down one behaviour of ``bess_dist_ctrl/control/dual_ascent.py`` that the batched-kernel
comparison and the study tests do not reach: the multiplier layout, the guards, the clip of a command into
the BESS box, the neighbour packets, the dual box, the cold start, the primal residual, the back-off and the
momentum's restart. Expectations come from the docstrings, the configuration and computations written out here
(the dual gradient of (43)-(50), the residual, the Jacobi steps and the t recursion), never from numbers of a run.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bess_dist_ctrl.control.dual_ascent import (
    ACCELERATED,
    PAPER_EXACT,
    STEP_RULES,
    Multipliers,
    StepRule,
    ZoneAgent,
    ZoneIterate,
    ZoneLimits,
)
from bess_dist_ctrl.control.inprocess import neighbour_packets
from bess_dist_ctrl.control.problem import period_problem
from bess_dist_ctrl.control.rounds import zone_period_data
from grid_sim_node.config import SystemConfig
from grid_sim_node.feeder import Feeder
from grid_sim_node.plant import Plant
from grid_sim_node.scenario import static_injections
from grid_sim_node.zones import ZoneModel, build_zone_models, cut_zones


@pytest.fixture(scope="module")
def models(cfg: SystemConfig, feeder: Feeder) -> list[ZoneModel]:
    return build_zone_models(cfg, feeder)


# the update's step alone: no local step in compute_setpoint (tests of the minimiser and of one update)
MINIMISER_ONLY = StepRule(local_step=False)


def _agents(cfg: SystemConfig, models: list[ZoneModel], rule: StepRule, soc: float = 0.5) -> list[ZoneAgent]:
    problem = period_problem(cfg, *static_injections(cfg), soc * cfg.bess.energy_capacity_puh)
    agents = [ZoneAgent(m, rule) for m in models]
    for a in agents:
        a.begin_period(zone_period_data(a.model, problem))
    return agents


# --- the multiplier layout --------------------------------------------------------------------------------
def test_the_multiplier_buffer_is_six_blocks_and_two_scalars() -> None:
    nz = 3
    y = Multipliers.zeros(nz)
    assert y.data.shape == (6 * nz + 2,) and not y.data.any()
    names = ("theta_upper", "theta_lower", "nu_upper", "nu_lower", "rho_upper", "rho_lower")
    for i, name in enumerate(names):
        setattr(y, name, np.full(nz, i + 1.0))
    y.kappa_upper, y.kappa_lower = 7.0, 8.0
    assert np.array_equal(y.data, np.r_[np.repeat(np.arange(1.0, 7.0), nz), 7.0, 8.0])
    for i, name in enumerate(names):
        assert np.array_equal(getattr(y, name), np.full(nz, i + 1.0))
    assert (y.kappa_upper, y.kappa_lower) == (7.0, 8.0)
    y.theta_lower[1] = -1.0  # a block is a view into the buffer
    assert y.data[nz + 1] == -1.0
    copy = y.stacked()
    copy[:] = 0.0
    assert y.data[-1] == 8.0


# --- the guards ---------------------------------------------------------------------------------------------
def test_an_unknown_step_rule_is_refused_with_the_known_ones() -> None:
    assert STEP_RULES == (PAPER_EXACT, ACCELERATED)
    for mode in STEP_RULES:
        assert StepRule(mode=mode).mode == mode
    with pytest.raises(ValueError, match=r"^step rule 'nesterov' unknown; expected one of \('paper_exact', "
                                         r"'accelerated'\)$"):
        StepRule(mode="nesterov")


def test_an_update_before_a_setpoint_is_refused(cfg: SystemConfig, models: list[ZoneModel]) -> None:
    agent = ZoneAgent(models[0], StepRule())
    with pytest.raises(AssertionError, match=r"^begin_period\(\) first$"):
        agent.compute_setpoint(np.zeros((2, len(models[0].remote_nodes))))
    with pytest.raises(AssertionError, match=r"^begin_period\(\) first$"):
        agent.boundary_multipliers()
    with pytest.raises(AssertionError, match=r"^begin_period\(\) first$"):
        agent.limit(0.0, 0.0)
    with pytest.raises(AssertionError, match=r"^compute_setpoint\(\) first$"):
        agent.update(np.ones(len(models[0].nodes)))
    agent.begin_period(ZoneLimits.from_config(models[0], cfg).period_data(
        np.zeros(len(models[0].nodes)), np.zeros(len(models[0].nodes)), 0.5))
    with pytest.raises(AssertionError, match=r"^compute_setpoint\(\) first$"):  # a period, but no iterate yet
        agent.update(np.ones(len(models[0].nodes)))


# --- the clip of a command into the BESS box ------------------------------------------------------------
def _limits(cfg: SystemConfig, model: ZoneModel) -> ZoneLimits:
    return ZoneLimits.from_config(model, cfg)


def test_a_command_is_clipped_into_the_p_range_and_the_q_rating(cfg: SystemConfig, models: list[ZoneModel]) -> None:
    lim = _limits(cfg, models[0])
    agent = ZoneAgent(models[0], StepRule())
    nz = len(models[0].nodes)
    agent.begin_period(lim.period_data(np.zeros(nz), np.zeros(nz), 0.5 * (lim.energy_min_puh + lim.energy_max_puh)))
    p_max, q_max = lim.p_max, lim.q_max
    assert agent.limit(0.3 * p_max, -0.4 * q_max) == (0.3 * p_max, -0.4 * q_max)
    assert agent.limit(2.0 * p_max, 2.0 * q_max) == (p_max, q_max)
    assert agent.limit(-2.0 * p_max, -2.0 * q_max) == (-p_max, -q_max)
    for bad in (np.nan, np.inf, -np.inf):  # a non-finite command is 0 (inside the range here), P and Q alike
        assert agent.limit(bad, 0.1 * q_max) == (0.0, 0.1 * q_max)
        assert agent.limit(0.1 * p_max, bad) == (0.1 * p_max, 0.0)


def test_a_non_finite_command_of_a_battery_outside_its_range_sends_it_back(cfg: SystemConfig,
                                                                           models: list[ZoneModel]) -> None:
    """``power_bounds``: above the ceiling by more than a period's rating both bounds are +P_max (discharge,
    P > 0 is an injection), below the floor both are -P_max; 0 is outside that range and clipped into it."""
    lim = _limits(cfg, models[0])
    nz = len(models[0].nodes)
    agent = ZoneAgent(models[0], StepRule())
    full_period = lim.p_max * lim.period_h
    for energy, sent_back in ((lim.energy_max_puh + 2 * full_period, lim.p_max),
                              (lim.energy_min_puh - 2 * full_period, -lim.p_max)):
        agent.begin_period(lim.period_data(np.zeros(nz), np.zeros(nz), energy))
        assert agent.limit(np.nan, np.nan) == (sent_back, 0.0)
        assert agent.limit(0.0, 0.0) == (sent_back, 0.0)
    # half a period's worth above the ceiling: the lower bound is the excess over dT, the upper the rating
    agent.begin_period(lim.period_data(np.zeros(nz), np.zeros(nz), lim.energy_max_puh + 0.5 * full_period))
    p, _ = agent.limit(np.inf, 0.0)
    assert p == pytest.approx(0.5 * lim.p_max, rel=1e-12)
    p, _ = agent.limit(-np.inf, 0.0)
    assert p == pytest.approx(0.5 * lim.p_max, rel=1e-12)
    assert agent.limit(0.9 * lim.p_max, 0.0)[0] == 0.9 * lim.p_max


# --- the neighbour packets --------------------------------------------------------------------------------
def _random_multipliers(agents: list[ZoneAgent], seed: int) -> None:
    rng = np.random.default_rng(seed)
    for a in agents:
        a.y.data[:] = rng.uniform(0.0, 0.05, a.y.data.shape)


def _effective_by_hand(agent: ZoneAgent) -> tuple[np.ndarray, np.ndarray]:
    """``nu - dT kappa`` (kappa only at the BESS node) and ``rho`` from the flat buffer's layout."""
    nz, d, h = len(agent.model.nodes), agent.y.data, agent.period.period_h
    nu = d[2 * nz:3 * nz] - d[3 * nz:4 * nz]
    nu[agent.model.bess_local] -= h * (d[6 * nz] - d[6 * nz + 1])
    return nu, d[4 * nz:5 * nz] - d[5 * nz:6 * nz]


def test_the_packets_carry_the_boundary_values_and_are_read_by_node_number(cfg: SystemConfig,
                                                                         models: list[ZoneModel]) -> None:
    agents = _agents(cfg, models, StepRule())
    _random_multipliers(agents, 5)
    by_node = {}  # reduced node index -> (nu_eff, rho), computed here from every zone's buffer
    for a in agents:
        nu, rho = _effective_by_hand(a)
        by_node.update({int(v): (nu[i], rho[i]) for i, v in enumerate(a.model.nodes)})
        packet = a.boundary_multipliers()
        b = a.model.boundary_local
        assert packet.shape == (2, len(b))
        assert np.array_equal(packet, np.vstack([nu[b], rho[b]]))
    packets = neighbour_packets(agents)
    rng = np.random.default_rng(0)
    reversed_packets = {z: (list(numbers)[::-1], values[:, ::-1]) for z, (numbers, values) in packets.items()}
    for a in agents:
        expected = np.array([by_node[int(v)] for v in a.model.remote_nodes]).T.reshape(2, -1)
        assert np.array_equal(a.remote_from_packets(packets), expected)
        # the same packets with the nodes in another order (each column found again, not taken from the cache)
        assert np.array_equal(a.remote_from_packets(reversed_packets), expected)
        shuffled = {}
        for z, (numbers, values) in packets.items():
            order = rng.permutation(len(numbers))
            shuffled[z] = ([numbers[k] for k in order], values[:, order])
        assert np.array_equal(a.remote_from_packets(shuffled), expected)
        assert np.array_equal(a.remote_from_packets(packets), expected)  # and back


def test_a_packet_without_a_needed_node_or_zone_raises_key_error(cfg: SystemConfig, models: list[ZoneModel]) -> None:
    agents = _agents(cfg, models, StepRule())
    packets = neighbour_packets(agents)
    agent = next(a for a in agents if len(a.model.remote_nodes))
    zone, node = int(agent.model.remote_zone[0]), int(agent.model.remote_nodes[0]) + 2  # node number
    numbers, values = packets[zone]
    keep = [k for k, n in enumerate(numbers) if n != node]
    lacking = dict(packets)
    lacking[zone] = ([numbers[k] for k in keep], values[:, keep])
    with pytest.raises(KeyError, match=rf"^'packet of zone {zone} lacks node {node}'$"):
        agent.remote_from_packets(lacking)
    agent.remote_from_packets(packets)  # the full packet is read (and its columns cached) ...
    with pytest.raises(KeyError, match=rf"^'packet of zone {zone} lacks node {node}'$"):
        agent.remote_from_packets(lacking)  # ... which does not hide a node missing later
    del lacking[zone]
    with pytest.raises(KeyError):
        agent.remote_from_packets(lacking)


# --- the dual box --------------------------------------------------------------------------------------------
def test_the_dual_box_clips_every_block_to_its_bound(cfg: SystemConfig, models: list[ZoneModel]) -> None:
    """Bounds ``[0, b]`` for every inequality multiplier, ``[-b, b]`` for the free equality multipliers (P and Q
    at the nodes without BESS), ``b`` per kind: theta, nu, rho, kappa."""
    model = next(m for m in models if len(m.nodes) > 2)
    nz, bess = len(model.nodes), model.bess_local
    free = np.arange(nz) != bess
    theta, nu, rho, kappa = 1.0, 2.0, 3.0, 4.0
    lower = np.r_[np.zeros(2 * nz), np.where(free, -nu, 0.0), np.zeros(nz), np.where(free, -rho, 0.0), np.zeros(nz),
                  0.0, 0.0]
    upper = np.r_[np.full(2 * nz, theta), np.full(2 * nz, nu), np.full(2 * nz, rho), kappa, kappa]
    agent = ZoneAgent(model, StepRule())
    for value in (100.0, -100.0):
        agent.y.data[:] = value
        agent.set_dual_box(theta, nu, rho, kappa)
        assert np.array_equal(agent.y.data, upper if value > 0 else lower)
    agent.y.data[:] = 0.5
    agent.set_dual_box(theta, nu, rho, kappa)
    assert np.array_equal(agent.y.data, np.full(6 * nz + 2, 0.5))  # inside the box: untouched


def _gradient_by_hand(agent: ZoneAgent, it: ZoneIterate, v: np.ndarray) -> np.ndarray:
    """The dual gradient (43)-(50): every constraint's residual, in the buffer's layout."""
    d, b, nz = agent.period, agent.model.bess_local, len(agent.model.nodes)
    at_bess = np.arange(nz) == b
    energy_next = d.energy_puh - d.period_h * it.p_pu[b]
    return np.r_[v - d.v_upper, d.v_lower - v,
                 it.p_pu - np.where(at_bess, d.p_max, 0.0), np.where(at_bess, -d.p_max - it.p_pu, 0.0),
                 it.q_pu - np.where(at_bess, d.q_max, 0.0), np.where(at_bess, -d.q_max - it.q_pu, 0.0),
                 energy_next - d.energy_max_puh, d.energy_min_puh - energy_next]


def test_a_plain_step_is_the_projected_gradient_inside_the_dual_box(cfg: SystemConfig,
                                                                    models: list[ZoneModel]) -> None:
    """``paper_exact`` with unit steps: ``y + grad`` projected on ``y >= 0`` (free multipliers unbounded) and,
    with a box, on the box as well. A voltage far above the band and large free multipliers make the box bind."""
    rule = StepRule(mode=PAPER_EXACT, paper_theta=1.0, paper_eta=1.0, paper_mu=1.0, paper_kappa=1.0)
    for box in (None, (0.1, 0.2, 0.3, 0.4)):
        agents = _agents(cfg, models, rule)
        agent = next(a for a in agents if len(a.model.nodes) > 2)
        nz, free = len(agent.model.nodes), np.arange(len(agent.model.nodes)) != agent.model.bess_local
        if box is not None:
            agent.set_dual_box(*box)
        agent.y.nu_upper = np.where(free, -0.5, 0.0)
        agent.y.rho_upper = np.where(free, 0.25, 0.0)
        agent.y.kappa_lower = 0.35
        y0 = agent.y.stacked()
        it = agent.compute_setpoint(agent.remote_from_packets(neighbour_packets(agents)))
        v = np.linspace(0.6, 1.4, nz)
        agent.update(v)
        lower = np.r_[np.zeros(2 * nz), np.where(free, -np.inf, 0.0), np.zeros(nz), np.where(free, -np.inf, 0.0),
                      np.zeros(nz + 2)]
        upper = np.full(6 * nz + 2, np.inf)
        if box is not None:
            theta, nu, rho, kappa = box
            lower = np.maximum(lower, np.r_[np.zeros(2 * nz), np.full(nz, -nu), np.zeros(nz), np.full(nz, -rho),
                                            np.zeros(nz + 2)])
            upper = np.r_[np.full(2 * nz, theta), np.full(2 * nz, nu), np.full(2 * nz, rho), kappa, kappa]
        expected = np.clip(y0 + _gradient_by_hand(agent, it, v), lower, upper)
        np.testing.assert_allclose(agent.y.data, expected, rtol=0, atol=1e-14)
        assert np.any(agent.y.data == upper) == (box is not None)
        assert np.any(agent.y.nu_upper[free] < -0.2) == (box is None)  # the free multipliers' floor: -inf or -nu


# --- the cold start -----------------------------------------------------------------------------------------
def test_a_reset_agent_continues_as_a_fresh_one(cfg: SystemConfig, models: list[ZoneModel]) -> None:
    """``reset`` in the middle of a period: multipliers, momentum and the last voltage are forgotten, so the
    agent's next iterations are those of a new agent started on the same period."""
    model = models[1]
    nz, nr = len(model.nodes), len(model.remote_nodes)
    problem = period_problem(cfg, *static_injections(cfg), 0.5 * cfg.bess.energy_capacity_puh)
    data = zone_period_data(model, problem)
    rng = np.random.default_rng(7)
    remotes = rng.uniform(-0.01, 0.01, (8, 2, nr))
    voltages = rng.uniform(0.97, 1.07, (8, nz))
    used = ZoneAgent(model, StepRule())
    used.begin_period(data)
    for k in range(4):
        used.compute_setpoint(remotes[k])
        used.update(voltages[k])
    assert used.y.data.any()
    used.reset()
    assert not used.y.data.any()
    fresh = ZoneAgent(model, StepRule())
    fresh.begin_period(data)
    for k in range(8):
        a, b = used.compute_setpoint(remotes[k]), fresh.compute_setpoint(remotes[k])
        assert np.array_equal(a.p_pu, b.p_pu) and np.array_equal(a.q_pu, b.q_pu)
        fig_a, fig_b = used.update(voltages[k]), fresh.update(voltages[k])
        assert fig_a == fig_b and (k > 0 or fig_a[0] == np.inf)
        assert np.array_equal(used.y.data, fresh.y.data)


def test_a_float32_voltage_reading_is_taken_in_double_precision(cfg: SystemConfig, models: list[ZoneModel]) -> None:
    """The step with a float32 reading equals the step with the same values in float64 (the residuals
    ``v - V_max`` are not rounded to single precision)."""
    model = models[2]
    nz, nr = len(model.nodes), len(model.remote_nodes)
    data = zone_period_data(model, period_problem(cfg, *static_injections(cfg), 0.5 * cfg.bess.energy_capacity_puh))
    v32 = np.random.default_rng(1).uniform(0.95, 1.08, (3, nz)).astype(np.float32)
    runs = []
    for cast in (lambda v: v, lambda v: v.astype(np.float64)):
        agent = ZoneAgent(model, StepRule())
        agent.begin_period(data)
        figures = []
        for v in v32:
            agent.compute_setpoint(np.zeros((2, nr)))
            figures.append(agent.update(cast(v)))
        runs.append((agent.y.stacked(), figures))
    assert np.array_equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1]


# --- what an agent knows of its period -----------------------------------------------------------------------
def test_the_zone_limits_are_the_zones_entries_of_the_configuration(cfg: SystemConfig,
                                                                   models: list[ZoneModel]) -> None:
    spec = cfg.bess
    for model in models:
        z = model.zone_id
        lim = ZoneLimits.from_config(model, cfg)
        expected = {
            "energy_ref_puh": 0.5 * (spec.soc_min[z] + spec.soc_max[z]) * spec.energy_capacity_puh[z],
            "energy_min_puh": spec.soc_min[z] * spec.energy_capacity_puh[z],
            "energy_max_puh": spec.soc_max[z] * spec.energy_capacity_puh[z],
            "p_max": spec.p_max_pu[z],
            "q_max": np.sqrt(spec.s_max_pu[z] ** 2 - spec.p_max_pu[z] ** 2),
            "v_lower": cfg.v_lower_pu, "v_upper": cfg.v_upper_pu,
            "k_weight": cfg.soc_weight_k, "period_h": cfg.control.period_h,
        }
        for name, value in expected.items():
            got = getattr(lim, name)
            assert type(got) is float and got == pytest.approx(value, rel=1e-15, abs=0.0), name
    # a period problem of other limits: ``of`` reads that problem, entry z of each per-unit array
    problem = period_problem(cfg, *static_injections(cfg), 0.5 * spec.energy_capacity_puh)
    k = len(spec.nodes)
    other = dataclasses.replace(problem, energy_ref=np.arange(k) + 0.1, energy_min=np.arange(k) + 0.2,
                                energy_max=np.arange(k) + 0.3, p_max=np.arange(k) + 0.4, q_max=np.arange(k) + 0.5,
                                v_lower=0.91, v_upper=1.09, k_weight=3.0, period_h=0.25)
    for model in models:
        z = model.zone_id
        assert ZoneLimits.of(model, other) == ZoneLimits(z + 0.1, z + 0.2, z + 0.3, z + 0.4, z + 0.5, 0.91, 1.09,
                                                         3.0, 0.25)


def test_the_period_data_holds_float_arrays_and_the_limits(cfg: SystemConfig, models: list[ZoneModel]) -> None:
    lim = ZoneLimits.from_config(models[0], cfg)
    nz = len(models[0].nodes)
    data = lim.period_data(list(range(nz)), np.arange(nz, dtype=np.float32) / 3, 1)
    assert data.p_base.dtype == np.float64 and np.array_equal(data.p_base, np.arange(nz, dtype=float))
    assert data.q_base.dtype == np.float64 and np.array_equal(data.q_base, (np.arange(nz, dtype=np.float32) / 3))
    assert type(data.energy_puh) is float and data.energy_puh == 1.0
    for f in dataclasses.fields(ZoneLimits):
        assert getattr(data, f.name) == getattr(lim, f.name)


def test_begin_period_leaves_the_period_data_untouched(cfg: SystemConfig, models: list[ZoneModel]) -> None:
    """The minimiser's constant ``p_base + K dT e`` is the agent's own copy: the period data (shared with the
    round machine) keep their base injections, and a second start on the same data gives the same iterate."""
    model = models[1]
    nr = len(model.remote_nodes)
    problem = period_problem(cfg, *static_injections(cfg), 0.2 * cfg.bess.energy_capacity_puh)  # e far from 0
    data = zone_period_data(model, problem)
    base = data.p_base.copy()
    agent = ZoneAgent(model, MINIMISER_ONLY)
    agent.begin_period(data)
    first = agent.compute_setpoint(np.zeros((2, nr)))
    assert np.array_equal(data.p_base, base)
    agent.begin_period(data)
    again = agent.compute_setpoint(np.zeros((2, nr)))
    assert np.array_equal(first.p_pu, again.p_pu)
    # with zero multipliers, (52): P = -(p_base + K dT e) / (1 + K dT^2), e only at the BESS node
    h, k = data.period_h, data.k_weight
    expected = -(base + np.where(np.arange(len(base)) == model.bess_local,
                                 k * h * (data.energy_ref_puh - data.energy_puh), 0.0)) / (1.0 + k * h * h)
    np.testing.assert_allclose(first.p_pu, expected, rtol=1e-15, atol=1e-15)
    np.testing.assert_array_equal(first.q_pu, -data.q_base)


# --- the primal residual and the divergence back-off ------------------------------------------------------------
def _residual_by_hand(agent: ZoneAgent, it: ZoneIterate, v: np.ndarray) -> tuple[float, int]:
    """``update``'s docstring: the largest violation of any primal constraint (0 if none): a virtual injection at
    a node without BESS, a voltage outside the band, the BESS's P or Q rating, its energy band per hour."""
    d, b = agent.period, agent.model.bess_local
    free = np.arange(len(agent.model.nodes)) != b
    energy_next = d.energy_puh - d.period_h * it.p_pu[b]
    terms = [np.abs(it.p_pu[free]).max(initial=0.0), np.abs(it.q_pu[free]).max(initial=0.0),
             (v - d.v_upper).max(), (d.v_lower - v).max(), abs(it.p_pu[b]) - d.p_max, abs(it.q_pu[b]) - d.q_max,
             (energy_next - d.energy_max_puh) / d.period_h, (d.energy_min_puh - energy_next) / d.period_h, 0.0]
    return float(max(terms)), int(np.argmax(terms))


def test_the_primal_residual_is_the_largest_violation(cfg: SystemConfig, models: list[ZoneModel]) -> None:
    """Multipliers and voltages that put each term of the residual on top in turn, and random ones."""
    model = next(m for m in models if len(m.nodes) > 2)
    nz, nr, b = len(model.nodes), len(model.remote_nodes), model.bess_local
    free = np.arange(nz) != b
    lim = ZoneLimits.from_config(model, cfg)
    p_base, q_base = (x[model.nodes] for x in static_injections(cfg))
    mid = 0.5 * (lim.energy_min_puh + lim.energy_max_puh)
    band = 0.5 * (lim.v_lower + lim.v_upper)
    at_b = np.where(free, 0.0, 1.0)
    cases = [  # (multipliers, voltage, energy)
        ({}, band, mid), ({}, lim.v_upper + 0.3, mid), ({}, lim.v_lower - 0.3, mid),
        ({"theta_upper": 3.0 * (1 - at_b)}, band, mid),  # virtual P and Q at the free nodes
        ({"rho_upper": 1.0 * (1 - at_b)}, band, mid),
        ({"theta_lower": 50.0 * at_b}, band, mid),  # Q at the BESS (and P / c)
        ({"kappa_lower": 5e3}, band, mid), ({"kappa_upper": 5e3}, band, mid),  # P at the BESS only (nu - dT kappa)
        ({"kappa_lower": 5e3}, band, lim.energy_max_puh), ({"kappa_upper": 5e3}, band, lim.energy_min_puh),
    ]
    rng = np.random.default_rng(11)
    for _ in range(6):
        cases.append((None, rng.uniform(0.8, 1.2, nz), rng.uniform(lim.energy_min_puh, lim.energy_max_puh)))
    tops = set()
    for setting, v, energy in cases:
        agent = ZoneAgent(model, MINIMISER_ONLY)  # the multipliers set here are the ones minimised with
        agent.begin_period(lim.period_data(p_base, q_base, energy))
        remote = np.zeros((2, nr))
        if setting is None:
            agent.y.data[:] = rng.uniform(0.0, 5.0, agent.y.data.shape) * rng.uniform(0, 1, agent.y.data.shape) ** 8
            remote = rng.uniform(-1, 1, (2, nr))
        else:
            for name, value in setting.items():
                setattr(agent.y, name, value)
        it = agent.compute_setpoint(remote)
        v = np.broadcast_to(v, (nz,)).astype(float)
        expected, top = _residual_by_hand(agent, it, v)
        tops.add(top)
        assert agent.update(v)[1] == pytest.approx(expected, rel=1e-14, abs=1e-15), (setting, top)
    assert tops >= {0, 1, 2, 3, 4, 5, 6, 7}, tops  # (the last, 0, ties with a free node at 0 at best)


def test_a_residual_at_the_divergence_threshold_is_not_beyond_it(cfg: SystemConfig, models: list[ZoneModel]) -> None:
    """The back-off is for a residual *beyond* ``divergence_residual_pu``; each period backs off at most once
    and ``backoffs`` counts the periods. The threshold is set to the residual a run without back-off reports."""
    model = models[1]
    nz, nr = len(model.nodes), len(model.remote_nodes)
    data = zone_period_data(model, period_problem(cfg, *static_injections(cfg), 0.5 * cfg.bess.energy_capacity_puh))
    v = np.full(nz, data.v_upper + 0.5)  # far outside the band: the residual is 0.5 (> every other term)

    def run(threshold: float, periods: int = 1) -> tuple[ZoneAgent, list[float]]:
        agent = ZoneAgent(model, StepRule(divergence_residual_pu=threshold))
        residuals = []
        for _ in range(periods):
            agent.begin_period(data)
            for _ in range(3):
                agent.compute_setpoint(np.zeros((2, nr)))
                residuals.append(agent.update(v)[1])
        return agent, residuals

    free_run, residuals = run(float("inf"))
    assert free_run.backoffs == 0
    at, _ = run(max(residuals))
    below, _ = run(np.nextafter(max(residuals), 0.0), periods=2)
    assert at.backoffs == 0 and np.array_equal(at.y.data, free_run.y.data)
    assert below.backoffs == 2  # once in each period, although the residual stays beyond it


def _leaf_steps(rule: StepRule, feeder: Feeder, leaf: int, c: float, period_h: float) -> np.ndarray:
    """The per-node steps of a one-node zone (the module docstring), in the buffer's layout."""
    path_r, path_x = feeder.path_resistance()[leaf], feeder.path_reactance()[leaf]
    theta = rule.voltage_scale / (path_r / c + path_x)
    nu, rho = rule.scale * c * feeder.r[leaf], rule.scale * feeder.x[leaf]  # R^-1_jj = 1/r, X^-1_jj = 1/x
    kappa = rule.scale * c * feeder.r[leaf] / period_h**2
    return np.array([theta, theta, nu, nu, rho, rho, kappa, kappa])


def _leaf_zone(feeder: Feeder) -> tuple[ZoneModel, int]:
    """The zone model of a leaf node of the feeder that is a zone alone (the rest of the feeder the other)."""
    adj = feeder.neighbours()
    leaf = next(j for j in range(feeder.m) if len(adj[j]) == 1 and feeder.parent_reduced[j] >= 0)
    owner = np.ones(feeder.m, dtype=np.int64)
    owner[leaf] = 0
    model = cut_zones(feeder, owner, [leaf + 2, int(feeder.parent_reduced[leaf]) + 2])[0]
    assert len(model.nodes) == 1 and model.bess_local == 0 and len(model.remote_nodes) == 1
    return model, leaf


def test_a_zone_of_one_node_has_no_free_multipliers(cfg: SystemConfig, feeder: Feeder) -> None:
    """A zone that is its BESS node alone (a leaf of the feeder): no virtual injections, no zone blocks; the first
    accelerated step (no momentum yet) is the per-node Jacobi step of the module docstring."""
    model, leaf = _leaf_zone(feeder)
    lim = ZoneLimits.from_config(model, cfg)
    data = lim.period_data([0.05], [0.01], 0.5 * (lim.energy_min_puh + lim.energy_max_puh))
    rule = MINIMISER_ONLY  # the update's step alone (the local step: the next test)
    agent = ZoneAgent(model, rule)
    agent.begin_period(data)
    it = agent.compute_setpoint(np.array([[0.002], [0.001]]))
    v = np.array([data.v_upper + 0.01])
    dv, residual = agent.update(v)
    assert dv == np.inf and residual == pytest.approx(_residual_by_hand(agent, it, v)[0], rel=1e-14, abs=1e-15)
    c = 1.0 + data.k_weight * data.period_h**2
    steps = _leaf_steps(rule, feeder, leaf, c, data.period_h)
    grad = _gradient_by_hand(agent, it, v)
    np.testing.assert_allclose(agent.y.data, np.maximum(steps * grad, 0.0), rtol=1e-12, atol=0.0)


def test_the_local_step_moves_the_own_bound_multipliers_and_then_minimises(cfg: SystemConfig,
                                                                           feeder: Feeder) -> None:
    """``compute_setpoint`` with the local step (the config's rule): first the same per-node step as the update's
    on the P, Q and energy multipliers, at the minimiser of the multipliers it holds and the neighbours' ``remote``,
    theta untouched; then the minimiser of the stepped multipliers with the same ``remote``. A one-node zone, from
    multipliers that put every P, Q and energy residual off zero (a P base far beyond the rating)."""
    model, leaf = _leaf_zone(feeder)
    lim = ZoneLimits.from_config(model, cfg)
    data = lim.period_data([0.9], [-0.4], lim.energy_min_puh + 0.2 * (lim.energy_max_puh - lim.energy_min_puh))
    remote = np.array([[0.002], [0.001]])
    plain, local = ZoneAgent(model, MINIMISER_ONLY), ZoneAgent(model, StepRule())
    assert StepRule().local_step  # the default, as in config/system.yaml
    for agent in (plain, local):
        agent.begin_period(data)
        agent.y.data[:] = [0.02, 0.01, 0.3, 0.1, 0.2, 0.05, 0.4, 0.6]
    before = plain.compute_setpoint(remote)  # the minimiser of the multipliers held
    after = local.compute_setpoint(remote)
    c = 1.0 + data.k_weight * data.period_h**2
    grad = _gradient_by_hand(plain, before, np.array([0.5 * (data.v_lower + data.v_upper)]))
    grad[:2] = 0.0  # no voltage step: the voltages are the plant's to measure
    expected = np.maximum(plain.y.data + _leaf_steps(StepRule(), feeder, leaf, c, data.period_h) * grad, 0.0)
    assert np.abs(expected - plain.y.data)[2:].min() > 1e-6  # every P, Q, energy multiplier moves
    np.testing.assert_allclose(local.y.data, expected, rtol=1e-12, atol=1e-15)
    assert local.y.data[0] == plain.y.data[0] and local.y.data[1] == plain.y.data[1]
    check = ZoneAgent(model, MINIMISER_ONLY)
    check.begin_period(data)
    check.y.data[:] = local.y.data
    again = check.compute_setpoint(remote)
    np.testing.assert_array_equal(after.p_pu, again.p_pu)
    np.testing.assert_array_equal(after.q_pu, again.q_pu)
    assert (after.p_setpoint_pu, after.q_setpoint_pu) == (again.p_setpoint_pu, again.q_setpoint_pu)
    # inside a dual box that the step leaves (kappa upper: 0.4 -> 1.33 against a box of 1): it stops at the box,
    # every other multiplier as without it
    boxed = ZoneAgent(model, StepRule())
    boxed.begin_period(data)
    boxed.y.data[:] = plain.y.data
    boxed.set_dual_box(1.0, 1.0, 1.0, 1.0)
    boxed.compute_setpoint(remote)
    assert expected[6] > 1.0 and boxed.y.kappa_upper == 1.0 and expected[[0, 1, 2, 3, 4, 5, 7]].max() < 1.0
    np.testing.assert_allclose(np.delete(boxed.y.data, 6), np.delete(expected, 6), rtol=1e-12, atol=1e-15)


def test_the_local_step_is_zero_at_the_fixed_point_and_off_in_paper_exact(cfg: SystemConfig, feeder: Feeder,
                                                                         models: list[ZoneModel]) -> None:
    """The static case run to its fixed point (every agent in lock step with the plant, 1000 iterations): one more
    round of local steps moves no multiplier by more than 1e-9, so the fixed point is the one without it.
    In the first round the local steps moved a multiplier by more than 1e-3 (the check can fail).
    ``paper_exact`` takes no local step at all."""
    problem = period_problem(cfg, *static_injections(cfg), cfg.static.soc_initial * cfg.bess.energy_capacity_puh)
    plant = Plant(cfg, feeder, "lindistflow", cfg.static.soc_initial)
    plant.set_operating_point(*static_injections(cfg))
    agents = _agents(cfg, models, StepRule(), soc=cfg.static.soc_initial)
    for agent in agents:
        agent.begin_period(zone_period_data(agent.model, problem))

    def round_of_local_steps() -> float:
        packets = neighbour_packets(agents)
        before = [a.y.stacked() for a in agents]
        its = [a.compute_setpoint(a.remote_from_packets(packets)) for a in agents]
        moved = max(float(np.abs(a.y.data - y0).max()) for a, y0 in zip(agents, before, strict=True))
        v = plant.measure(np.array([it.p_setpoint_pu for it in its]), np.array([it.q_setpoint_pu for it in its]))
        for a in agents:
            a.update(v.voltage_pu[a.model.nodes + 1])
        return moved

    first = round_of_local_steps()
    for _ in range(1000):
        last = round_of_local_steps()
    assert first > 1e-3 and last < 1e-9, (first, last)
    paper = _agents(cfg, models, StepRule(mode=PAPER_EXACT))
    for agent in paper:
        agent.begin_period(zone_period_data(agent.model, problem))
        agent.y.data[:] = np.linspace(0.0, 0.1, agent.y.data.size)
    packets = neighbour_packets(paper)
    for agent in paper:
        y0 = agent.y.stacked()
        agent.compute_setpoint(agent.remote_from_packets(packets))
        np.testing.assert_array_equal(agent.y.data, y0)


def test_the_extrapolated_step_stays_inside_the_dual_box(cfg: SystemConfig, feeder: Feeder) -> None:
    """A one-node zone, full, pushed up against a small energy box (kappa's residual positive every round): after every
    update, the multipliers that leave with the next packet are inside the box, the extrapolated momentum step
    clipped as the plain one is (and it does reach the box)."""
    model, _ = _leaf_zone(feeder)
    lim = ZoneLimits.from_config(model, cfg)
    data = lim.period_data([0.9], [-0.4], lim.energy_max_puh)  # full, and the minimiser charges
    agent = ZoneAgent(model, StepRule())
    agent.begin_period(data)
    agent.set_dual_box(1.0, 1.0, 1.0, 0.017)  # kappa upper heads for 0.020 (0.014 after one round)
    reached = False
    for _ in range(6):
        agent.compute_setpoint(np.array([[0.002], [0.001]]))
        agent.update(np.array([0.5 * (data.v_lower + data.v_upper)]))
        assert agent.y.data.max() <= 1.0 and agent.y.kappa_upper <= 0.017 and agent.y.kappa_lower <= 0.017
        reached |= agent.y.kappa_upper == 0.017
    assert reached
