"""Tests that kill the surviving mutants of the model modules (issue 11 item 3, docs/mutation.md).

``grid_sim_node.battery``: a battery outside its SoC range, the ``clipped`` flag, missing (``None``)
commands and measurements and single-precision energies. ``grid_sim_node.powerflow``: the sweep counter,
the stopping rule's strict ``<``, the default sweep limit and divergence. Every expected value is
derived from the config's ratings or from the equations in the test, not from a run of the code.
"""

from __future__ import annotations

import warnings

import nodal_qp as nq
import numpy as np
import pytest

from bess_msgs_py.errors import ConfigError, PowerFlowError
from grid_sim_node.battery import fallback_setpoints, limit_setpoints, power_bounds
from grid_sim_node.config import BusTable, SystemConfig
from grid_sim_node.feeder import Feeder, synthetic_buses, synthetic_system
from grid_sim_node.plant import Plant
from grid_sim_node.powerflow import distflow, lindistflow
from grid_sim_node.scenario import static_injections


def _energy_limits(cfg: SystemConfig) -> tuple[np.ndarray, np.ndarray]:
    spec = cfg.bess
    return spec.soc_min * spec.energy_capacity_puh, spec.soc_max * spec.energy_capacity_puh


# --- battery: SoC bounds ------------------------------------------------------------------------------------------

def test_a_battery_far_above_its_ceiling_is_sent_back_at_full_discharge(cfg: SystemConfig) -> None:
    """Two periods' worth of full-rating energy above E_max: no P in the rating brings it back within one
    period, so both bounds are +P_max (discharge at full rating)."""
    spec, dt = cfg.bess, cfg.control.period_h
    e_min, e_max = _energy_limits(cfg)
    energy = e_max + 2.0 * spec.p_max_pu * dt
    lower, upper = power_bounds(spec.p_max_pu, energy, e_min, e_max, dt)
    np.testing.assert_allclose(lower, spec.p_max_pu, rtol=0, atol=1e-15)
    np.testing.assert_allclose(upper, spec.p_max_pu, rtol=0, atol=1e-15)


def test_a_battery_far_below_its_floor_is_sent_back_at_full_charge(cfg: SystemConfig) -> None:
    """Mirror image: two periods' worth below E_min gives both bounds -P_max (charge at full rating)."""
    spec, dt = cfg.bess, cfg.control.period_h
    e_min, e_max = _energy_limits(cfg)
    energy = e_min - 2.0 * spec.p_max_pu * dt
    lower, upper = power_bounds(spec.p_max_pu, energy, e_min, e_max, dt)
    np.testing.assert_allclose(lower, -spec.p_max_pu, rtol=0, atol=1e-15)
    np.testing.assert_allclose(upper, -spec.p_max_pu, rtol=0, atol=1e-15)


def test_a_battery_just_outside_its_range_must_return_by_at_least_the_excess(cfg: SystemConfig) -> None:
    """Half a period's worth of full rating outside the range: reachable, so the bound is the excess / dT
    (eq. 32) on one side and the rating on the other."""
    spec, dt = cfg.bess, cfg.control.period_h
    e_min, e_max = _energy_limits(cfg)
    excess = 0.5 * spec.p_max_pu * dt
    lower, upper = power_bounds(spec.p_max_pu, e_max + excess, e_min, e_max, dt)
    np.testing.assert_allclose(lower, excess / dt, rtol=1e-12)
    np.testing.assert_allclose(upper, spec.p_max_pu, rtol=1e-12)
    lower, upper = power_bounds(spec.p_max_pu, e_min - excess, e_min, e_max, dt)
    np.testing.assert_allclose(lower, -spec.p_max_pu, rtol=1e-12)
    np.testing.assert_allclose(upper, -excess / dt, rtol=1e-12)


def test_single_precision_energies_give_double_precision_bounds(cfg: SystemConfig) -> None:
    """An energy reading in float32 (as a bag or message field might carry it) is widened before the SoC bound
    ``(E - E_limit) / dT`` is formed, so the bound is the double-precision one of that same reading."""
    spec, dt = cfg.bess, cfg.control.period_h
    e_min, e_max = _energy_limits(cfg)
    # the SoC bounds bind: within a tenth of a period's full-rating energy of each limit
    reading = np.where(np.arange(len(spec.nodes)) % 2 == 0, e_max[0] - 0.1 * spec.p_max_pu[0] * dt,
                       e_min[0] + 0.1 * spec.p_max_pu[0] * dt).astype(np.float32)
    energy = reading.astype(np.float64)
    lower, upper = power_bounds(spec.p_max_pu, reading, float(e_min[0]), float(e_max[0]), dt)
    np.testing.assert_allclose(lower, np.maximum(-spec.p_max_pu, (energy - e_max[0]) / dt), rtol=1e-13, atol=0)
    np.testing.assert_allclose(upper, np.minimum(spec.p_max_pu, (energy - e_min[0]) / dt), rtol=1e-13, atol=0)


