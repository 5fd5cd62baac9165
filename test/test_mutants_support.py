"""Tests written for the mutants that survived three campaigns (docs/mutation.md).

The support modules (numbering, zones, the voltage band, the operating points, the lists of choices, the fault
injectors, the shared round rules), the batched kernel (against the per-agent ZoneAgent, its reference) and the
in-process runner. Every expected value is derived here from the module docstrings, the docs, the README or the
configuration files (``config/system.yaml``, ``config/feeder_ieee37.csv``), not copied from a run.
"""

from __future__ import annotations

import csv
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from kernelfixtures import agents_and_kernel, begin_period

from bess_dist_ctrl.control import batched
from bess_dist_ctrl.control.batched import BatchedRunner, BatchedZones
from bess_dist_ctrl.control.dual_ascent import ZoneAgent, ZoneLimits
from bess_dist_ctrl.control.injections import forged_packets, stranger_packets
from bess_dist_ctrl.control.inprocess import (
    KERNELS,
    ModeRunner,
    mode_runner,
    neighbour_packets,
    run_day,
    run_static,
    step_rule,
)
from bess_dist_ctrl.control.rounds import PLAUSIBLE_VOLTAGE_PU, DualBounds
from bess_msgs_py import topics
from bess_msgs_py.auth import Authenticator
from bess_msgs_py.errors import ConfigError, MessageRejected, ProtocolError
from bess_msgs_py.messages import Multipliers, Setpoint
from bess_msgs_py.protocol import HOLD_ITERATION, StopRule, check_fresh, stamp_s
from grid_sim_node import choices
from grid_sim_node.config import CONFIG_DIR, SystemConfig, retuned
from grid_sim_node.feeder import Feeder
from grid_sim_node.limits import VOLTAGE_TOL_PU, count_outside, outside_band, over_voltage, under_voltage
from grid_sim_node.numbering import full_index, node_number, node_numbers, reduced_index, reduced_to_full
from grid_sim_node.plant import Plant
from grid_sim_node.rounds import Rejected
from grid_sim_node.scenario import case_injections, injections, period_injections, static_injections
from grid_sim_node.zones import build_zone_models, cut_zones, feeder_links, zone_node_numbers, zone_of_node

# --- the configuration files, read here without grid_sim_node.config ------------------------------------------

YAML = yaml.safe_load((CONFIG_DIR / "system.yaml").read_text())


def _bus_rows() -> list[dict[str, str]]:
    with open(CONFIG_DIR / "feeder_ieee37.csv", newline="") as f:
        return list(csv.DictReader(f))


ROWS = _bus_rows()
N_NODES = len(ROWS)  # 37
PARENT = {int(r["node"]): int(r["parent_node"]) for r in ROWS}
R_BRANCH = {int(r["node"]): float(r["r_pu"]) for r in ROWS}  # the branch from a node to its parent
X_BRANCH = {int(r["node"]): float(r["x_pu"]) for r in ROWS}
BESS_NODES = list(YAML["bess"]["nodes"])
ZONES = {int(b): list(v) for b, v in YAML["zones"].items()}  # BESS node -> its nodes (the root in one of them)


def _adjacent(node: int) -> set[int]:
    """Non-root nodes joined to ``node`` by a branch of the bus table."""
    out = {c for c, p in PARENT.items() if p == node}
    if PARENT[node] > 1:
        out.add(PARENT[node])
    return out


def _zone_of(node: int) -> int:
    """The BESS node whose zone holds ``node`` (system.yaml)."""
    return next(b for b, nodes in ZONES.items() if node in nodes)


def _path(node: int) -> list[int]:
    """The nodes whose branches lie on the path from the root to ``node``."""
    out = []
    while node > 1:
        out.append(node)
        node = PARENT[node]
    return out


def _laplacian_entry(weight: dict[int, float], u: int, v: int) -> float:
    """Entry (u, v) of ``A^T D^-1 A`` (root row and column removed), ``weight`` the branch impedances."""
    if u == v:
        return 1.0 / weight[u] + sum(1.0 / weight[c] for c, p in PARENT.items() if p == u)
    if PARENT[u] == v:
        return -1.0 / weight[u]
    if PARENT[v] == u:
        return -1.0 / weight[v]
    return 0.0


# --- grid_sim_node/numbering.py ----------------------------------------------------------------------------------


def test_reduced_and_full_indices_of_the_node_numbers() -> None:
    """Node 1 is the root; reduced index = node - 2, full index = node - 1, integer arrays that can index."""
    nodes = np.arange(2, N_NODES + 1)
    assert np.array_equal(reduced_index(nodes), np.arange(N_NODES - 1))
    assert np.array_equal(full_index(nodes), np.arange(1, N_NODES))
    assert full_index(1) == 0 and reduced_index(2) == 0 and reduced_index(N_NODES) == N_NODES - 2
    # node numbers arrive as float64 in the labelled arrays: the indices are int64 all the same
    for got in (reduced_index(np.array([2.0, 37.0])), full_index(np.array([1.0, 37.0])),
                reduced_to_full(np.array([0.0, 35.0])), reduced_index((5, 6))):
        assert got.dtype == np.int64
    voltages = np.arange(N_NODES, dtype=float)
    assert voltages[full_index(np.array([1.0, 37.0]))].tolist() == [0.0, 36.0]


def test_node_numbers_of_reduced_indices_are_python_ints() -> None:
    """``node_numbers``/``node_number`` invert ``reduced_index``, as plain ints (they go into messages)."""
    got = node_numbers(np.array([[0, 1], [7, 35]]))
    assert got == [2, 3, 9, 37] and all(type(v) is int for v in got)
    assert node_numbers(reduced_index([9, 10, 16])) == [9, 10, 16]
    assert node_number(np.int64(0)) == 2 and type(node_number(np.int64(23))) is int and node_number(23) == 25


def test_reduced_to_full_points_at_the_same_node() -> None:
    """A reduced node's voltage sits at full index node - 1 (one past its reduced index)."""
    reduced = np.arange(N_NODES - 1)
    assert np.array_equal(reduced_to_full(reduced), full_index(node_numbers(reduced)))
    assert reduced_to_full(np.array([0])).tolist() == [1]


# --- grid_sim_node/zones.py --------------------------------------------------------------------------------------


def test_zone_of_every_node_and_the_measured_nodes(cfg: SystemConfig) -> None:
    """Each non-root node's zone is the position of its BESS in ``bess.nodes``; the root is in no measurement."""
    owner = zone_of_node(cfg)
    assert len(owner) == N_NODES - 1 and owner.min() >= 0 and owner.dtype.kind == "i"
    for node in range(2, N_NODES + 1):
        assert owner[node - 2] == BESS_NODES.index(_zone_of(node)), node
    measured = zone_node_numbers(cfg)
    assert list(measured) == BESS_NODES
    for b in BESS_NODES:
        assert measured[b] == [v for v in ZONES[b] if v != 1]
    assert measured[25] == [2, 3, 25, 26, 28]


