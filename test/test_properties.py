"""Property-based tests over random feasible operating points (issue 11, item 2).

Operating points are drawn inside what the config describes: load between the day profile's
smallest and largest values, PV from the profile's smallest value up to its largest times the stressed
variant's ``pv_scale`` (so that the upper voltage limit binds in many examples; infeasible draws are
discarded), every BESS's SoC anywhere in its range, and commands anywhere (also
beyond the ratings, infinite or NaN) for the plant. Hypothesis runs derandomized by default, so
``make test`` is repeatable; ``HYPOTHESIS_PROFILE=explore`` draws fresh examples and
``HYPOTHESIS_EXAMPLES_SCALE=10`` ten times as many.
"""

from __future__ import annotations

import dataclasses
import os

import nodal_qp as nq
import numpy as np
from hypothesis import HealthCheck, Phase, assume, event, given, settings
from hypothesis import strategies as st

from bess_dist_ctrl.control.central_qp import CentralizedSolver
from bess_dist_ctrl.control.inprocess import ModeRunner
from bess_dist_ctrl.control.problem import period_problem
from grid_sim_node.battery import advance_energy
from grid_sim_node.config import load_system
from grid_sim_node.feeder import Feeder
from grid_sim_node.numbering import reduced_index
from grid_sim_node.plant import Plant
from grid_sim_node.powerflow import distflow, lindistflow
from grid_sim_node.scenario import injections

settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", deadline=None, print_blob=True, suppress_health_check=[HealthCheck.too_slow])
# mutation testing (make mutation, with HYPOTHESIS_EXAMPLES_SCALE below 1): no shrinking, so a killed mutant costs
# seconds
settings.register_profile("mutation", derandomize=True, deadline=None, database=None,
                          phases=[Phase.explicit, Phase.generate], suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
SCALE = float(os.environ.get("HYPOTHESIS_EXAMPLES_SCALE", "1"))


def _examples(n: int) -> int:
    return max(1, round(n * SCALE))


CFG = load_system()  # strategies are built at import time, from the config
FEEDER = Feeder(CFG.buses)
K = len(CFG.bess.nodes)
RATING_TOL = 1e-12
BALANCE_TOL_PU = 1e-9
TIGHTER_STOP = 1e-3  # as in test_active_sets: the stop thresholds this much tighter, ten times the iterations,
GAP_PER_RESIDUAL = 20.0  # and the setpoint gap within this many tightened primal residuals

# up to the stressed variant's PV (cases.stressed.pv_scale), where the upper voltage limit binds
pv_fractions = st.floats(float(CFG.pv_fraction.min()), float(CFG.pv_fraction.max() * CFG.stressed_pv_scale))
load_fractions = st.floats(float(CFG.load_fraction.min()), float(CFG.load_fraction.max()))
socs = st.lists(st.floats(float(CFG.bess.soc_min.min()), float(CFG.bess.soc_max.max())), min_size=K, max_size=K)
anything = st.floats(allow_nan=True, allow_infinity=True) | st.floats(-10.0, 10.0)
commands = st.lists(anything, min_size=K, max_size=K)
within = st.lists(st.floats(-1.0, 1.0), min_size=K, max_size=K)  # fractions of the ratings


def _energy(soc: list[float]) -> np.ndarray:
    return np.asarray(soc) * CFG.bess.energy_capacity_puh


def _solver() -> CentralizedSolver:
    return CentralizedSolver(FEEDER, reduced_index(CFG.bess.nodes), CFG.soc_weight_k, CFG.control.period_h)


@settings(max_examples=_examples(300))
@given(soc=socs, p_cmd=commands, q_cmd=commands, pv=pv_fractions, load=load_fractions)
def test_plant_never_exceeds_a_rating(soc, p_cmd, q_cmd, pv, load):
    """Whatever is commanded: |P| <= P_max, P^2 + Q^2 <= S^2, and the SoC after the period stays in range."""
    plant = Plant(CFG, FEEDER, "lindistflow", np.asarray(soc))
    plant.set_operating_point(*injections(CFG, pv, load))
    applied = plant.measure(np.asarray(p_cmd), np.asarray(q_cmd)).applied
    spec = CFG.bess
    assert np.all(np.isfinite(applied.p_pu)) and np.all(np.isfinite(applied.q_pu))
    assert np.all(np.abs(applied.p_pu) <= spec.p_max_pu + RATING_TOL)
    assert np.all(np.hypot(applied.p_pu, applied.q_pu) <= spec.s_max_pu + RATING_TOL)
    after = advance_energy(plant.energy_puh, applied.p_pu, CFG.control.period_h) / spec.energy_capacity_puh
    assert np.all(after >= spec.soc_min - RATING_TOL) and np.all(after <= spec.soc_max + RATING_TOL)
    fallback = plant.fallback(plant.measure(np.asarray(p_cmd), np.asarray(q_cmd)).voltage_pu)
    assert np.all(np.hypot(fallback.p_pu, fallback.q_pu) <= spec.s_max_pu + RATING_TOL)


@settings(max_examples=_examples(100))
@given(soc=socs, voltage=st.lists(st.floats(0.8, 1.2), min_size=K, max_size=K))
def test_fallback_follows_the_volt_var_curve_of_the_config(soc, voltage):
    """Flat at Q1 below V1, zero between V2 and V3, flat at Q4 above V4 (fractions of the S rating), P = 0."""
    curve = CFG.fallback_volt_var
    v = np.asarray(voltage)
    plant = Plant(CFG, FEEDER, "lindistflow", np.asarray(soc))
    full = np.full(CFG.buses.n_nodes, CFG.source_voltage_pu)
    full[reduced_index(CFG.bess.nodes) + 1] = v
    out = plant.fallback(full)
    assert np.all(out.p_pu == 0.0)
    s = CFG.bess.s_max_pu
    for mask, q in ((v <= curve.v_pu[0], curve.q_fraction[0] * s), (v >= curve.v_pu[3], curve.q_fraction[3] * s),
                    ((v >= curve.v_pu[1]) & (v <= curve.v_pu[2]), 0.0 * s)):
        np.testing.assert_allclose(out.q_pu[mask], np.broadcast_to(q, v.shape)[mask], rtol=0, atol=1e-15)
    inside = (v > curve.v_pu[0]) & (v < curve.v_pu[3])  # strictly between the flat parts: strictly inside them
    assert np.all(np.abs(out.q_pu[inside]) <= max(abs(curve.q_fraction[0]), abs(curve.q_fraction[3])) * s[inside])


@settings(max_examples=_examples(150))
@given(pv=pv_fractions, load=load_fractions, p_frac=within, q_frac=within)
def test_distflow_converges_and_its_power_balance_closes(pv, load, p_frac, q_frac):
    """At every node (eqs. 5-6) and for the whole feeder: substation supply + injections = losses."""
    p, q = injections(CFG, pv, load)
    idx = reduced_index(CFG.bess.nodes)
    p[idx] += np.asarray(p_frac) * CFG.bess.p_max_pu
    q[idx] += np.asarray(q_frac) * CFG.bess.s_max_pu * np.sqrt(1.0 - np.asarray(p_frac) ** 2)
    res = distflow(FEEDER, p, q, CFG.source_voltage_pu)
    v = res.voltage_pu
    parent = CFG.buses.parent[1:]
    current_sq = (res.p_branch_pu**2 + res.q_branch_pu**2) / v[parent] ** 2
    r, x = CFG.buses.r_pu[1:], CFG.buses.x_pu[1:]
    # per node: what arrives (sending-end flow minus the branch loss) plus the injection leaves to the children
    out_p, out_q = np.zeros(CFG.buses.n_nodes), np.zeros(CFG.buses.n_nodes)
    np.add.at(out_p, parent, res.p_branch_pu)
    np.add.at(out_q, parent, res.q_branch_pu)
    np.testing.assert_allclose(res.p_branch_pu - r * current_sq + p, out_p[1:], rtol=0, atol=BALANCE_TOL_PU)
    np.testing.assert_allclose(res.q_branch_pu - x * current_sq + q, out_q[1:], rtol=0, atol=BALANCE_TOL_PU)
    # whole feeder: the substation's supply (the root's outgoing flows) plus every injection is the loss
    assert abs(out_p[0] + p.sum() - r @ current_sq) < BALANCE_TOL_PU
    assert abs(out_q[0] + q.sum() - x @ current_sq) < BALANCE_TOL_PU
    assert abs(res.loss_physical_pu - r @ current_sq) < BALANCE_TOL_PU
    # LinDistFlow's losses on its own (lossless) flows, sending-end voltages from the bus table's parents
    lin = lindistflow(FEEDER, p, q, CFG.source_voltage_pu)
    lin_sq = lin.p_branch_pu**2 + lin.q_branch_pu**2
    assert abs(lin.loss_physical_pu - r @ (lin_sq / lin.voltage_pu[parent] ** 2)) < BALANCE_TOL_PU * 1e-3
    assert abs(lin.loss_eq13_pu - (r @ lin.p_branch_pu**2 + x @ lin.q_branch_pu**2)) < BALANCE_TOL_PU * 1e-3


@settings(max_examples=_examples(40))
@given(pv=pv_fractions, load=load_fractions, soc=socs)
def test_centralised_optimum_is_a_kkt_point_of_the_nodal_formulation(pv, load, soc):
    p, q = injections(CFG, pv, load)
    problem = period_problem(CFG, p, q, _energy(soc))
    sol = _solver().solve(problem)
    assume(not sol.elastic)  # feasible points only
    qp = nq.build(CFG, p, q, _energy(soc))
    report = nq.kkt(qp, nq.complete(qp, sol.p_pu, sol.q_pu))
    event(f"binding {sorted(report.binding_families)}")
    assert report.primal < 1e-9
    assert report.stationarity < 1e-6 * report.gradient_scale, report


@settings(max_examples=_examples(25))
@given(pv=pv_fractions, load=load_fractions, soc=socs)
def test_distributed_equals_centralised(pv, load, soc):
    p, q = injections(CFG, pv, load)
    central = _solver().solve(period_problem(CFG, p, q, _energy(soc)))
    assume(not central.elastic)
    c = CFG.control
    tight = dataclasses.replace(CFG, control=dataclasses.replace(
        c, stop_voltage_change_pu=c.stop_voltage_change_pu * TIGHTER_STOP,
        stop_primal_residual_pu=c.stop_primal_residual_pu * TIGHTER_STOP, max_iterations=10 * c.max_iterations))
    runner = ModeRunner(tight, FEEDER, "distributed", "lindistflow", np.asarray(soc), lambda t: (p, q), n_periods=1)
    dist = runner.run_period()
    event(f"upper limit held: {dist.measurement.voltage_pu.max() > CFG.v_upper_pu - 1e-6}")
    assert dist.converged
    gap = max(np.abs(dist.p_pu - central.p_pu).max(), np.abs(dist.q_pu - central.q_pu).max())
    assert gap < GAP_PER_RESIDUAL * tight.control.stop_primal_residual_pu, gap