# --- battery: inverter limits and the clipped flag ----------------------------------------------------------------

def _mid_energy(cfg: SystemConfig) -> np.ndarray:
    e_min, e_max = _energy_limits(cfg)
    return 0.5 * (e_min + e_max)


def test_a_command_inside_the_limits_passes_unchanged_and_is_not_clipped(cfg: SystemConfig) -> None:
    """Non-zero P and Q well inside the S circle and the SoC range (also with ``tol=0``: nothing changed)."""
    spec = cfg.bess
    p = 0.5 * spec.p_max_pu * np.where(np.arange(len(spec.nodes)) % 2 == 0, 1.0, -1.0)
    q = -0.5 * np.sqrt(spec.s_max_pu**2 - p**2)
    for tol in (1e-12, 0.0):
        out = limit_setpoints(spec, _mid_energy(cfg), p, q, cfg.control.period_h, tol=tol)
        np.testing.assert_array_equal(out.p_pu, p)
        np.testing.assert_array_equal(out.q_pu, q)
        assert not out.clipped.any()


def test_only_the_units_whose_p_or_q_was_cut_are_flagged(cfg: SystemConfig) -> None:
    """Unit 0: P at 1.5 P_max (cut to P_max, Q = 0 fine); unit 1: Q at 1.5 S_max with P = 0 (cut to S_max);
    the rest inside. Default tolerance."""
    spec = cfg.bess
    k = len(spec.nodes)
    p = np.zeros(k)
    q = np.zeros(k)
    p[0] = 1.5 * spec.p_max_pu[0]
    q[1] = 1.5 * spec.s_max_pu[1]
    p[2:] = 0.1 * spec.p_max_pu[2:]
    out = limit_setpoints(spec, _mid_energy(cfg), p, q, cfg.control.period_h)
    assert out.p_pu[0] == pytest.approx(spec.p_max_pu[0], abs=1e-15)
    assert out.q_pu[1] == pytest.approx(spec.s_max_pu[1], abs=1e-15)
    np.testing.assert_array_equal(out.clipped, np.arange(k) < 2)


def test_a_non_finite_q_alone_is_replaced_by_zero(cfg: SystemConfig) -> None:
    """A NaN or infinite Q: the unit holds Q = 0 (its finite P is then also replaced by 0, as documented) and is
    flagged; the other units keep their commands."""
    spec = cfg.bess
    k = len(spec.nodes)
    p = np.full(k, 0.25) * spec.p_max_pu
    q = np.full(k, 0.25) * spec.q_max_pu
    q[0] = np.nan
    q[1] = -np.inf
    out = limit_setpoints(spec, _mid_energy(cfg), p, q, cfg.control.period_h)
    np.testing.assert_array_equal(out.q_pu[:2], 0.0)
    np.testing.assert_array_equal(out.p_pu[:2], 0.0)
    np.testing.assert_array_equal(out.p_pu[2:], p[2:])
    np.testing.assert_array_equal(out.q_pu[2:], q[2:])
    np.testing.assert_array_equal(out.clipped, np.arange(k) < 2)


def test_a_missing_command_counts_as_non_finite(cfg: SystemConfig) -> None:
    """Commands as plain lists with ``None`` (a value that never arrived) are read as NaN: that unit gets the
    safe setpoint 0 and the flag, in P and in Q."""
    spec = cfg.bess
    k = len(spec.nodes)
    p: list[float | None] = [0.1] * k
    q: list[float | None] = [0.05] * k
    p[0] = None
    q[1] = None
    out = limit_setpoints(spec, _mid_energy(cfg), p, q, cfg.control.period_h)  # type: ignore[arg-type]
    np.testing.assert_array_equal(out.p_pu[:2], 0.0)
    np.testing.assert_array_equal(out.q_pu[:2], 0.0)
    np.testing.assert_array_equal(out.p_pu[2:], 0.1)
    np.testing.assert_array_equal(out.clipped, np.arange(k) < 2)