def test_zone_models_from_the_bus_table(cfg: SystemConfig, feeder: Feeder) -> None:
    """Own nodes, BESS position, boundary, remote nodes and zones, the Laplacian rows of R^-1 and X^-1 (own
    columns then remote columns) and the path impedances, against the bus table walked here."""
    models = build_zone_models(cfg, feeder)
    assert [mo.zone_id for mo in models] == list(range(len(BESS_NODES)))
    for mo, b in zip(models, BESS_NODES, strict=True):
        own = sorted(v for v in ZONES[b] if v != 1)
        assert mo.bess_node == b and mo.node_numbers == own
        assert own[mo.bess_local] == b
        boundary = [v for v in own if any(_zone_of(u) != b for u in _adjacent(v))]
        assert mo.boundary_node_numbers == boundary
        remote = sorted({u for v in own for u in _adjacent(v) if _zone_of(u) != b})
        assert node_numbers(mo.remote_nodes) == remote
        assert mo.remote_zone.tolist() == [BESS_NODES.index(_zone_of(u)) for u in remote]
        assert mo.neighbour_zones == tuple(sorted({BESS_NODES.index(_zone_of(u)) for u in remote}))
        assert all(type(z) is int for z in mo.neighbour_zones)
        for zid in mo.neighbour_zones:
            assert mo.remote_node_numbers_of(zid) == {u for u in remote if _zone_of(u) == BESS_NODES[zid]}
        assert mo.remote_node_numbers_of(mo.zone_id) == set()
        cols = own + remote
        want_r = [[_laplacian_entry(R_BRANCH, u, v) for v in cols] for u in own]
        want_x = [[_laplacian_entry(X_BRANCH, u, v) for v in cols] for u in own]
        np.testing.assert_allclose(mo.lap_r, want_r, rtol=1e-12)
        np.testing.assert_allclose(mo.lap_x, want_x, rtol=1e-12)
        np.testing.assert_allclose(mo.path_r, [sum(R_BRANCH[u] for u in _path(v)) for v in own], rtol=1e-12)
        np.testing.assert_allclose(mo.path_x, [sum(X_BRANCH[u] for u in _path(v)) for v in own], rtol=1e-12)


def test_zone_27_has_one_node_and_one_neighbour(cfg: SystemConfig, feeder: Feeder) -> None:
    """BESS 27 (a leaf under 25, system.yaml) is a one-node zone; its only neighbour is zone 25, node 25."""
    mo = build_zone_models(cfg, feeder)[BESS_NODES.index(27)]
    assert mo.node_numbers == [27] and mo.bess_local == 0 and mo.boundary_node_numbers == [27]
    assert node_numbers(mo.remote_nodes) == [25] and mo.neighbour_zones == (BESS_NODES.index(25),)
    assert mo.remote_node_numbers_of(BESS_NODES.index(25)) == {25}
    assert mo.lap_r.shape == (1, 2) and mo.lap_r[0, 1] == pytest.approx(-1.0 / R_BRANCH[27], rel=1e-12)


def test_a_zone_covering_the_whole_feeder_has_no_boundary(feeder: Feeder) -> None:
    """One zone owning every node: no remote nodes, an empty integer zone list, square Laplacian rows."""
    (mo,) = cut_zones(feeder, np.zeros(N_NODES - 1, dtype=np.int64), [9])
    assert mo.node_numbers == list(range(2, N_NODES + 1)) and mo.bess_local == 9 - 2
    assert len(mo.remote_nodes) == 0 and len(mo.boundary_local) == 0 and mo.neighbour_zones == ()
    assert mo.remote_zone.shape == (0,) and mo.remote_zone.dtype.kind == "i"
    assert mo.remote_nodes.dtype == np.int64 and mo.boundary_local.dtype == np.int64
    assert mo.lap_r.shape == (N_NODES - 1, N_NODES - 1)


def test_feeder_links_are_the_plant_links_and_each_pair_of_adjacent_zones_once(cfg: SystemConfig) -> None:
    """The plant talks to every zone and the central node; adjacent zones talk, lower BESS node first."""
    links = feeder_links(cfg)
    assert len(links) == len(set(links))
    plant = [(topics.PLANT_NODE, topics.zone_node(b)) for b in BESS_NODES] + [(topics.PLANT_NODE,
                                                                              topics.CENTRAL_NODE)]
    assert links[:len(plant)] == plant
    pairs = set()
    for v in range(2, N_NODES + 1):
        for u in _adjacent(v):
            a, b = _zone_of(v), _zone_of(u)
            if a != b:
                pairs.add((topics.zone_node(min(a, b)), topics.zone_node(max(a, b))))
    assert set(links[len(plant):]) == pairs and len(links) == len(plant) + len(pairs)


# --- grid_sim_node/limits.py -------------------------------------------------------------------------------------


def test_the_voltage_band_has_a_margin_of_float_noise_and_is_strict_beyond_it() -> None:
    """A voltage counts as outside only *beyond* ``VOLTAGE_TOL_PU`` past a limit: exactly at the margin is inside."""
    lo, hi = 0.95, 1.05
    at_hi, at_lo = hi + VOLTAGE_TOL_PU, lo - VOLTAGE_TOL_PU
    assert not over_voltage(at_hi, hi) and over_voltage(np.nextafter(at_hi, 2.0), hi)
    assert not under_voltage(at_lo, lo) and under_voltage(np.nextafter(at_lo, 0.0), lo)
    assert not over_voltage(hi + 0.5 * VOLTAGE_TOL_PU, hi) and not under_voltage(lo - 0.5 * VOLTAGE_TOL_PU, lo)
    assert over_voltage(hi + 2 * VOLTAGE_TOL_PU, hi) and under_voltage(lo - 2 * VOLTAGE_TOL_PU, lo)
    assert not over_voltage(lo, hi) and not under_voltage(hi, lo)
    v = np.array([0.9, lo, 1.0, hi, 1.1, at_hi, at_lo])
    assert over_voltage(v, hi).tolist() == [False, False, False, False, True, False, False]
    assert under_voltage(v, lo).tolist() == [True, False, False, False, False, False, False]
    assert outside_band(v, lo, hi).tolist() == [True, False, False, False, True, False, False]
    assert count_outside(v, lo, hi) == 2 and type(count_outside(v, lo, hi)) is int
    assert count_outside(np.array([1.0, 1.01]), lo, hi) == 0
    assert count_outside(np.array([0.94, 0.93, 1.2]), lo, hi) == 3


# --- grid_sim_node/scenario.py -----------------------------------------------------------------------------------


