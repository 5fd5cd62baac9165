"""LinDistFlow against the dense matrix form, DistFlow against its own equations (5)-(7)."""

from __future__ import annotations

import numpy as np

from grid_sim_node.battery import advance_energy, limit_setpoints
from grid_sim_node.feeder import DENSE_BELOW, Feeder, synthetic_buses
from grid_sim_node.powerflow import distflow, lindistflow
from grid_sim_node.scenario import static_injections


def _dense_r_x(feeder: Feeder) -> tuple[np.ndarray, np.ndarray]:
    a_inv = np.linalg.inv(feeder.incidence.toarray())
    return a_inv @ np.diag(feeder.r) @ a_inv.T, a_inv @ np.diag(feeder.x) @ a_inv.T


def test_lindistflow_equals_v0_plus_r_p_plus_x_q(cfg, feeder):
    p, q = static_injections(cfg)
    r, x = _dense_r_x(feeder)
    res = lindistflow(feeder, p, q, 1.025)
    np.testing.assert_allclose(res.voltage_pu[1:], 1.025 + r @ p + x @ q, atol=1e-13)
    assert abs(res.loss_eq13_pu - (p @ r @ p + q @ x @ q)) < 1e-13  # eq. (21)
    np.testing.assert_allclose(feeder.laplacian(1 / feeder.r).toarray(), np.linalg.inv(r), rtol=1e-9, atol=1e-6)


def test_distflow_satisfies_branch_flow_equations(cfg, feeder):
    p, q = static_injections(cfg)
    res = distflow(feeder, p, q, 1.025)
    v = res.voltage_pu
    vs = v[feeder.parent_reduced + 1]
    ell = (res.p_branch_pu**2 + res.q_branch_pu**2) / vs**2
    children_p = np.zeros(feeder.m)
    children_q = np.zeros(feeder.m)
    has_parent = feeder.parent_reduced >= 0
    np.add.at(children_p, feeder.parent_reduced[has_parent], res.p_branch_pu[has_parent])
    np.add.at(children_q, feeder.parent_reduced[has_parent], res.q_branch_pu[has_parent])
    # eqs. (5), (6): P - r l + p_inj = sum of children flows
    np.testing.assert_allclose(res.p_branch_pu - feeder.r * ell + p, children_p, atol=1e-9)
    np.testing.assert_allclose(res.q_branch_pu - feeder.x * ell + q, children_q, atol=1e-9)
    # eq. (7)
    lhs = vs**2 - v[1:] ** 2
    rhs = 2 * (feeder.r * res.p_branch_pu + feeder.x * res.q_branch_pu) - (feeder.r**2 + feeder.x**2) * ell
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)
    assert abs(res.loss_physical_pu - feeder.r @ ell) < 1e-12
    lin = lindistflow(feeder, p, q, 1.025)
    assert np.max(np.abs(lin.voltage_pu - v)) < 5e-3  # the linearisation error on this feeder


def test_operators_are_linear_time_on_large_synthetic_feeders():
    f = Feeder(synthetic_buses(5000, seed=1))
    p = np.random.default_rng(0).normal(size=f.m) * 1e-3
    v = lindistflow(f, p, 0.5 * p, 1.0).voltage_pu
    assert v.shape == (5000,) and np.all(np.isfinite(v))
    cols = f.r_columns(np.array([10, 4000]))
    np.testing.assert_allclose(cols[:, 1], f.apply_r(np.eye(1, f.m, 4000).ravel()), atol=1e-15)


def test_bess_sign_convention_and_inverter_limits(cfg):
    spec = cfg.bess
    k = len(spec.nodes)
    energy = 0.5 * spec.energy_capacity_puh
    # injection (discharge) lowers the energy: eq. (15) with injection-positive P
    assert np.all(advance_energy(energy, np.full(k, 0.1), 1 / 60) < energy)
    lim = limit_setpoints(spec, energy, np.full(k, 5.0), np.full(k, 5.0), 1 / 60)
    assert np.all(lim.clipped)
    np.testing.assert_allclose(lim.p_pu, spec.p_max_pu)
    assert np.all(lim.p_pu**2 + lim.q_pu**2 <= spec.s_max_pu**2 + 1e-12)
    # a nearly empty battery may not discharge below its SoC floor
    low = spec.soc_min * spec.energy_capacity_puh + 1e-4
    lim = limit_setpoints(spec, low, np.full(k, 0.2), np.zeros(k), 1 / 60)
    assert np.all(advance_energy(low, lim.p_pu, 1 / 60) >= spec.soc_min * spec.energy_capacity_puh - 1e-12)
    nan = limit_setpoints(spec, energy, np.full(k, np.nan), np.zeros(k), 1 / 60)
    assert np.all(nan.clipped) and np.all(nan.p_pu == 0.0)


def test_dense_path_matrix_of_a_small_feeder_gives_the_sparse_solves(cfg, feeder):
    """Below DENSE_BELOW nodes the feeder applies its path matrix dense; the power flows then equal those of
    the sparse triangular solves (the same feeder with the dense operators removed) to rounding, and a large
    feeder keeps no dense matrix."""
    assert feeder.m + 1 < DENSE_BELOW and feeder._path is not None
    np.testing.assert_array_equal(feeder._path, np.linalg.inv(feeder.incidence.toarray()))  # exact 0/1 entries
    sparse = Feeder(cfg.buses)
    sparse._path = sparse._flows = None
    p, q = static_injections(cfg)
    for solve in (lindistflow, distflow):
        dense_res, sparse_res = solve(feeder, p, q, 1.025), solve(sparse, p, q, 1.025)
        np.testing.assert_allclose(dense_res.voltage_pu, sparse_res.voltage_pu, rtol=0, atol=1e-13)
        np.testing.assert_allclose(dense_res.p_branch_pu, sparse_res.p_branch_pu, rtol=0, atol=1e-13)
        assert dense_res.sweeps == sparse_res.sweeps
    big = Feeder(synthetic_buses(DENSE_BELOW))
    assert big._path is None and big._flows is None


def test_tree_walk_sums_equal_the_triangular_solves(feeder):
    """``Feeder.tree_walk``: subtree sums (differences of preorder prefix sums) are minus the branch flows, and
    Euler-tour prefix sums are the root-path sums, on IEEE 37 and on a 3,000-bus feeder; every node is entered
    once, left after its subtree, and the preorder ranges nest."""
    rng = np.random.default_rng(5)
    for f in (feeder, Feeder(synthetic_buses(3000, seed=2))):
        walk, m = f.tree_walk(), f.m
        assert sorted(walk.first) == list(range(m)) and sorted(np.r_[walk.enter, walk.leave]) == list(range(2 * m))
        assert np.array_equal(walk.leave - walk.enter, 2 * walk.size - 1)
        injection = rng.normal(size=m)
        prefix = np.r_[0.0, np.cumsum(injection[np.argsort(walk.first)])]
        subtree = prefix[walk.first + walk.size] - prefix[walk.first]
        np.testing.assert_allclose(-subtree, f.branch_flows(injection), rtol=0, atol=1e-12)
        per_branch = rng.normal(size=m)
        tour = np.zeros(2 * m)
        tour[walk.enter], tour[walk.leave] = per_branch, -per_branch
        np.testing.assert_allclose(np.cumsum(tour)[walk.enter], f.path_sum(per_branch), rtol=0, atol=1e-11)