def test_the_fallback_holds_q_at_zero_where_the_voltage_reading_is_missing(cfg: SystemConfig) -> None:
    """Volt-var from a list of node voltages, one of them ``None``: that inverter holds 0, the others follow the
    config's curve (interpolated here by hand between its points V3 and V4)."""
    spec, curve = cfg.bess, cfg.fallback_volt_var
    k = len(spec.nodes)
    v3, v4 = curve.v_pu[2], curve.v_pu[3]
    q3, q4 = curve.q_fraction[2], curve.q_fraction[3]
    v = 0.5 * (v3 + v4)
    voltages: list[float | None] = [v] * k
    voltages[0] = None
    out = fallback_setpoints(spec, _mid_energy(cfg), voltages, curve, cfg.control.period_h)  # type: ignore[arg-type]
    assert out.q_pu[0] == 0.0 and out.clipped[0]
    np.testing.assert_allclose(out.q_pu[1:], 0.5 * (q3 + q4) * spec.s_max_pu[1:], rtol=1e-12)
    np.testing.assert_array_equal(out.p_pu, 0.0)
    assert not out.clipped[1:].any()


# --- power flow -------------------------------------------------------------------------------------------------

def test_lindistflow_is_one_direct_solve(cfg: SystemConfig, feeder: Feeder) -> None:
    """LinDistFlow is not iterative: it reports one sweep."""
    p, q = static_injections(cfg)
    assert lindistflow(feeder, p, q, cfg.source_voltage_pu).sweeps == 1


def test_distflow_counts_its_sweeps_from_one(cfg: SystemConfig, feeder: Feeder) -> None:
    """With a tolerance no first sweep can miss, one sweep is done and reported; ``max_sweeps`` is the number of
    sweeps allowed: the reported count suffices, one fewer does not, and zero sweeps never converge."""
    p, q = static_injections(cfg)
    v0 = cfg.source_voltage_pu
    assert distflow(feeder, p, q, v0, tol_pu=np.inf).sweeps == 1
    full = distflow(feeder, p, q, v0)
    assert full.sweeps > 1
    again = distflow(feeder, p, q, v0, max_sweeps=full.sweeps)
    assert again.sweeps == full.sweeps
    np.testing.assert_array_equal(again.voltage_pu, full.voltage_pu)
    with pytest.raises(PowerFlowError, match=f"in {full.sweeps - 1} sweeps"):
        distflow(feeder, p, q, v0, max_sweeps=full.sweeps - 1)
    with pytest.raises(PowerFlowError, match="in 0 sweeps"):
        distflow(feeder, p, q, v0, max_sweeps=0)


def test_distflow_reports_the_eq13_loss_of_its_own_flows(cfg: SystemConfig, feeder: Feeder) -> None:
    """Eq. (13), ``sum r P^2 + x Q^2``, recomputed from the returned branch flows."""
    p, q = static_injections(cfg)
    res = distflow(feeder, p, q, cfg.source_voltage_pu)
    expected = feeder.r @ res.p_branch_pu**2 + feeder.x @ res.q_branch_pu**2
    assert res.loss_eq13_pu == pytest.approx(expected, rel=1e-12)


def test_distflow_stops_only_strictly_below_its_tolerance(feeder: Feeder) -> None:
    """No load, source at exactly 1 p.u.: the first sweep changes nothing (change exactly 0), yet with
    ``tol_pu=0`` the rule ``change < tol`` is never met, so the default 100 sweeps run out."""
    zero = np.zeros(feeder.m)
    flat = distflow(feeder, zero, zero, 1.0)
    assert flat.sweeps == 1
    np.testing.assert_array_equal(flat.voltage_pu, 1.0)
    with pytest.raises(PowerFlowError, match=r"did not reach 0 p\.u\. in 100 sweeps"):
        distflow(feeder, zero, zero, 1.0, tol_pu=0.0)


def _one_line(r_pu: float) -> Feeder:
    """A root and one node behind a purely resistive line."""
    return Feeder(BusTable(ieee_bus=("root", "load"), parent=np.array([-1, 0]), r_pu=np.array([0.0, r_pu]),
                           x_pu=np.zeros(2), p_load_peak_pu=np.zeros(2), q_load_peak_pu=np.zeros(2)))