def _net(pv_fraction: float, load_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """PV minus load at nodes 2..37 from system.yaml and the bus table, per unit of base.power_mva."""
    base = YAML["base"]["power_mva"]
    pv_nodes = set(YAML["pv"]["nodes"])
    p = [(YAML["pv"]["rating_mw"] * pv_fraction if int(r["node"]) in pv_nodes else 0.0)
         - load_fraction * float(r["p_load_peak_mw"]) for r in ROWS[1:]]
    q = [-load_fraction * float(r["q_load_peak_mvar"]) for r in ROWS[1:]]
    return np.array(p) / base, np.array(q) / base


def test_injections_are_pv_minus_load_at_the_non_root_nodes(cfg: SystemConfig) -> None:
    """Net injections without BESS, root left out, for given PV and load fractions."""
    for pv, load in ((1.0, 0.8), (0.3, 0.5), (0.0, 1.0), (0.7, 0.0)):
        p, q = injections(cfg, pv, load)
        want_p, want_q = _net(pv, load)
        assert p.shape == q.shape == (N_NODES - 1,)
        np.testing.assert_allclose(p, want_p, rtol=0, atol=1e-15)
        np.testing.assert_allclose(q, want_q, rtol=0, atol=1e-15)


def test_static_and_period_injections_take_the_case_fractions(cfg: SystemConfig) -> None:
    """The static case has the fractions of ``cases.static``; a day period those of its profiles; ``case_injections``
    picks one or the other by the case name."""
    static = YAML["cases"]["static"]
    want = _net(static["pv_fraction"], static["load_fraction"])
    for got in (static_injections(cfg), case_injections(cfg, "static", 0), case_injections(cfg, "static", 900)):
        np.testing.assert_allclose(got[0], want[0], atol=1e-15)
        np.testing.assert_allclose(got[1], want[1], atol=1e-15)
    for t in (0, 720, 800, cfg.periods_per_day - 1):
        want = _net(float(cfg.pv_fraction[t]), float(cfg.load_fraction[t]))
        for got in (period_injections(cfg, t), case_injections(cfg, "day", t)):
            np.testing.assert_allclose(got[0], want[0], atol=1e-15)
            np.testing.assert_allclose(got[1], want[1], atol=1e-15)
    assert cfg.pv_fraction[800] > 0.0 and cfg.load_fraction[800] != static["load_fraction"]


# --- grid_sim_node/choices.py ------------------------------------------------------------------------------------


def test_plant_mode_of_every_study_mode() -> None:
    """Both zone step rules answer distributed rounds; the other modes are the plant's own."""
    assert [choices.plant_mode(m) for m in choices.STUDY_MODES] == ["none", "centralized", "distributed",
                                                                     "distributed"]


def test_with_variant(cfg: SystemConfig) -> None:
    """The configured variant is ``cfg`` itself; the stressed one scales every PV by ``cases.stressed.pv_scale``;
    an unknown one is a ConfigError naming ``where``, the field, the choices and the value."""
    assert choices.with_variant(cfg, "config") is cfg
    stressed = choices.with_variant(cfg, "stressed")
    assert stressed.pv_rating_pu == pytest.approx(YAML["pv"]["rating_mw"] * YAML["cases"]["stressed"]["pv_scale"],
                                                  rel=1e-15)
    assert stressed.pv_nodes == cfg.pv_nodes and stressed.bess == cfg.bess
    for where, args in (("variant", ()), ("demo --variant", ("demo --variant",))):
        with pytest.raises(ConfigError) as err:
            choices.with_variant(cfg, "hot", *args)
        assert err.value.file == where and err.value.field == "variant"
        assert str(err.value) == f"{where}: field 'variant': expected one of ('config', 'stressed'), got 'hot'"


# --- bess_dist_ctrl/control/injections.py ------------------------------------------------------------------------


def _ahead(msg: Setpoint | Multipliers, t: int, k: int) -> bool:
    """A packet the round machines must not take for round (t, k): keyed beyond the answers of that round."""
    return (msg.period, msg.iteration) > (t, k + 1)


@pytest.mark.parametrize(("t", "k"), [(0, 0), (3, 7), (12, 150)])
def test_forged_packets(cfg: SystemConfig, feeder: Feeder, t: int, k: int) -> None:
    """``future``: plausible values (inside the dual box, within the ratings) keyed ahead of the round; ``absurd``:
    keyed to the round, beyond the dual box and the ratings; anything else: a hold (t, 0) beyond the ratings.
    Zone 21 is impersonated towards zone 16 (boundary node 19 among the nodes), BESS 25 the victim."""
    bounds = DualBounds.from_config(cfg, feeder)
    p_max, q_max = float(cfg.bess.p_max_pu[0]), float(cfg.bess.q_max_pu[0])
    (mt, mm), (st, sp) = forged_packets("future")(t, k)
    assert mt == topics.multipliers(21) and st == topics.setpoint(25)
    assert isinstance(mm, Multipliers) and isinstance(sp, Setpoint)
    assert mm.period == t and _ahead(mm, t, k) and sp.period > t and _ahead(sp, t, k)
    assert 19 in mm.boundary_nodes and set(mm.boundary_nodes) <= set(ZONES[21])
    assert len(mm.nu_effective) == len(mm.rho) == len(mm.boundary_nodes)
    assert 0 < np.abs(mm.nu_effective).max() < bounds.nu and np.abs(mm.rho).max() < bounds.rho
    assert 0 < abs(sp.p_setpoint_pu) <= p_max and abs(sp.q_setpoint_pu) <= q_max
    assert sp.iteration > HOLD_ITERATION
    (mt, mm), (st, sp) = forged_packets("absurd")(t, k)
    assert mt == topics.multipliers(21) and st == topics.setpoint(25)
    assert (mm.period, mm.iteration) == (t, k) and (sp.period, sp.iteration) == (t, k)
    assert 19 in mm.boundary_nodes and len(mm.nu_effective) == len(mm.rho) == len(mm.boundary_nodes)
    assert np.abs(mm.nu_effective).min() > bounds.nu and np.abs(mm.rho).min() > bounds.rho
    assert sp.p_setpoint_pu > p_max and sp.q_setpoint_pu > q_max
    ((st, sp),) = forged_packets("hold")(t, k)
    assert st == topics.setpoint(25) and (sp.period, sp.iteration) == (t, HOLD_ITERATION)
    assert sp.p_setpoint_pu > p_max and sp.q_setpoint_pu > q_max
    for kind in ("future", "absurd", "hold"):  # well-formed: every packet goes over the wire unchanged
        for topic, msg in forged_packets(kind)(t, k):
            back = type(msg).from_msg(msg.to_cdr(), topic)
            assert (back.period, back.iteration, back.stamp_s) == (msg.period, msg.iteration, msg.stamp_s)
            assert back.dims_and_data()[1].tolist() == msg.dims_and_data()[1].tolist()


def _check_stranger(out: list[tuple[str, object]]) -> tuple[bytes, bytes]:
    """The two packets of a stranger: the setpoint of BESS 25 and zone 21's multipliers, as CDR bytes."""
    ((st, raw_sp), (mt, raw_mm)) = out
    assert st == topics.setpoint(25) and mt == topics.multipliers(21)
    assert isinstance(raw_sp, bytes) and isinstance(raw_mm, bytes)
    return raw_sp, raw_mm


def _check_stranger_messages(cfg: SystemConfig, feeder: Feeder, sp: Setpoint, mm: Multipliers, t: int,
                             k: int) -> None:
    """Keyed to the round under way (the setpoint answers (t, k), the packet (t, k + 1)); BESS 25 driven at its full
    P and Q ratings; the packet carries exactly zone 21's nodes adjacent to zone 16, within the dual box."""
    assert (sp.period, sp.iteration) == (t, k) and (mm.period, mm.iteration) == (t, k + 1)
    assert sp.p_setpoint_pu == pytest.approx(float(cfg.bess.p_max_pu[0]), rel=1e-12)
    assert sp.q_setpoint_pu == pytest.approx(float(cfg.bess.q_max_pu[0]), rel=1e-12)
    zone16 = build_zone_models(cfg, feeder)[BESS_NODES.index(16)]
    assert set(mm.boundary_nodes) == zone16.remote_node_numbers_of(BESS_NODES.index(21)) == {19}
    bounds = DualBounds.from_config(cfg, feeder)
    assert 0 < np.abs(mm.nu_effective).max() < bounds.nu and np.abs(mm.rho).max() < bounds.rho


@pytest.mark.parametrize(("t", "k"), [(0, 1), (4, 9)])
def test_unsigned_stranger_packets(cfg: SystemConfig, feeder: Feeder, t: int, k: int) -> None:
    """Unsigned: CDR bytes that decode to a well-formed setpoint and packet keyed to the round under way."""
    raw_sp, raw_mm = _check_stranger(stranger_packets(cfg, "unsigned")(t, k))
    sp = Setpoint.from_msg(raw_sp, topics.setpoint(25))
    mm = Multipliers.from_msg(raw_mm, topics.multipliers(21))
    _check_stranger_messages(cfg, feeder, sp, mm, t, k)


def test_replayed_stranger_packets_carry_the_tags_of_an_earlier_run(cfg: SystemConfig, feeder: Feeder,
                                                                      tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Replayed: signed for their receivers (the plant; zone 16) with the keys of an earlier run's keystore, so they
    verify there and nowhere else."""
    monkeypatch.setattr(tempfile, "mkdtemp", lambda prefix="": str(tmp_path / (prefix + "x")))
    raw_sp, raw_mm = _check_stranger(stranger_packets(cfg, "replayed")(2, 5))
    earlier = tmp_path / "bess_faults_earlier_x"
    plant = Authenticator.load(earlier, topics.PLANT_NODE)
    zone16 = Authenticator.load(earlier, topics.zone_node(16))
    sp = Setpoint.from_msg(plant.verify(topics.setpoint(25), raw_sp, topics.zone_node(25)), topics.setpoint(25))
    mm = Multipliers.from_msg(zone16.verify(topics.multipliers(21), raw_mm, topics.zone_node(21)),
                              topics.multipliers(21))
    _check_stranger_messages(cfg, feeder, sp, mm, 2, 5)
    with pytest.raises(MessageRejected):  # the earlier run's zone 21 never signed for the plant
        plant.verify(topics.multipliers(21), raw_mm, topics.zone_node(21))


# --- bess_msgs_py/protocol.py ------------------------------------------------------------------------------------


def test_stop_rule_is_strict_on_both_figures() -> None:
    """Met only if the voltage change *and* the primal residual are below their thresholds."""
    rule = StopRule(1e-5, 1e-3, 300)
    assert rule.met(0.9e-5, 0.9e-3)
    assert not rule.met(1e-5, 0.9e-3) and not rule.met(0.9e-5, 1e-3)
    assert not rule.met(2e-5, 0.9e-3) and not rule.met(0.9e-5, 2e-3) and not rule.met(2e-5, 2e-3)
    assert not rule.met(float("nan"), 0.0) and not rule.met(0.0, float("inf"))
    assert rule.met(0.0, 0.0)


def test_stamps_are_the_period_start_plus_a_millisecond_per_iteration() -> None:
    """README: period ``t`` is at ``t * period_s``, the messages of iteration ``k`` are stamped ``+k ms``."""
    assert stamp_s(0, 0, 60.0) == 0.0
    assert stamp_s(3, 0, 60.0) == 180.0
    assert stamp_s(0, 7, 60.0) == pytest.approx(0.007, abs=1e-15)
    assert stamp_s(2, 250, 30.0) == pytest.approx(60.25, abs=1e-12)


def test_check_fresh_rejects_only_older_keys() -> None:
    """Older (period, iteration) keys are stale, with the topic and both keys named; equal and newer pass."""
    check_fresh("t", (2, 3), (2, 3))
    check_fresh("t", (2, 4), (2, 3))
    check_fresh("t", (3, 0), (2, 300))
    for key in ((2, 2), (1, 9)):
        with pytest.raises(MessageRejected) as err:
            check_fresh("bess/node_9/setpoint", key, (2, 3))
        assert err.value.topic == "bess/node_9/setpoint"
        assert err.value.reason == f"stale: (period, iteration) {key} is older than (2, 3)"


# --- bess_dist_ctrl/control/batched.py ---------------------------------------------------------------------------
# The per-agent ZoneAgent is the reference (the module docstring: "exactly the maths of ZoneAgent"); the tests
# below drive both in lock step where test/test_batched.py does not reach: the momentum tables beyond their first
# extent, a non-finite command, the views, the argument checks and the runner's guards.

BATCH_TOL = 1e-12


def _gap(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference, values equal (the same infinity, NaN against NaN) counting 0 and any other NaN inf."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    with np.errstate(invalid="ignore"):
        d = np.abs(a - b)
    d[(a == b) | (np.isnan(a) & np.isnan(b))] = 0.0
    return float(np.where(np.isnan(d), np.inf, d).max(initial=0.0))


def _steps(agents: list[ZoneAgent], batch: BatchedZones, plant: Plant, iterations: int) -> float:
    """Both codes in lock step (the plant measuring the agents' setpoints); the largest gap of setpoints, minimisers,
    figures, multipliers and the packets' values (``effective``)."""
    gap = 0.0
    for _ in range(iterations):
        packets = neighbour_packets(agents)
        its = [a.compute_setpoint(a.remote_from_packets(packets)) for a in agents]
        p_ref, q_ref = np.array([it.p_setpoint_pu for it in its]), np.array([it.q_setpoint_pu for it in its])
        p_b, q_b = batch.compute_setpoints()
        assert np.isfinite(p_b).all() and np.isfinite(q_b).all()
        gap = max(gap, _gap(p_b, p_ref), _gap(q_b, q_ref))
        pq = batch.minimiser()
        eff = batch.effective()
        for z, (a, it) in enumerate(zip(agents, its, strict=True)):
            sl = slice(batch.offsets[z], batch.offsets[z + 1])
            gap = max(gap, _gap(pq[0, sl], it.p_pu), _gap(pq[1, sl], it.q_pu))
            nu_eff, rho = a._effective()
            theta = a.y.theta_upper - a.y.theta_lower
            gap = max(gap, _gap(eff[0, sl], theta), _gap(eff[1, sl], nu_eff), _gap(eff[2, sl], rho))
        v = plant.measure(p_ref, q_ref).voltage_pu
        figures = np.array([a.update(v[a.model.nodes + 1]) for a in agents])
        dv, res = batch.update(v[batch.nodes + 1])
        # a NaN figure means "not yet", as an infinite one (BatchedRunner's records, ZoneRound's wire)
        dv, res, figures = (np.where(np.isnan(x), np.inf, x) for x in (dv, res, figures))
        gap = max(gap, _gap(dv, figures[:, 0]), _gap(res, figures[:, 1]))
        for z, a in enumerate(agents):
            gap = max(gap, _gap(batch.zone_multipliers(z), a.y.data))
    return gap


def test_the_nesterov_tables_follow_zone_agents_recurrence_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    """``_extend_nesterov(j)``: ``t_0 = 1``, ``t_j+1 = (1 + sqrt(1 + 4 t_j^2)) / 2``, weight ``(t_j - 1) / t_j+1``,
    extended to beyond ``j`` (also far beyond the present extent), the entries already there unchanged."""
    monkeypatch.setattr(batched, "_NESTEROV_T", batched._NESTEROV_T)  # restored after the test
    monkeypatch.setattr(batched, "_NESTEROV_COEF", batched._NESTEROV_COEF)
    before = batched._NESTEROV_T.copy()
    j = 3 * len(before)
    batched._extend_nesterov(j)
    t, coef = batched._NESTEROV_T, batched._NESTEROV_COEF
    assert len(t) == len(coef) > j + 1 and np.array_equal(t[:len(before)], before)
    assert t.dtype == coef.dtype == np.float64
    assert t[0] == 1.0 and coef[0] == 0.0
    t_agent = 1.0  # ZoneAgent.update's expressions
    for i in range(len(t) - 1):
        t_next = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t_agent**2))
        assert t[i + 1] == t_next and coef[i + 1] == (t_agent - 1.0) / t_next, i
        t_agent = t_next
    batched._extend_nesterov(5)  # already long enough: nothing changes
    assert batched._NESTEROV_T is t or np.array_equal(batched._NESTEROV_T[:len(t)], t)


def test_a_run_without_restart_beyond_the_nesterov_tables_equals_the_agents(cfg: SystemConfig, feeder: Feeder,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """A momentum that ran longer than the tables reach without a restart: the kernel extends them in ``update``
    and keeps the agents' iterates (each agent's ``t`` set to the same point of the recurrence)."""
    monkeypatch.setattr(batched, "_NESTEROV_T", batched._NESTEROV_T)
    monkeypatch.setattr(batched, "_NESTEROV_COEF", batched._NESTEROV_COEF)
    agents, batch = agents_and_kernel(cfg, feeder)
    plant = Plant(cfg, feeder, "lindistflow", cfg.static.soc_initial)
    plant.set_operating_point(*static_injections(cfg))
    begin_period(cfg, agents, batch, plant.p_base, plant.q_base, plant.energy_puh)
    assert _steps(agents, batch, plant, 20) < BATCH_TOL
    s = len(batched._NESTEROV_COEF) - 1
    batch._since[:] = s
    batch._since_bound = s
    for a in agents:
        a._t = float(batched._NESTEROV_T[s])
    assert _steps(agents, batch, plant, 12) < BATCH_TOL
    assert len(batched._NESTEROV_COEF) > s + 12 and batch._since_bound <= len(batched._NESTEROV_COEF)


def _non_finite_at_27(cfg: SystemConfig, feeder: Feeder) -> tuple[list[ZoneAgent], BatchedZones, Plant]:
    """Agents and kernel begun on the static case with an infinite P and Q base injection at BESS 27."""
    agents, batch = agents_and_kernel(cfg, feeder)
    plant = Plant(cfg, feeder, "lindistflow", 0.5)
    p, q = static_injections(cfg)
    plant.set_operating_point(p, q)
    p_bad, q_bad = p.copy(), q.copy()
    p_bad[reduced_index(27)], q_bad[reduced_index(27)] = np.inf, -np.inf
    begin_period(cfg, agents, batch, p_bad, q_bad, plant.energy_puh)
    return agents, batch, plant


def test_a_non_finite_command_is_replaced_as_the_agents_do(cfg: SystemConfig, feeder: Feeder) -> None:
    """Infinite P and Q base injections at a BESS node: its commands are not finite, the setpoint is P = 0 (inside
    the P range at half charge) and Q = 0 (``ZoneAgent.limit``), the figures "not yet", the rest as the agents."""
    agents, batch, plant = _non_finite_at_27(cfg, feeder)
    packets = neighbour_packets(agents)
    with np.errstate(invalid="ignore"):
        for a in agents:  # the same round in both codes (each takes its local step with it)
            a.compute_setpoint(a.remote_from_packets(packets))
        p_b, q_b = batch.compute_setpoints()
    z = BESS_NODES.index(27)
    assert p_b[z] == 0.0 and q_b[z] == 0.0 and np.isfinite(p_b).all() and np.isfinite(q_b).all()
    assert not np.isfinite(batch.minimiser()[:, batch.bess[z]]).any()
    with np.errstate(invalid="ignore"):
        assert _steps(agents, batch, plant, 1) < BATCH_TOL


def test_a_non_finite_command_at_one_bess_leaves_the_other_zones_back_off_as_the_agents(cfg: SystemConfig,
                                                                                         feeder: Feeder) -> None:
    """The same start (BESS 27's residual is inf in both codes): the zones back off as the agents do ("the
    divergence back-off per zone", the module docstring). (The kernel's residual there was NaN: it excluded the
    BESS nodes from the free nodes' term by adding -inf, and inf - inf is NaN.)"""
    agents, batch, plant = _non_finite_at_27(cfg, feeder)
    with np.errstate(invalid="ignore"):
        gap = _steps(agents, batch, plant, 3)
    assert np.array_equal(batch.backoffs, [a.backoffs for a in agents]) and batch.backoffs.sum() >= 1
    assert gap < BATCH_TOL


def test_one_zones_nan_residual_does_not_hide_another_zones_back_off(cfg: SystemConfig, feeder: Feeder) -> None:
    """A NaN base Q at BESS 27 (its residual NaN from the first update) and a base P of 50 p.u. at BESS 9 (its zone
    far outside the problem, residual far above ``divergence_residual_pu``): zone 9 halves its steps, in both codes.
    Found by the batched campaign: the kernel tested only the largest residual, NaN, so no zone backed off."""
    agents, batch = agents_and_kernel(cfg, feeder)
    plant = Plant(cfg, feeder, "lindistflow", 0.5)
    p, q = static_injections(cfg)
    plant.set_operating_point(p, q)
    p_bad, q_bad = p.copy(), q.copy()
    p_bad[reduced_index(9)], q_bad[reduced_index(27)] = 50.0, np.nan
    begin_period(cfg, agents, batch, p_bad, q_bad, plant.energy_puh)
    with np.errstate(invalid="ignore"):
        _steps(agents, batch, plant, 1)
    expected = [1 if a.model.zone_id == BESS_NODES.index(9) else 0 for a in agents]
    assert [a.backoffs for a in agents] == expected
    assert batch.backoffs.tolist() == expected


def test_a_nan_minimiser_never_meets_the_stop_rule(cfg: SystemConfig, feeder: Feeder) -> None:
    """A NaN base Q at BESS 27 (a one-node zone) makes its Q minimiser NaN; its figures must read "not yet" (a NaN
    never meets the stop rule: BatchedRunner, ZoneRound) in both kernels. (Found by this campaign as a strict xfail:
    ZoneAgent took its residual with Python's max, which drops a NaN not in first place; fixed in 75d51dd.)"""
    agents, batch = agents_and_kernel(cfg, feeder)
    plant = Plant(cfg, feeder, "lindistflow", 0.5)
    p, q = static_injections(cfg)
    plant.set_operating_point(p, q)
    q_bad = q.copy()
    q_bad[reduced_index(27)] = np.nan
    begin_period(cfg, agents, batch, p, q_bad, plant.energy_puh)
    z = BESS_NODES.index(27)
    agent = agents[z]
    it = agent.compute_setpoint(agent.remote_from_packets(neighbour_packets(agents)))
    assert np.isnan(it.q_pu[agent.model.bess_local]) and it.q_setpoint_pu == 0.0
    v = plant.measure(np.zeros(len(BESS_NODES)), np.zeros(len(BESS_NODES))).voltage_pu
    with np.errstate(invalid="ignore"):
        batch.compute_setpoints()
        _, res = batch.update(v[batch.nodes + 1])
        _, residual = agent.update(v[agent.model.nodes + 1])
    rule = cfg.control.stop_rule
    assert not rule.met(0.0, float(res[z]))  # the kernel: NaN
    assert not rule.met(0.0, residual)


def test_back_offs_are_counted_per_period(cfg: SystemConfig, feeder: Feeder) -> None:
    """A zone knocked out in two periods has backed off twice (``ZoneAgent.backoffs``: periods with halved steps),
    once per period however long it stays out; the other zones not at all."""
    agents, batch = agents_and_kernel(cfg, feeder)
    plant = Plant(cfg, feeder, "lindistflow", cfg.static.soc_initial)
    plant.set_operating_point(*static_injections(cfg))
    zone, node = 3, 2
    for _ in range(2):
        begin_period(cfg, agents, batch, plant.p_base, plant.q_base, plant.energy_puh)
        assert _steps(agents, batch, plant, 10) < BATCH_TOL
        agents[zone].y.data[2 * len(agents[zone].model.nodes) + node] += 0.5  # nu upper of a free node
        batch.y[2 * batch.n + batch.offsets[zone] + node] += 0.5
        assert _steps(agents, batch, plant, 40) < BATCH_TOL
    assert batch.backoffs[zone] == 2 and np.array_equal(batch.backoffs, [a.backoffs for a in agents])
    assert batch.backoffs.dtype.kind == "i"  # a count of periods


def test_one_zone_for_the_whole_feeder_equals_its_agent(cfg: SystemConfig, feeder: Feeder) -> None:
    """A kernel of a single zone (no neighbours, no remote nodes) is its one agent, also after a cold restart
    (``reset``: multipliers to zero, no momentum, no previous voltage) within the period."""
    (model,) = cut_zones(feeder, np.zeros(N_NODES - 1, dtype=np.int64), [25])
    rule = step_rule(cfg, "distributed")
    agent = ZoneAgent(model, rule)
    one_bess = dataclasses.replace(cfg, bess=dataclasses.replace(
        cfg.bess, nodes=(25,), **{f: getattr(cfg.bess, f)[:1] for f in ("p_max_pu", "s_max_pu", "energy_capacity_puh",
                                                                  "soc_min", "soc_max")}))
    batch = BatchedZones([model], rule, [ZoneLimits.from_config(model, one_bess)])
    plant = Plant(one_bess, feeder, "lindistflow", 0.5)
    plant.set_operating_point(*static_injections(cfg))
    begin_period(one_bess, [agent], batch, plant.p_base, plant.q_base, plant.energy_puh)
    assert _steps([agent], batch, plant, 25) < BATCH_TOL and np.abs(batch.y).max() > 0.0
    agent.reset()
    batch.reset()
    assert not batch.y.any()
    assert _steps([agent], batch, plant, 10) < BATCH_TOL


def test_operators_are_dense_below_the_threshold_and_sparse_from_it(cfg: SystemConfig, feeder: Feeder) -> None:
    """``dense_below``: operators of fewer nodes than it are dense (the default on IEEE 37), of as many or more
    sparse; both give the agents' iterates."""
    models = build_zone_models(cfg, feeder)
    rule = step_rule(cfg, "distributed")
    limits = [ZoneLimits.from_config(mo, cfg) for mo in models]
    n = sum(len(mo.nodes) for mo in models)
    assert isinstance(BatchedZones(models, rule, limits)._minimiser, np.ndarray)
    assert isinstance(BatchedZones(models, rule, limits, dense_below=n + 1)._minimiser, np.ndarray)
    assert not isinstance(BatchedZones(models, rule, limits, dense_below=n)._minimiser, np.ndarray)


def test_views_are_copies_and_the_dense_and_sparse_kernels_agree(cfg: SystemConfig, feeder: Feeder) -> None:
    """``minimiser()`` is a copy; the paper's step rule on sparse operators equals the agents too."""
    agents, batch = agents_and_kernel(cfg, feeder, "paper_exact", dense_below=0)
    plant = Plant(cfg, feeder, "lindistflow", cfg.static.soc_initial)
    plant.set_operating_point(*static_injections(cfg))
    begin_period(cfg, agents, batch, plant.p_base, plant.q_base, plant.energy_puh)
    assert _steps(agents, batch, plant, 30) < BATCH_TOL
    pq = batch.minimiser()
    pq[:] = 7.0
    assert not np.array_equal(batch.minimiser(), pq)


def test_the_kernel_refuses_what_it_cannot_run(cfg: SystemConfig, feeder: Feeder) -> None:
    """One ZoneLimits per zone and at least one zone; no node in two zones; one K, period and band; ``update`` only
    after ``compute_setpoints``. Each refusal names the kernel and the field."""
    models = build_zone_models(cfg, feeder)
    rule = step_rule(cfg, "distributed")
    limits = [ZoneLimits.from_config(mo, cfg) for mo in models]
    cases = [((models, limits[:-1]), "zones"), (([], []), "zones"), ((models[:2] + models[:1], limits[:3]), "zones"),
             ((models, [*limits[:-1], dataclasses.replace(limits[-1], k_weight=0.1)]), "limits"),
             ((models, [*limits[:-1], dataclasses.replace(limits[-1], v_upper=1.04)]), "limits")]
    why = {"zones": ["one ZoneLimits per zone model, at least one zone"] * 2 + ["zones overlap: a node belongs to two "
                                                                                "zones"],
           "limits": ["zones disagree on K, the period or the voltage band"] * 2}
    for i, ((mo, lim), field) in enumerate(cases):
        with pytest.raises(ConfigError) as err:
            BatchedZones(mo, rule, lim)
        reason = why[field][i if field == "zones" else i - 3]
        assert str(err.value) == f"batched: field '{field}': {reason}"
        assert err.value.file == "batched" and err.value.field == field
    batch = BatchedZones(models, rule, limits)
    with pytest.raises(ProtocolError, match=r"^BatchedZones\.update before compute_setpoints$"):
        batch.update(np.ones(batch.n))
    assert np.isinf(batch.upper_bound).all()  # no DualBounds given: no box, as ZoneAgent


def test_the_runner_guards_its_periods(cfg: SystemConfig, feeder: Feeder) -> None:
    """A runner of ``n_periods`` refuses the next one; without injections it needs them passed; a voltage outside the
    plausible range (a measurement ZoneRound would reject) stops the run; recording gives one record per iteration."""
    runner = BatchedRunner(cfg, feeder, "distributed", "lindistflow", 0.5,
                           lambda t: case_injections(cfg, "day", 700 + t), n_periods=1)
    out = runner.run_period(record=True)
    assert runner.period == 0 and len(out.history) == out.iterations
    assert [r.iteration for r in out.history] == list(range(1, out.iterations + 1))
    assert out.history[0].max_voltage_change_pu == np.inf
    with pytest.raises(ProtocolError, match=r"^the case has 1 periods; period 1 is beyond it$"):
        runner.run_period()
    bare = BatchedRunner(cfg, feeder, "paper_exact", "lindistflow", 0.5)
    with pytest.raises(ProtocolError, match=r"^BatchedRunner: run_period\(\) needs the period's injections$"):
        bare.run_period()
    p, q = static_injections(cfg)
    assert bare.run_period(p, q).iterations >= 1 and bare.period == 0
    low, high = PLAUSIBLE_VOLTAGE_PU
    for shift in (-5.0, 50.0):  # a collapse at the far nodes (the root end stays normal); everything too high
        with pytest.raises(ProtocolError, match=rf"voltage outside the plausible {low}-{high} p\.u\.$"):
            bare.run_period(p + shift, q)
    with pytest.raises(ConfigError) as err:
        BatchedRunner(cfg, feeder, "none", "lindistflow", 0.5)
    assert err.value.file == "mode" and err.value.field == "mode"
    modes = choices.ZONE_MODES
    assert str(err.value) == f"mode: field 'mode': the batched kernel runs the zone modes {modes}, got 'none'"


def test_the_runner_measures_as_its_docstring_says(cfg: SystemConfig, feeder: Feeder,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """LinDistFlow without records: the linear response each iteration, the plant's own measurement once, at the
    close; recording, or on DistFlow: the plant's measurement every iteration and none more. No record by default,
    the records as ModeRunner's; the config's dual box; ``dense_below`` passed on; ``solve_ms`` as ModeRunner's."""
    calls: list[int] = []
    measure = Plant.measure

    def counted(self: Plant, p: np.ndarray, q: np.ndarray) -> object:
        calls.append(1)
        return measure(self, p, q)

    monkeypatch.setattr(Plant, "measure", counted)

    def noon(t: int) -> tuple[np.ndarray, np.ndarray]:
        return case_injections(cfg, "day", 700 + t)

    for model, record, per_iteration in (("lindistflow", False, False), ("lindistflow", True, True),
                                         ("distflow", False, True)):
        runner = BatchedRunner(cfg, feeder, "distributed", model, 0.5, noon)
        calls.clear()
        out = runner.run_period(record=record)
        assert len(calls) == (out.iterations if per_iteration else 1), (model, record)
        assert len(out.history) == (out.iterations if record else 0)
    calls.clear()
    assert BatchedRunner(cfg, feeder, "distributed", "lindistflow", 0.5, noon).run_period().history == []
    ref = ModeRunner(cfg, feeder, "distributed", "lindistflow", 0.5, noon).run_period(record=True)
    out = BatchedRunner(cfg, feeder, "distributed", "lindistflow", 0.5, noon).run_period(record=True)
    assert out.solve_ms == ref.solve_ms and len(out.history) == len(ref.history)
    for a, b in zip(ref.history, out.history, strict=True):
        assert a.iteration == b.iteration and abs(a.v_min_pu - b.v_min_pu) < BATCH_TOL
        assert np.abs(a.q_setpoint_pu - b.q_setpoint_pu).max() < BATCH_TOL
    bounds = DualBounds.from_config(cfg, feeder)
    zones = BatchedRunner(cfg, feeder, "distributed", "lindistflow", 0.5, noon, dense_below=0).zones
    assert zones.upper_bound.max() == max(bounds.theta, bounds.nu, bounds.rho, bounds.kappa)
    assert zones.upper_bound[0] == bounds.theta and not isinstance(zones._minimiser, np.ndarray)


def test_the_linear_response_of_non_finite_setpoints_equals_the_plant(cfg: SystemConfig, feeder: Feeder) -> None:
    """A NaN or infinite setpoint goes through the plant's own limits (``limit_setpoints``: replaced), as
    ``Plant.measure``, dense and sparse."""
    plant = Plant(cfg, feeder, "lindistflow", 0.5)
    plant.set_operating_point(*static_injections(cfg))
    nodes = np.arange(feeder.m)
    k = len(BESS_NODES)
    for dense_entries in (40_000, 0):
        response = batched._LinearResponse(plant, nodes, dense_entries)
        response.begin_period()
        for bad in (np.nan, np.inf, -np.inf):
            p, q = np.full(k, -0.1), np.full(k, 0.05)
            p[2], q[4] = bad, bad
            ref = plant.measure(p, q).voltage_pu[nodes + 1]
            got = response.voltage(p, q)
            assert np.isfinite(got).all() and np.abs(got - ref).max() < BATCH_TOL


def _operating_point(cfg: SystemConfig, case: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Where other multipliers bind: the noon with full batteries (the energy ceiling), no PV and three times the
    peak load with the batteries near empty (under-voltage: 0.90 p.u. without BESS; the energy floor)."""
    if case == "full":
        return (*case_injections(cfg, "day", 720), 0.999)
    return (*injections(cfg, 0.0, 3.0), 0.1005)


@pytest.mark.parametrize("case", ["full", "empty", "tight box"])
def test_binding_energy_limits_undervoltage_and_dual_box_equal_the_agents(cfg: SystemConfig, feeder: Feeder,
                                                                          case: str) -> None:
    """The energy multipliers (kappa), the lower voltage multipliers and a dual box that binds, in both codes alike;
    each case checks that the multipliers it is about moved."""
    p, q, soc = _operating_point(cfg, "full" if case == "tight box" else case)
    box = DualBounds(0.05, 0.002, 0.002, 0.1) if case == "tight box" else None
    agents, batch = agents_and_kernel(cfg, feeder, bounds=box)
    plant = Plant(cfg, feeder, "lindistflow", soc)
    plant.set_operating_point(p, q)
    begin_period(cfg, agents, batch, plant.p_base, plant.q_base, plant.energy_puh)
    assert _steps(agents, batch, plant, 60) < BATCH_TOL
    n, z, y = batch.n, batch.z, batch.y
    kappa = y[4 * n + 2 * z:]
    if case == "full":
        assert np.abs(kappa).max() > 0.0
    elif case == "empty":
        assert np.abs(kappa).max() > 0.0 and y[n:2 * n].max() > 0.0  # kappa and the lower voltage multipliers
    else:
        assert (y == batch.upper_bound).any() and np.isfinite(batch.upper_bound).all()


# --- bess_dist_ctrl/control/inprocess.py -------------------------------------------------------------------------


def test_the_runners_refuse_unknown_choices_and_missing_injections(cfg: SystemConfig, feeder: Feeder) -> None:
    """Unknown mode or kernel, a SoC weight schedule on the batched kernel: ConfigErrors naming the field and the
    choices; a runner without injections asks for them."""
    with pytest.raises(ConfigError) as err:
        mode_runner(cfg, feeder, "distributed", "lindistflow", 0.5, kernel="gpu")
    assert str(err.value) == f"study: field 'kernel': expected one of {KERNELS}, got 'gpu'"
    with pytest.raises(ConfigError) as err:
        ModeRunner(cfg, feeder, "hybrid", "lindistflow", 0.5)
    assert str(err.value) == f"mode: field 'mode': expected one of {choices.STUDY_MODES}, got 'hybrid'"
    with pytest.raises(ConfigError) as err:
        run_day(cfg, "distributed", periods=1, kernel="batched", soc_weight_k=lambda t: 0.6)
    assert err.value.file == "study" and err.value.field == "kernel" and "'agents'" in str(err.value)
    with pytest.raises(ProtocolError, match=r"^ModeRunner: run_period\(\) needs the period's injections$"):
        ModeRunner(cfg, feeder, "none", "lindistflow", 0.5).run_period()
    assert run_day(cfg, "distributed", periods=1, soc_weight_k=lambda t: 0.6).iterations.shape == (1,)


@pytest.mark.parametrize("mode", ["centralized", "distributed"])
def test_a_soc_weight_schedule_is_a_live_retune_of_every_node(cfg: SystemConfig, mode: str) -> None:
    """``soc_weight_k``: K per period, set on every node (plant, zones, central) before each period whose K differs
    from the last: a constant schedule of another K gives the run of a config with that K; a schedule that changes
    K from period 1 leaves period 0 as the configured run and changes what follows."""
    other = 5.0
    scheduled = run_day(cfg, mode, periods=3, soc_weight_k=lambda t: other)
    configured = run_day(retuned(cfg, {"soc_weight_k": other}), mode, periods=3)
    for name in ("p_pu", "q_pu", "soc", "voltage_pu", "regulation_cost_pu", "iterations"):
        np.testing.assert_allclose(getattr(scheduled, name), getattr(configured, name), rtol=0, atol=1e-12)
    base = run_day(cfg, mode, periods=3)
    late = run_day(cfg, mode, periods=3, soc_weight_k=lambda t: cfg.soc_weight_k if t == 0 else other)
    np.testing.assert_allclose(late.p_pu[0], base.p_pu[0], rtol=0, atol=1e-12)
    assert np.abs(late.p_pu[1:] - base.p_pu[1:]).max() > 1e-6


def test_a_day_run_reports_every_period(cfg: SystemConfig, capsys: pytest.CaptureFixture[str]) -> None:
    """``run_day``: the whole day by default, else the first ``periods``; arrays per period (SoC also after the
    last), integer iterations, boolean convergence, the mode, a wall time; no progress output unless asked, and
    then on stderr: a 40-character bar filled in proportion, every 30 periods and at the last, then a new line."""
    before = time.perf_counter()
    day = run_day(cfg, "none")
    wall = time.perf_counter() - before
    k, t_day = len(BESS_NODES), cfg.periods_per_day
    assert day.mode == "none" and day.p_pu.shape == day.q_pu.shape == (t_day, k) and day.soc.shape == (t_day + 1, k)
    assert day.voltage_pu.shape == (t_day, N_NODES) and day.iterations.dtype.kind == "i"
    assert day.converged.dtype == bool and 0.0 < day.seconds <= wall
    assert capsys.readouterr() == ("", "")
    short = run_day(cfg, "none", periods=61, progress=True)
    assert short.p_pu.shape == (61, k) and short.soc.shape == (62, k) and short.regulation_cost_pu.shape == (61,)
    assert not short.q_pu.any()  # no BESS action
    out, err = capsys.readouterr()
    assert out == "" and err.endswith("\n") and err.count("\n") == 1
    lines = err[:-1].split("\r")[1:]
    assert [line.split()[-2] for line in lines] == ["30/61", "60/61", "61/61"]
    for line, done in zip(lines, (30, 60, 61), strict=True):
        assert line.startswith(f"{'none':>12} [") and line.endswith(" periods")
        bar = line[line.index("[") + 1:line.index("]")]
        assert len(bar) == 40 and bar.count("#") == int(40 * done / 61) and set(bar) <= {"#", " "}
    day_d = run_day(cfg, "distributed", periods=2)
    assert day_d.mode == "distributed" and np.abs(day_d.q_pu).max() > 0.0
    np.testing.assert_allclose(day_d.regulation_cost_pu, [
        Plant(cfg, Feeder(cfg.buses), "lindistflow", cfg.day_soc_initial).regulation_cost_pu(day_d.p_pu[0]),
        day_d.regulation_cost_pu[1]], rtol=1e-12)


def test_the_history_of_a_period(cfg: SystemConfig) -> None:
    """No iterations of setpoints (uncontrolled): no records; a centralised period: one record whose figures are
    "not yet" (``+inf``: no dual update followed); a zone mode's records carry the measured extremes."""
    assert run_static(cfg, "none").history == []
    (rec,) = run_static(cfg, "centralized").history
    assert rec.iteration == 1 and rec.max_voltage_change_pu == np.inf and rec.primal_residual_pu == np.inf
    out = run_static(cfg, "distributed")
    ref = run_static(cfg, "distributed", kernel="batched")
    assert len(out.history) == out.iterations == len(ref.history)
    for a, b in zip(out.history, ref.history, strict=True):
        assert abs(a.v_min_pu - b.v_min_pu) < BATCH_TOL and abs(a.v_max_pu - b.v_max_pu) < BATCH_TOL
        assert np.abs(a.q_setpoint_pu - b.q_setpoint_pu).max() < BATCH_TOL


def test_a_mode_runners_outcome(cfg: SystemConfig, feeder: Feeder) -> None:
    """No records and no reference by default (no gap to the optimum); with ``reference`` a zone mode's gap is there;
    the centralised mode reports its solve time, the zone modes none (0.0, the default)."""
    static = static_injections(cfg)
    out = ModeRunner(cfg, feeder, "distributed", "lindistflow", 0.5).run_period(*static)
    assert out.history == [] and out.objective_gap_pu is None and out.solve_ms == 0.0
    gap = ModeRunner(cfg, feeder, "distributed", "lindistflow", 0.5, reference=True).run_period(*static)
    assert gap.objective_gap_pu is not None and gap.objective_gap_pu > -1e-9
    central = ModeRunner(cfg, feeder, "centralized", "lindistflow", 0.5).run_period(*static)
    assert isinstance(central.solve_ms, float) and central.solve_ms > 0.0 and central.objective_gap_pu is None


def test_a_rejection_or_a_period_that_never_closes_is_a_protocol_error(cfg: SystemConfig, feeder: Feeder,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """In one process nothing is lost, late or forged: a rejected message is an error naming topic and reason; so is
    a period whose rounds stop before it closes."""
    runner = ModeRunner(cfg, feeder, "distributed", "lindistflow", 0.5)
    zone = runner.zones[0]
    monkeypatch.setattr(zone, "on_measurement", lambda m, now=0.0: [Rejected("grid/zone_9/measurement", "odd")])
    runner._routes[topics.zone_measurement(zone.bess_node)] = [zone.on_measurement]
    with pytest.raises(ProtocolError, match=r"^in-process round rejected a message: grid/zone_9/measurement: odd$"):
        runner.run_period(*static_injections(cfg))
    idle = ModeRunner(cfg, feeder, "none", "lindistflow", 0.5)
    monkeypatch.setattr(idle.round, "begin_period", lambda: [])
    with pytest.raises(ProtocolError, match=r"^period -1 did not close: a round machine is waiting$"):
        idle.run_period(*static_injections(cfg))


def test_the_step_rule_and_the_machines_of_each_mode(cfg: SystemConfig, feeder: Feeder) -> None:
    """``step_rule``: every step setting from ``control`` (system.yaml, and a config with other values), the paper's
    rule for ``paper_exact``; a runner builds zone machines only for the zone modes and a central machine only for
    the centralised mode or a reference."""
    c = YAML["control"]
    rule = step_rule(cfg, "distributed")
    assert (rule.mode, rule.scale, rule.voltage_scale, rule.momentum_across_periods) == (
        "accelerated", c["step_scale"], c["voltage_step_scale"], c["momentum_across_periods"])
    assert (rule.paper_theta, rule.paper_eta, rule.paper_mu, rule.paper_kappa, rule.divergence_residual_pu) == (
        c["paper_step_theta"], c["paper_step_eta"], c["paper_step_mu"], c["paper_step_kappa"],
        c["divergence_residual_pu"])
    other = dataclasses.replace(cfg, control=dataclasses.replace(
        cfg.control, step_scale=0.3, voltage_step_scale=0.07, momentum_across_periods=False, paper_step_theta=0.5,
        paper_step_eta=2e-4, paper_step_mu=3e-4, paper_step_kappa=4e-4, divergence_residual_pu=2.0))
    rule = step_rule(other, "paper_exact")
    assert (rule.mode, rule.scale, rule.voltage_scale, rule.momentum_across_periods) == (
        "paper_exact", 0.3, 0.07, False)
    assert (rule.paper_theta, rule.paper_eta, rule.paper_mu, rule.paper_kappa, rule.divergence_residual_pu) == (
        0.5, 2e-4, 3e-4, 4e-4, 2.0)
    for mode in choices.STUDY_MODES:
        runner = ModeRunner(cfg, feeder, mode, "lindistflow", 0.5)
        assert runner.mode == mode
        assert len(runner.zones) == (len(BESS_NODES) if mode in choices.ZONE_MODES else 0)
        assert (runner.central is not None) == (mode == "centralized")
    assert ModeRunner(cfg, feeder, "paper_exact", "lindistflow", 0.5, reference=True).central.reference


@pytest.mark.parametrize("kernel", ["agents", "batched"])
def test_mode_runner_passes_the_number_of_periods_on(cfg: SystemConfig, feeder: Feeder, kernel: str) -> None:
    """A runner of a one-period case (``n_periods=1``) runs that period and refuses the next, with either kernel."""
    runner = mode_runner(cfg, feeder, "distributed", "lindistflow", 0.5, lambda t: static_injections(cfg),
                         n_periods=1, kernel=kernel)
    assert runner.run_period().iterations >= 1
    with pytest.raises(ProtocolError):
        runner.run_period()