def test_distflow_reports_divergence_when_a_squared_voltage_reaches_zero() -> None:
    """One resistive line ``r`` from a 1 p.u. source can carry at most ``V0^2 / (4 r)`` into a load. A load of
    ``1 / r`` (four times that) has no solution; the first sweep gives exactly
    ``V^2 = V0^2 - 2 r P + r^2 P^2 = (1 - 1)^2 = 0``, which must be reported as divergence, not as slow
    convergence, and without computing the square root of a negative number."""
    r = 1.0
    line = _one_line(r)
    load = np.array([-1.0 / r])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a square root of a negative number (a RuntimeWarning) fails the test
        with pytest.raises(PowerFlowError, match=r"^DistFlow sweep diverged"):
            distflow(line, load, np.zeros(1), 1.0)


# --- feeder -----------------------------------------------------------------------------------------------------

def _parent_reduced(buses: BusTable) -> np.ndarray:
    """Parent of each non-root node in reduced numbering (-1: the root), straight from the bus table."""
    return np.asarray(buses.parent[1:]) - 1


def test_neighbours_are_the_branches_of_the_bus_table(cfg: SystemConfig, feeder: Feeder) -> None:
    """Every branch between two non-root nodes, in both directions, and nothing else: also the links to the
    root's children (reduced index 0 on IEEE 37), which a zone must see as neighbours."""
    parent = _parent_reduced(cfg.buses)
    expected: list[set[int]] = [set() for _ in parent]
    for k, p in enumerate(parent):
        if p != -1:
            expected[k].add(int(p))
            expected[int(p)].add(k)
    adjacency = feeder.neighbours()
    assert [set(a) for a in adjacency] == expected
    assert all(len(a) == len(set(a)) for a in adjacency)
    assert expected[0]  # the root's child does have neighbours (so the check above covers index 0)


def test_synthetic_buses_follow_their_documented_construction() -> None:
    """Seeded and reproducible (seed 0 by default); the root first with no parent and no impedance or load; every
    other parent among the eight nodes before it; impedances and loads in the IEEE 37-like ranges scaled by
    37 / n; Q load half the P load."""
    n = 600
    buses = synthetic_buses(n, seed=5)
    again = synthetic_buses(n, seed=5)
    for name in ("parent", "r_pu", "x_pu", "p_load_peak_pu", "q_load_peak_pu"):
        np.testing.assert_array_equal(getattr(buses, name), getattr(again, name))
    np.testing.assert_array_equal(synthetic_buses(50).r_pu, synthetic_buses(50, seed=0).r_pu)
    assert not np.array_equal(synthetic_buses(50, seed=1).r_pu, synthetic_buses(50, seed=0).r_pu)
    assert buses.ieee_bus == tuple(f"s{k}" for k in range(n))
    k = np.arange(1, n)
    assert buses.parent[0] == -1
    assert np.all((buses.parent[1:] >= np.maximum(0, k - 8)) & (buses.parent[1:] < k))
    assert set(np.unique(k - buses.parent[1:])) == set(range(1, 9))  # all eight offsets occur at this size
    scale = 37.0 / n
    for values, low, high in ((buses.r_pu, 1e-3, 1e-2), (buses.x_pu, 5e-4, 5e-3), (buses.p_load_peak_pu, 0.0, 0.15)):
        assert values[0] == 0.0
        assert np.all((values[1:] >= low * scale) & (values[1:] < high * scale))
        assert values[1:].max() > low * scale + 0.9 * (high - low) * scale  # the whole range is drawn
    np.testing.assert_array_equal(buses.q_load_peak_pu, 0.5 * buses.p_load_peak_pu)


def test_synthetic_system_cuts_connected_zones_with_a_bess_at_each_first_node(cfg: SystemConfig) -> None:
    """Zones grown in topological order: a node joins its parent's zone while that holds fewer than
    ``zone_size`` nodes (counted up to this node), else it starts a zone; every zone connected, the zones cover
    the non-root nodes once, the BESS sits at each zone's first node; no PV, source at 1 p.u.; the BESS
    ratings are usable (Q headroom left under S, SoC range inside 0..1)."""
    n, zone_size = 90, 6
    syn, feeder = synthetic_system(cfg, n, zone_size)
    assert feeder.n_nodes == n and syn.buses.n_nodes == n
    np.testing.assert_array_equal(syn.buses.r_pu, synthetic_buses(n, seed=n).r_pu)
    assert syn.pv_nodes == () and syn.source_voltage_pu == 1.0
    parent = _parent_reduced(syn.buses)
    zone_of: dict[int, int] = {}
    members: dict[int, list[int]] = {}
    for bess, nodes in syn.zones.items():
        assert list(nodes) == sorted(nodes) and bess == nodes[0]
        assert 1 <= len(nodes) <= zone_size
        for node in nodes:
            assert node not in zone_of
            zone_of[node] = bess
        members[bess] = list(nodes)
    assert sorted(zone_of) == list(range(2, n + 1))
    assert tuple(syn.bess.nodes) == tuple(syn.zones)
    for node, bess in zone_of.items():
        p = int(parent[node - 2])
        if node == bess:  # a zone's first node: its parent is the root, or the parent's zone was full
            assert p == -1 or sum(1 for v in members[zone_of[p + 2]] if v < node) >= zone_size
        else:
            assert p != -1 and zone_of[p + 2] == bess
    spec = syn.bess
    z = len(syn.zones)
    for name in ("p_max_pu", "s_max_pu", "energy_capacity_puh", "soc_min", "soc_max"):
        assert getattr(spec, name).shape == (z,)
    assert np.all(spec.p_max_pu > 0) and np.all(spec.q_max_pu > 0) and np.all(spec.energy_capacity_puh > 0)
    assert np.all((spec.soc_min > 0) & (spec.soc_min < spec.soc_max) & (spec.soc_max <= 1.0))


def test_the_feeder_operators_against_walking_the_parents(cfg: SystemConfig, feeder: Feeder) -> None:
    """``path_sum`` sums a per-branch quantity from the root down, ``branch_flows`` sums ``extra - injection`` over
    each branch's subtree, and ``r_columns``/``x_columns`` are the shared-path resistance/reactance; all
    recomputed by walking the bus table's parents, on IEEE 37 (dense operators) and a 300-node feeder (sparse)."""
    for buses in (cfg.buses, synthetic_buses(300, seed=2)):
        f = Feeder(buses)
        parent = _parent_reduced(buses)
        rng = np.random.default_rng(7)
        v, inj, extra = rng.normal(size=(3, f.m))

        def path(k: int, parent: np.ndarray = parent) -> list[int]:
            out = []
            while k != -1:
                out.append(k)
                k = int(parent[k])
            return out

        paths = [set(path(k)) for k in range(f.m)]
        np.testing.assert_allclose(f.path_sum(v), [sum(v[j] for j in pk) for pk in paths], atol=1e-12)
        subtree_sum = [sum(extra[c] - inj[c] for c in range(f.m) if k in paths[c]) for k in range(f.m)]
        np.testing.assert_allclose(f.branch_flows(inj, extra), subtree_sum, atol=1e-12)
        cols = np.array([0, f.m // 2, f.m - 1])
        r_shared = [[sum(f.r[j] for j in paths[a] & paths[b]) for b in cols] for a in range(f.m)]
        x_shared = [[sum(f.x[j] for j in paths[a] & paths[b]) for b in cols] for a in range(f.m)]
        np.testing.assert_allclose(f.r_columns(cols), r_shared, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(f.x_columns(cols), x_shared, rtol=1e-12, atol=1e-15)


# --- plant ------------------------------------------------------------------------------------------------------

def test_a_new_plant_is_lindistflow_at_half_soc_without_load(cfg: SystemConfig, feeder: Feeder) -> None:
    """Defaults: LinDistFlow, SoC 0.5, no base injections (so zero setpoints leave the feeder flat at the source
    voltage, and the flow equals LinDistFlow of the BESS injections alone)."""
    plant = Plant(cfg, feeder)
    assert plant.model == "lindistflow"
    np.testing.assert_allclose(plant.soc, 0.5)
    k = len(cfg.bess.nodes)
    flat = plant.measure(np.zeros(k), np.zeros(k))
    np.testing.assert_array_equal(flat.voltage_pu, cfg.source_voltage_pu)
    p = np.full(k, 0.1)
    p_inj = np.zeros(feeder.m)
    p_inj[np.asarray(cfg.bess.nodes) - 2] = p
    expected = lindistflow(feeder, p_inj, np.zeros(feeder.m), cfg.source_voltage_pu)
    np.testing.assert_allclose(plant.measure(p, np.zeros(k)).voltage_pu, expected.voltage_pu, atol=1e-15)
    assert Plant(cfg, feeder, model="distflow").model == "distflow"


def test_an_unknown_plant_model_is_a_config_error_naming_the_parameter(cfg: SystemConfig, feeder: Feeder) -> None:
    """The error says where (the plant's ``plant_model`` parameter), what it got and what it expects."""
    with pytest.raises(ConfigError) as info:
        Plant(cfg, feeder, model="newton")
    err = info.value
    assert (err.file, err.field) == ("plant", "plant_model")
    assert "'newton'" in str(err)
    assert all(name in str(err) for name in ("lindistflow", "distflow"))


def test_integer_base_injections_are_accepted(cfg: SystemConfig, feeder: Feeder) -> None:
    """Base injections as integers (a no-load operating point written as ``[0] * m``): the BESS setpoints are
    added to them as floats, as with float zeros."""
    plant = Plant(cfg, feeder)
    plant.set_operating_point([0] * feeder.m, np.zeros(feeder.m, dtype=np.int64))
    k = len(cfg.bess.nodes)
    measured = plant.measure(np.full(k, 0.1), np.full(k, -0.05))
    reference = Plant(cfg, feeder)
    np.testing.assert_array_equal(measured.voltage_pu, reference.measure(np.full(k, 0.1), np.full(k, -0.05)).voltage_pu)
    assert plant.p_base.dtype == np.float64 and plant.q_base.dtype == np.float64


def test_the_safe_setpoint_is_a_hold_except_for_a_battery_outside_its_range(cfg: SystemConfig,
                                                                           feeder: Feeder) -> None:
    """P = Q = 0 through the limits: a hold for batteries in range; one two periods' worth above its ceiling is
    sent back at full discharge (power_bounds) and flagged."""
    spec, dt = cfg.bess, cfg.control.period_h
    plant = Plant(cfg, feeder)
    hold = plant.safe()
    np.testing.assert_array_equal(hold.p_pu, 0.0)
    np.testing.assert_array_equal(hold.q_pu, 0.0)
    assert not hold.clipped.any()
    plant.energy_puh = plant.energy_puh.copy()
    plant.energy_puh[0] = spec.soc_max[0] * spec.energy_capacity_puh[0] + 2.0 * spec.p_max_pu[0] * dt
    back = plant.safe()
    assert back.p_pu[0] == spec.p_max_pu[0] and back.clipped[0]
    np.testing.assert_array_equal(back.p_pu[1:], 0.0)
    assert not back.clipped[1:].any()


def test_within_ratings_is_inclusive_with_a_nanounit_tolerance(cfg: SystemConfig, feeder: Feeder) -> None:
    """|P| <= P_max + 1e-9 and |Q| <= S_max + 1e-9, both needed; at the tolerance's edge still within."""
    plant = Plant(cfg, feeder)
    spec = cfg.bess
    p_max, s_max = float(spec.p_max_pu[1]), float(spec.s_max_pu[1])
    assert plant.within_ratings(-(p_max + 1e-9), s_max + 1e-9, 1)
    assert plant.within_ratings(p_max, -s_max, 1)
    assert not plant.within_ratings(p_max + 1e-6, 0.0, 1)
    assert not plant.within_ratings(0.0, -(s_max + 1e-6), 1)
    assert not plant.within_ratings(1.5 * p_max, 0.5 * s_max, 1)


def test_the_objective_is_the_eq13_loss_plus_the_regulation_cost(cfg: SystemConfig, feeder: Feeder) -> None:
    """Eq. (13) of the measured flow plus ``K w^T R_bb w``, ``w = E_ref - E + dT P`` (eq. 23), R_bb from the
    shared root paths of the BESS nodes."""
    plant = Plant(cfg, feeder, soc_initial=0.3)
    plant.set_operating_point(*static_injections(cfg))
    k = len(cfg.bess.nodes)
    measured = plant.measure(np.full(k, -0.1), np.zeros(k))
    spec, dt = cfg.bess, cfg.control.period_h
    w = spec.soc_reference * spec.energy_capacity_puh - 0.3 * spec.energy_capacity_puh + dt * measured.applied.p_pu
    regulation = cfg.soc_weight_k * w @ nq.shared_path_resistance(cfg, spec.nodes) @ w
    assert regulation > 0
    assert plant.objective_pu(measured) == pytest.approx(measured.flow.loss_eq13_pu + regulation, rel=1e-12)
