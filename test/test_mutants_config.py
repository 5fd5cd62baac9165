"""The configuration loader's rules, one by one (issue 11 item 3: mutation testing of ``grid_sim_node/config.py``).

Every check of ``load_system`` and ``retuned`` is driven past its boundary on a copy of the shipped config: the
value just outside is refused with a ConfigError naming the file, the field and what was expected (the guide's
contract for bad input), the value on the boundary is accepted. The small derived quantities (linearised Q
limit, SoC reference, period in hours, periods per day, the volt-var curve, profile resampling) are checked
against their docstrings, and ``find_config_dir`` against its documented search order.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from configfixtures import copy_config, edit_system_file

from bess_msgs_py.errors import ConfigError
from grid_sim_node import config as config_module
from grid_sim_node.config import (
    CONFIG_DIR,
    LIVE_PARAMETERS,
    SystemConfig,
    VoltVarCurve,
    find_config_dir,
    load_system,
    resample_profile,
    retuned,
    stressed_variant,
)

Edit = Callable[[dict[str, Any]], object]


def _set(path: str, value: object) -> Edit:
    """An edit that sets the dotted ``path`` of the YAML tree to ``value``."""
    *parents, leaf = path.split(".")

    def edit(tree: dict[str, Any]) -> None:
        node = tree
        for key in parents:
            node = node[int(key) if key.isdigit() else key]
        node[int(leaf) if leaf.isdigit() else leaf] = value
    return edit


def _drop(path: str) -> Edit:
    *parents, leaf = path.split(".")

    def edit(tree: dict[str, Any]) -> None:
        node = tree
        for key in parents:
            node = node[key]
        del node[int(leaf) if leaf.isdigit() else leaf]
    return edit


def _load_edited(tmp_path: Path, *edits: Edit) -> tuple[Path, SystemConfig]:
    path = copy_config(tmp_path)
    edit_system_file(path, *edits)
    return path, load_system(path)


def _refused(tmp_path: Path, edits: tuple[Edit, ...], field: str, *phrases: str, file: str = "system.yaml"
             ) -> ConfigError:
    with pytest.raises(ConfigError) as err:
        _load_edited(tmp_path, *edits)
    assert err.value.field == field, err.value
    assert err.value.file == str(tmp_path / file), err.value
    _says(err.value, *phrases)
    return err.value


def _says(err: ConfigError, first: str, *more: str) -> None:
    """What ``err`` says was expected begins with ``first`` and holds each of ``more``."""
    head = f"{err.file}: field '{err.field}': "
    text = str(err)
    assert text.startswith(head) and text[len(head):].startswith(first), (first, text)
    for phrase in more:
        assert phrase in text[len(head):], (phrase, text)


# (edits, field, phrases the message must hold): each the smallest step past one rule of load_system
REFUSED = {
    "kv_zero": ((_set("base.voltage_kv", 0),), "base.voltage_kv", "expected a positive number, got 0"),
    "mva_negative": ((_set("base.power_mva", -1.0),), "base.power_mva", "expected a positive number, got -1.0"),
    "kv_bool": ((_set("base.voltage_kv", True),), "base.voltage_kv", "expected a finite number, got True"),
    "kv_text": ((_set("base.voltage_kv", "4.8"),), "base.voltage_kv", "expected a finite number, got '4.8'"),
    "kv_nan": ((_set("base.voltage_kv", float("nan")),), "base.voltage_kv", "expected a finite number, got nan"),
    "kv_inf": ((_set("base.voltage_kv", float("inf")),), "base.voltage_kv", "expected a finite number, got inf"),
    "bus_table_missing": ((_drop("feeder.bus_table"),), "feeder.bus_table", "is missing"),
    "feeder_not_mapping": ((_set("feeder", 5),), "feeder.bus_table", "is missing"),
    "lower_zero": ((_set("voltage_limits_pu.lower", 0.0),), "voltage_limits_pu.lower",
                   "expected a positive number, got 0.0"),
    "upper_zero": ((_set("voltage_limits_pu.upper", 0.0),), "voltage_limits_pu.upper",
                   "expected a positive number, got 0.0"),
    "band_empty": ((_set("voltage_limits_pu.lower", 1.05),), "voltage_limits_pu", "expected lower < upper"),
    "bess_at_slack": ((_set("bess.nodes", [1, 10, 16, 21, 25, 27, 33]),), "bess.nodes",
                      "node 1 is the slack bus and cannot host a BESS"),
    "pv_nodes_text": ((_set("pv.nodes", "11"),), "pv.nodes", "expected a non-empty list of node numbers"),
    "pv_nodes_empty": ((_set("pv.nodes", []),), "pv.nodes", "expected a non-empty list of node numbers"),
    "pv_nodes_number": ((_set("pv.nodes", 11),), "pv.nodes", "expected a non-empty list of node numbers"),
    "pv_node_zero": ((_set("pv.nodes", [0]),), "pv.nodes", "node 0 does not exist (nodes are 1..37)"),
    "pv_node_38": ((_set("pv.nodes", [38]),), "pv.nodes", "node 38 does not exist (nodes are 1..37)"),
    "pv_node_float": ((_set("pv.nodes", [11.0]),), "pv.nodes", "node 11.0 does not exist"),
    "pv_node_bool": ((_set("pv.nodes", [True]),), "pv.nodes", "node True does not exist"),
    "pv_node_twice": ((_set("pv.nodes", [11, 12, 11]),), "pv.nodes", "lists a node twice"),
    "p_max_zero": ((_set("bess.p_max_mw", 0.0),), "bess.p_max_mw", "expected a positive number, got 0.0"),
    "s_below_p": ((_set("bess.s_max_mva", 0.19),), "bess.s_max_mva", "expected s_max_mva >= p_max_mw"),
    "soc_min_negative": ((_set("bess.soc_min", -0.01),), "bess.soc_min", "expected a number in [0.0, 1.0], got -0.01"),
    "soc_max_above_one": ((_set("bess.soc_max", 1.01),), "bess.soc_max", "expected a number in [0.0, 1.0], got 1.01"),
    "soc_range_empty": ((_set("bess.soc_min", 1.0),), "bess.soc_min", "expected soc_min < soc_max"),
    "capacity_zero": ((_set("bess.energy_capacity_mwh", 0.0),), "bess.energy_capacity_mwh",
                      "expected a positive number, got 0.0"),
    "profiles_missing": ((_drop("profiles.file"),), "profiles.file", "is missing"),
    "period_zero": ((_set("control.period_s", 0.0),), "control.period_s", "expected a positive number, got 0.0"),
    "stop_dv_zero": ((_set("control.stop_voltage_change_pu", 0.0),), "control.stop_voltage_change_pu",
                     "expected a positive number, got 0.0"),
    "stop_residual_zero": ((_set("control.stop_primal_residual_pu", 0.0),), "control.stop_primal_residual_pu",
                           "expected a positive number, got 0.0"),
    "iterations_zero": ((_set("control.max_iterations", 0),), "control.max_iterations",
                        "expected a number in [1, 100000], got 0"),
    "iterations_too_many": ((_set("control.max_iterations", 100001),), "control.max_iterations",
                            "expected a number in [1, 100000], got 100001"),
    "step_zero": ((_set("control.step_scale", 0.0),), "control.step_scale", "expected a positive number, got 0.0"),
    "voltage_step_zero": ((_set("control.voltage_step_scale", 0.0),), "control.voltage_step_scale",
                          "expected a positive number, got 0.0"),
    # (no test id may hold "momentum": the mutation campaigns' -k deselects those, the slow momentum studies)
    "flag_not_bool": ((_set("control.momentum_across_periods", 1),), "control.momentum_across_periods",
                      "expected true or false, got 1"),
    "flag_missing": ((_drop("control.momentum_across_periods"),), "control.momentum_across_periods", "is missing"),
    "paper_theta_zero": ((_set("control.paper_step_theta", 0.0),), "control.paper_step_theta",
                         "expected a positive number, got 0.0"),
    "paper_eta_zero": ((_set("control.paper_step_eta", 0.0),), "control.paper_step_eta",
                       "expected a positive number, got 0.0"),
    "paper_mu_zero": ((_set("control.paper_step_mu", 0.0),), "control.paper_step_mu",
                      "expected a positive number, got 0.0"),
    "paper_kappa_zero": ((_set("control.paper_step_kappa", 0.0),), "control.paper_step_kappa",
                         "expected a positive number, got 0.0"),
    "dual_bound_below_one": ((_set("control.dual_bound_factor", 0.99),), "control.dual_bound_factor",
                             "expected a number in [1.0, None], got 0.99"),
    "divergence_zero": ((_set("control.divergence_residual_pu", 0.0),), "control.divergence_residual_pu",
                        "expected a positive number, got 0.0"),
    "static_minute_1440": ((_set("cases.static.minute", 1440),), "cases.static.minute",
                           "expected a number in [0, 1439], got 1440"),
    "static_minute_negative": ((_set("cases.static.minute", -1),), "cases.static.minute",
                               "expected a number in [0, 1439], got -1"),
    "static_load_above_two": ((_set("cases.static.load_fraction", 2.01),), "cases.static.load_fraction",
                              "expected a number in [0.0, 2.0], got 2.01"),
    "static_pv_negative": ((_set("cases.static.pv_fraction", -0.1),), "cases.static.pv_fraction",
                           "expected a number in [0.0, 2.0], got -0.1"),
    "static_soc_below_floor": ((_set("cases.static.soc_initial", 0.05),), "cases.static.soc_initial",
                               "expected a number in [0.1, 1.0], got 0.05"),
    "day_soc_above_ceiling": ((_set("bess.soc_max", 0.5),), "cases.day.soc_initial",
                              "expected a number in [0.1, 0.5], got 0.55"),
    "source_zero": ((_set("feeder.source_voltage_pu", 0.0),), "feeder.source_voltage_pu",
                    "expected a positive number, got 0.0"),
    "pv_rating_negative": ((_set("pv.rating_mw", -0.1),), "pv.rating_mw", "expected a number in [0.0, None], got -0.1"),
    "zones_list": ((_set("zones", [[4, 5]]),), "zones", "expected a mapping from BESS node to a list of nodes"),
    "zones_one_missing": ((_drop("zones.27"),), "zones", "expected one zone per BESS node [9, 10, 16, 21, 25, 27, 33]"),
    "zone_without_its_bess": ((_set("zones.27", [26]), _set("zones.25", [1, 2, 3, 25, 27, 28])), "zones.27",
                              "expected the zone to contain its BESS node 27"),
    "node_in_two_zones": ((_set("zones.27", [27, 28]),), "zones.27", "node 28 is already in zone 25"),
    "zone_in_two_pieces": ((_set("zones.9", [4, 6, 9]), _set("zones.25", [1, 2, 3, 25, 26, 28, 5, 7, 8])),
                           "zones.9", "expected a connected set of nodes, got 2 pieces"),
    "k_negative": ((_set("cost.soc_weight_k", -0.1),), "cost.soc_weight_k",
                   "expected a number in [0.0, None], got -0.1"),
    "v_ref_low": ((_set("fallback.volt_var.v_ref_pu", 0.94),), "fallback.volt_var.v_ref_pu",
                  "expected a number in [0.95, 1.05], got 0.94"),
    "v_ref_high": ((_set("fallback.volt_var.v_ref_pu", 1.06),), "fallback.volt_var.v_ref_pu",
                   "expected a number in [0.95, 1.05], got 1.06"),
    "vv_three_points": ((_set("fallback.volt_var.v_pu", [0.92, 0.98, 1.02]),), "fallback.volt_var.v_pu",
                        "expected a list of four finite numbers, got [0.92, 0.98, 1.02]"),
    "vv_text": ((_set("fallback.volt_var.v_pu", "0.92 0.98 1.02 1.08"),), "fallback.volt_var.v_pu",
                "expected a list of four finite numbers, got '0.92 0.98 1.02 1.08'"),
    "vv_bool": ((_set("fallback.volt_var.q_fraction", [0.44, 0.0, False, -0.44]),), "fallback.volt_var.q_fraction",
                "expected a list of four finite numbers, got [0.44, 0.0, False, -0.44]"),
    "vv_text_point": ((_set("fallback.volt_var.q_fraction", [0.44, 0.0, "0", -0.44]),),
                      "fallback.volt_var.q_fraction", "expected a list of four finite numbers, got [0.44, 0.0, '0'"),
    "vv_nan": ((_set("fallback.volt_var.v_pu", [0.92, 0.98, float("nan"), 1.08]),), "fallback.volt_var.v_pu",
               "expected a list of four finite numbers, got [0.92, 0.98, nan, 1.08]"),
    "vv_v1_not_below_v2": ((_set("fallback.volt_var.v_pu", [0.98, 0.98, 1.02, 1.08]),), "fallback.volt_var.v_pu",
                           "expected V1 < V2 <= v_ref <= V3 < V4, got [0.98, 0.98, 1.02, 1.08], v_ref 1.0"),
    "vv_v2_above_v3": ((_set("fallback.volt_var.v_pu", [0.92, 1.03, 1.02, 1.08]),), "fallback.volt_var.v_pu",
                       "expected V1 < V2 <= v_ref <= V3 < V4, got [0.92, 1.03, 1.02, 1.08]"),
    "vv_v3_not_below_v4": ((_set("fallback.volt_var.v_pu", [0.92, 0.98, 1.08, 1.08]),), "fallback.volt_var.v_pu",
                           "expected V1 < V2 <= v_ref <= V3 < V4, got [0.92, 0.98, 1.08, 1.08]"),
    "vv_ref_below_v2": ((_set("fallback.volt_var.v_pu", [0.92, 1.01, 1.02, 1.08]),), "fallback.volt_var.v_pu",
                        "expected V1 < V2 <= v_ref <= V3 < V4, got [0.92, 1.01, 1.02, 1.08], v_ref 1.0"),
    "vv_ref_above_v3": ((_set("fallback.volt_var.v_pu", [0.92, 0.98, 0.99, 1.08]),), "fallback.volt_var.v_pu",
                        "expected V1 < V2 <= v_ref <= V3 < V4, got [0.92, 0.98, 0.99, 1.08], v_ref 1.0"),
    "vv_q_beyond_rating": ((_set("fallback.volt_var.q_fraction", [0.44, 0.0, 0.0, -1.01]),),
                           "fallback.volt_var.q_fraction",
                           "expected fractions of the rating in [-1, 1], got [0.44, 0.0, 0.0, -1.01]"),
    "pv_scale_zero": ((_set("cases.stressed.pv_scale", 0.0),), "cases.stressed.pv_scale",
                      "expected a positive number, got 0.0"),
    "vv_mapping": ((_set("fallback.volt_var.q_fraction", {0.5: 0, 0.0: 0, -0.5: 0, 1.0: 0}),),
                   "fallback.volt_var.q_fraction", "expected a list of four finite numbers, got {"),
    "vv_points_missing": ((_drop("fallback.volt_var.v_pu"),), "fallback.volt_var.v_pu", "is missing"),
    "bess_nodes_missing": ((_drop("bess.nodes"),), "bess.nodes", "is missing"),
    "s_max_zero": ((_set("bess.s_max_mva", 0.0),), "bess.s_max_mva", "expected a positive number, got 0.0"),
    "s_max_missing": ((_drop("bess.s_max_mva"),), "bess.s_max_mva", "is missing"),
    "zones_missing": ((_drop("zones"),), "zones", "is missing"),
    "zone_node_38": ((_set("zones.27", [27, 38]),), "zones.27", "node 38 does not exist (nodes are 1..37)"),
    "zones_uncovered": ((_set("zones.9", [4, 5, 6, 9]),), "zones",
                        "expected the zones to cover every node; not covered: [7, 8]"),
    "period_not_dividing": ((_set("control.period_s", 7.0),), "control.period_s",
                            "expected a number of seconds that divides 60 or a whole number of minutes that divides "
                            "1440, got 7"),
}


@pytest.mark.parametrize("name", REFUSED)
def test_each_rule_of_the_system_file_refuses_the_value_just_past_it(tmp_path: Path, name: str) -> None:
    edits, field, *phrases = REFUSED[name]
    _refused(tmp_path, edits, field, *phrases)


# values exactly on a boundary, and the edge cases the rules allow: accepted, and read as written
ACCEPTED = {
    "band_width_tiny": (_set("voltage_limits_pu.lower", 1.0499), lambda c: c.v_lower_pu == 1.0499),
    "s_equals_p": (_set("bess.s_max_mva", 0.2), lambda c: np.all(c.bess.q_max_pu == 0.0)),
    "soc_min_zero": (_set("bess.soc_min", 0.0), lambda c: np.all(c.bess.soc_min == 0.0)),
    "iterations_one": (_set("control.max_iterations", 1), lambda c: c.control.max_iterations == 1),
    "iterations_cap": (_set("control.max_iterations", 100000), lambda c: c.control.max_iterations == 100000),
    "dual_bound_one": (_set("control.dual_bound_factor", 1.0), lambda c: c.control.dual_bound_factor == 1.0),
    "static_minute_last": (_set("cases.static.minute", 1439), lambda c: c.static.minute == 1439),
    "static_minute_first": (_set("cases.static.minute", 0), lambda c: c.static.minute == 0),
    "static_load_two": (_set("cases.static.load_fraction", 2.0), lambda c: c.static.load_fraction == 2.0),
    "static_soc_at_floor": (_set("cases.static.soc_initial", 0.1), lambda c: c.static.soc_initial == 0.1),
    "pv_at_node_1_and_37": (_set("pv.nodes", [1, 37]), lambda c: c.pv_nodes == (1, 37)),
    "pv_rating_zero": (_set("pv.rating_mw", 0.0), lambda c: c.pv_rating_pu == 0.0),
    "k_zero": (_set("cost.soc_weight_k", 0.0), lambda c: c.soc_weight_k == 0.0),
    "integer_voltage": (_set("base.voltage_kv", 5), lambda c: c.base_kv == 5.0 and isinstance(c.base_kv, float)),
    "v_ref_edges": (_set("fallback.volt_var.v_ref_pu", 0.98),
                    lambda c: c.fallback_volt_var.v_pu == (0.92, 0.98, 1.02, 1.08)),
    "vv_v2_equals_v3": (_set("fallback.volt_var.v_pu", [0.92, 1.0, 1.0, 1.08]),
                        lambda c: c.fallback_volt_var.v_pu == (0.92, 1.0, 1.0, 1.08)),
    "vv_full_rating": (_set("fallback.volt_var.q_fraction", [1.0, 0.0, 0.0, -1.0]),
                       lambda c: c.fallback_volt_var.q_fraction == (1.0, 0.0, 0.0, -1.0)),
    "vv_integer_points": (_set("fallback.volt_var.q_fraction", [1, 0, 0, -1]),
                          lambda c: c.fallback_volt_var.q_fraction == (1.0, 0.0, 0.0, -1.0)),
    "period_whole_day": (_set("control.period_s", 86400.0), lambda c: c.periods_per_day == 1),
    "period_half_second": (_set("control.period_s", 0.5), lambda c: c.periods_per_day == len(c.pv_fraction)
                           == len(c.load_fraction) == 172800 and np.all(c.load_fraction[:120] == c.load_fraction[0])
                           and c.load_fraction[120] != c.load_fraction[119]),
    "period_one_second": (_set("control.period_s", 1.0), lambda c: len(c.pv_fraction) == 86400),
}


@pytest.mark.parametrize("name", ACCEPTED)
def test_values_on_the_boundary_of_a_rule_are_accepted_as_written(tmp_path: Path, name: str) -> None:
    edit, check = ACCEPTED[name]
    _, cfg = _load_edited(tmp_path, edit)
    assert check(cfg)


def test_the_shipped_config_in_per_unit() -> None:
    """MW, MVA and MWh of the system file on the 1 MVA base, the fleet spread over the BESS nodes, the cases,
    the profiles and the derived quantities as the docstrings define them. (Loaded here, not through the
    session fixture: mutmut attributes a call made in a fixture to the first test that set it up only.)"""
    cfg = load_system()
    tree = yaml.safe_load((CONFIG_DIR / "system.yaml").read_text())
    base = tree["base"]["power_mva"]
    bess = tree["bess"]
    assert cfg.source == CONFIG_DIR / "system.yaml"
    assert (cfg.base_kv, cfg.base_mva) == (tree["base"]["voltage_kv"], base)
    assert cfg.source_voltage_pu == tree["feeder"]["source_voltage_pu"]
    assert (cfg.v_lower_pu, cfg.v_upper_pu) == (tree["voltage_limits_pu"]["lower"], tree["voltage_limits_pu"]["upper"])
    assert cfg.pv_rating_pu == tree["pv"]["rating_mw"] / base
    k = len(bess["nodes"])
    for got, want in ((cfg.bess.p_max_pu, bess["p_max_mw"]), (cfg.bess.s_max_pu, bess["s_max_mva"]),
                      (cfg.bess.energy_capacity_puh, bess["energy_capacity_mwh"])):
        assert got.shape == (k,) and np.all(got == want / base)
    assert np.all(cfg.bess.soc_min == bess["soc_min"]) and np.all(cfg.bess.soc_max == bess["soc_max"])
    assert np.allclose(cfg.bess.q_max_pu, math.sqrt(bess["s_max_mva"] ** 2 - bess["p_max_mw"] ** 2) / base)
    assert np.all(cfg.bess.soc_reference == 0.5 * (bess["soc_min"] + bess["soc_max"]))
    assert cfg.zones == {int(n): tuple(sorted(z)) for n, z in tree["zones"].items()}
    c = tree["control"]
    assert cfg.control.period_h == c["period_s"] / 3600.0
    assert cfg.periods_per_day == cfg.control.periods_per_day == round(86400 / c["period_s"])
    assert cfg.case_periods("static") == 1 and cfg.case_periods("day") == cfg.periods_per_day
    stop = cfg.control.stop_rule
    assert (stop.voltage_change_pu, stop.primal_residual_pu, stop.max_iterations) == (
        c["stop_voltage_change_pu"], c["stop_primal_residual_pu"], c["max_iterations"])
    assert isinstance(cfg.control.max_iterations, int)
    for name in ("step_scale", "voltage_step_scale", "momentum_across_periods", "paper_step_theta", "paper_step_eta",
                 "paper_step_mu", "paper_step_kappa", "dual_bound_factor", "divergence_residual_pu"):
        assert getattr(cfg.control, name) == c[name], name
    static = tree["cases"]["static"]
    assert dataclasses.astuple(cfg.static) == (static["minute"], static["load_fraction"], static["pv_fraction"],
                                               static["soc_initial"])
    assert cfg.day_soc_initial == tree["cases"]["day"]["soc_initial"]
    assert cfg.stressed_pv_scale == tree["cases"]["stressed"]["pv_scale"]
    assert cfg.soc_weight_k == tree["cost"]["soc_weight_k"]
    vv = tree["fallback"]["volt_var"]
    assert cfg.fallback_volt_var == VoltVarCurve(tuple(vv["v_pu"]), tuple(vv["q_fraction"]))
    with open(CONFIG_DIR / tree["profiles"]["file"], newline="") as f:
        rows = list(csv.DictReader(f))
    assert np.array_equal(cfg.pv_fraction, [float(r["pv_fraction"]) for r in rows])
    assert np.array_equal(cfg.load_fraction, [float(r["load_fraction"]) for r in rows])
    assert cfg.pv_fraction.max() > 0 and not np.array_equal(cfg.pv_fraction, cfg.load_fraction)


def test_loads_are_converted_to_per_unit_on_the_base(tmp_path: Path) -> None:
    """The bus table is in MW and Mvar; halving the base doubles every per-unit load, rating and energy, not the
    impedances (the table's are per unit already)."""
    cfg = load_system()
    _, half = _load_edited(tmp_path, _set("base.power_mva", 0.5))
    assert np.allclose(half.buses.p_load_peak_pu, 2.0 * cfg.buses.p_load_peak_pu)
    assert np.allclose(half.buses.q_load_peak_pu, 2.0 * cfg.buses.q_load_peak_pu)
    assert np.all(half.buses.r_pu == cfg.buses.r_pu) and np.all(half.buses.x_pu == cfg.buses.x_pu)
    assert np.allclose(half.bess.p_max_pu, 2.0 * cfg.bess.p_max_pu)
    assert np.allclose(half.bess.s_max_pu, 2.0 * cfg.bess.s_max_pu)
    assert np.allclose(half.bess.energy_capacity_puh, 2.0 * cfg.bess.energy_capacity_puh)
    assert half.pv_rating_pu == pytest.approx(2.0 * cfg.pv_rating_pu) and half.base_mva == 0.5


def test_the_volt_var_curve_is_piecewise_linear_and_flat_outside() -> None:
    curve = VoltVarCurve((0.92, 0.98, 1.02, 1.08), (0.44, 0.0, 0.0, -0.44))
    v = np.array([0.80, 0.92, 0.95, 0.98, 1.0, 1.02, 1.05, 1.08, 1.20])
    assert np.allclose(curve.q_fraction_at(v), [0.44, 0.44, 0.22, 0.0, 0.0, 0.0, -0.22, -0.44, -0.44])


def test_profiles_are_averaged_over_whole_minutes_and_held_within_one() -> None:
    minutes = np.arange(1440.0)
    assert np.array_equal(resample_profile(minutes, 60.0), minutes)
    assert np.array_equal(resample_profile(minutes, 120.0), minutes.reshape(-1, 2).mean(axis=1))
    assert np.array_equal(resample_profile(minutes, 180.0)[:2], [1.0, 4.0])
    assert np.array_equal(resample_profile(minutes, 30.0), np.repeat(minutes, 2))
    assert np.array_equal(resample_profile(minutes, 20.0)[:4], [0.0, 0.0, 0.0, 1.0])


def test_the_stressed_variant_scales_the_pv_rating_alone(cfg: SystemConfig) -> None:
    stressed = stressed_variant(cfg)
    assert stressed.pv_rating_pu == cfg.pv_rating_pu * cfg.stressed_pv_scale
    assert dataclasses.replace(stressed, pv_rating_pu=cfg.pv_rating_pu) == cfg


def test_a_missing_or_unreadable_system_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        load_system(tmp_path / "none.yaml")
    assert err.value.field == "<file>" and err.value.file == str(tmp_path / "none.yaml")
    _says(err.value, "cannot be read as YAML: ")
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: [1, 2\n")
    with pytest.raises(ConfigError) as err:
        load_system(bad)
    assert err.value.field == "<file>" and err.value.file == str(bad)
    _says(err.value, "cannot be read as YAML: ")
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError) as err:
        load_system(bad)
    assert err.value.field == "<file>" and err.value.file == str(bad)
    _says(err.value, "expected a YAML mapping at top level")


def test_a_profile_file_that_cannot_be_read_is_refused_naming_it(tmp_path: Path) -> None:
    _refused(tmp_path, (_set("profiles.file", "none.csv"),), "profiles.file", "cannot be read", file="none.csv")


def _bus_table(tmp_path: Path, edit: Callable[[list[list[str]]], list[list[str]]]) -> ConfigError:
    path = copy_config(tmp_path)
    table = tmp_path / "feeder_ieee37.csv"
    rows = [line.split(",") for line in table.read_text().splitlines()]
    table.write_text("\n".join(",".join(r) for r in edit(rows)) + "\n")
    with pytest.raises(ConfigError) as err:
        load_system(path)
    assert err.value.file == str(table)
    return err.value


def _cell(line: int, column: str, value: str) -> Callable[[list[list[str]]], list[list[str]]]:
    def edit(rows: list[list[str]]) -> list[list[str]]:
        rows[line][rows[0].index(column)] = value
        return rows
    return edit


@pytest.mark.parametrize(("edit", "field", "phrase"), [
    (lambda rows: rows[:1], "bus_table", "has no rows"),
    (lambda rows: [[c for i, c in enumerate(r) if i != 5] for r in rows], "x_pu", "column is missing"),
    (lambda rows: [[c for i, c in enumerate(r) if i != 5] for r in rows[:2]], "x_pu", "column is missing"),
    # rows are named by their line in the file (the header is line 1): line 4 holds node 3
    (_cell(3, "r_pu", "abc"), "row 4", "expected numbers: could not convert"),
    (_cell(3, "parent_node", "1.5"), "row 4", "expected numbers: invalid literal"),
    (_cell(3, "node", "4"), "row 4.node", "expected node 3 (rows in node order)"),
    (_cell(1, "parent_node", "1"), "row 2.parent_node",
     "expected 0 for node 1 and an earlier node (1..0) otherwise, got 1"),
    (_cell(3, "parent_node", "0"), "row 4.parent_node", "expected 0 for node 1 and an earlier node (1..2)"),
    (_cell(3, "parent_node", "3"), "row 4.parent_node",
     "expected 0 for node 1 and an earlier node (1..2) otherwise, got 3"),
    (_cell(3, "parent_node", "-1"), "row 4.parent_node",
     "expected 0 for node 1 and an earlier node (1..2) otherwise, got -1"),
    (_cell(3, "p_load_peak_mw", "nan"), "row 4.p_load_peak_mw", "expected a finite number"),
    (_cell(3, "q_load_peak_mvar", "inf"), "row 4.q_load_peak_mvar", "expected a finite number"),
    (_cell(3, "x_pu", "-0.001"), "row 4.r_pu/x_pu", "expected a positive branch impedance"),
    (_cell(3, "r_pu", "0"), "row 4.r_pu/x_pu", "expected a positive branch impedance"),
    (_cell(2, "r_pu", "0"), "row 3.r_pu/x_pu", "expected a positive branch impedance"),  # node 2, the first branch
])
def test_each_rule_of_the_bus_table_names_the_row_and_the_column(tmp_path: Path, edit, field: str,
                                                                  phrase: str) -> None:
    err = _bus_table(tmp_path, edit)
    assert err.field == field, str(err)
    _says(err, phrase)


def test_a_bus_table_of_the_root_alone_is_read_and_then_hosts_no_bess(tmp_path: Path) -> None:
    """One row (the root) is a table; the BESS nodes of the system file then do not exist."""
    path = copy_config(tmp_path)
    table = tmp_path / "feeder_ieee37.csv"
    table.write_text("\n".join(table.read_text().splitlines()[:2]) + "\n")
    with pytest.raises(ConfigError) as raised:
        load_system(path)
    err = raised.value
    assert err.field == "bess.nodes" and err.file == str(path)
    _says(err, "node 9 does not exist (nodes are 1..1)")


def test_the_root_has_no_branch_and_a_missing_bus_table_is_named(tmp_path: Path, cfg: SystemConfig) -> None:
    assert cfg.buses.parent[0] == -1 and cfg.buses.r_pu[0] == 0.0 and cfg.buses.x_pu[0] == 0.0
    assert cfg.buses.ieee_bus[:2] == ("799", "701") and cfg.buses.n_nodes == 37
    _refused(tmp_path, (_set("feeder.bus_table", "none.csv"),), "bus_table", "cannot be read", file="none.csv")


def _profiles(tmp_path: Path, edit: Callable[[list[str]], list[str]]) -> ConfigError:
    path = copy_config(tmp_path)
    prof = tmp_path / "profiles_1min.csv"
    prof.write_text("\n".join(edit(prof.read_text().splitlines())) + "\n")
    with pytest.raises(ConfigError) as err:
        load_system(path)
    assert err.value.file == str(prof)
    return err.value


def test_each_rule_of_the_profile_file_names_the_column(tmp_path: Path) -> None:
    err = _profiles(tmp_path, lambda lines: [lines[0].replace("load_fraction", "load"), *lines[1:]])
    assert err.field == "load_fraction"
    _says(err, "expected a numeric column: ")
    err = _profiles(tmp_path, lambda lines: [*lines[:5], "4,x,0.5", *lines[6:]])
    assert err.field == "pv_fraction"
    _says(err, "expected a numeric column: ")
    err = _profiles(tmp_path, lambda lines: [*lines[:5], "4,0.0,-0.001", *lines[6:]])
    assert err.field == "load_fraction"
    _says(err, "expected finite values >= 0")
    err = _profiles(tmp_path, lambda lines: [*lines[:5], "4,nan,0.5", *lines[6:]])
    assert err.field == "pv_fraction"
    _says(err, "expected finite values >= 0")
    err = _profiles(tmp_path, lambda lines: [*lines, "1440,0.0,0.5"])
    assert err.field == "profiles"
    _says(err, "expected 1440 rows (1-minute resolution), got 1441")


def test_a_zero_profile_value_is_accepted(tmp_path: Path) -> None:
    path = copy_config(tmp_path)
    prof = tmp_path / "profiles_1min.csv"
    lines = prof.read_text().splitlines()
    prof.write_text("\n".join([*lines[:5], "4,0.0,0.0", *lines[6:]]) + "\n")
    assert load_system(path).load_fraction[4] == 0.0


# --- live parameters ----------------------------------------------------------------------------------------------
def test_a_retune_replaces_the_named_numbers_and_keeps_the_rest(cfg: SystemConfig) -> None:
    new = retuned(cfg, {"v_lower_pu": 0.96, "v_upper_pu": 1.04, "soc_weight_k": 3.0, "stop_voltage_change_pu": 2e-5,
                        "stop_primal_residual_pu": 2e-3, "max_iterations": 40.0})
    assert (new.v_lower_pu, new.v_upper_pu, new.soc_weight_k) == (0.96, 1.04, 3.0)
    assert new.control.stop_rule.voltage_change_pu == 2e-5 and new.control.stop_rule.primal_residual_pu == 2e-3
    assert new.control.max_iterations == 40 and isinstance(new.control.max_iterations, int)
    assert dataclasses.replace(new, v_lower_pu=cfg.v_lower_pu, v_upper_pu=cfg.v_upper_pu,
                               soc_weight_k=cfg.soc_weight_k, control=cfg.control) == cfg
    assert retuned(cfg, {}) == cfg
    one = retuned(cfg, {"max_iterations": 7})
    assert one.control == dataclasses.replace(cfg.control, max_iterations=7) and one.v_upper_pu == cfg.v_upper_pu


@pytest.mark.parametrize(("changes", "field", "phrase"), [
    ({"step_scale": 0.3}, "step_scale", "expected one of ['max_iterations', 'soc_weight_k', "
                                        "'stop_primal_residual_pu', 'stop_voltage_change_pu', 'v_lower_pu', "
                                        "'v_upper_pu']"),
    ({"v_upper_pu": 0.0}, "voltage_limits_pu.upper", "expected a positive number, got 0.0"),
    ({"v_lower_pu": -1.0}, "voltage_limits_pu.lower", "expected a positive number, got -1.0"),
    ({"soc_weight_k": -0.1}, "cost.soc_weight_k", "expected a number in [0.0, None], got -0.1"),
    ({"stop_voltage_change_pu": 0.0}, "control.stop_voltage_change_pu", "expected a positive number, got 0.0"),
    ({"stop_primal_residual_pu": float("nan")}, "control.stop_primal_residual_pu", "expected a finite number, got nan"),
    ({"max_iterations": 0}, "control.max_iterations", "expected a number in [1, 100000], got 0"),
    ({"max_iterations": 2.5}, "control.max_iterations", "expected an integer"),
    ({"v_lower_pu": 1.05}, "voltage_limits_pu", "expected lower < upper, got 1.05 and 1.05"),
    ({"v_upper_pu": 0.95}, "voltage_limits_pu", "expected lower < upper, got 0.95 and 0.95"),
])
def test_a_bad_retune_is_refused_naming_the_parameter_and_its_field(cfg: SystemConfig, changes: dict, field: str,
                                                                   phrase: str) -> None:
    with pytest.raises(ConfigError) as err:
        retuned(cfg, changes)
    assert err.value.field == field, str(err.value)
    assert err.value.file.startswith("parameter ")
    _says(err.value, phrase)


def test_every_live_parameter_is_read_from_its_field_of_the_system_file(tmp_path: Path) -> None:
    values = {"v_lower_pu": 0.94, "v_upper_pu": 1.06, "soc_weight_k": 2.5, "stop_voltage_change_pu": 3e-5,
              "stop_primal_residual_pu": 4e-3, "max_iterations": 77}
    assert set(values) == set(LIVE_PARAMETERS)
    _, cfg = _load_edited(tmp_path, *(_set(LIVE_PARAMETERS[n][0], v) for n, v in values.items()))
    assert (cfg.v_lower_pu, cfg.v_upper_pu, cfg.soc_weight_k) == (0.94, 1.06, 2.5)
    assert (cfg.control.stop_voltage_change_pu, cfg.control.stop_primal_residual_pu,
            cfg.control.max_iterations) == (3e-5, 4e-3, 77)


# --- where the config is found -------------------------------------------------------------------------------------
def _config_tree(folder: Path) -> Path:
    folder.mkdir(parents=True)
    (folder / "system.yaml").write_text("{}\n")
    return folder


def test_the_config_is_found_in_the_documented_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """1. the checkout; 2. the ROS package's share directory through the ament index; 3. sys.prefix's share; else
    the checkout path."""
    assert find_config_dir() == config_module.CHECKOUT_CONFIG_DIR  # this checkout
    monkeypatch.setattr(config_module, "CHECKOUT_CONFIG_DIR", tmp_path / "checkout" / "config")
    monkeypatch.setattr(config_module.sys, "prefix", str(tmp_path / "venv"))
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "install"))
    assert find_config_dir() == tmp_path / "checkout" / "config"  # nothing anywhere
    prefix = _config_tree(tmp_path / "venv" / "share" / "bess_dist_ctrl" / "config")
    assert find_config_dir() == prefix
    marker = tmp_path / "install" / "share" / "ament_index" / "resource_index" / "packages" / "bess_dist_ctrl"
    marker.parent.mkdir(parents=True)
    marker.write_text("")
    (tmp_path / "install" / "share" / "bess_dist_ctrl").mkdir()
    assert find_config_dir() == prefix  # the package is installed but has no config: the next candidate
    installed = _config_tree(tmp_path / "install" / "share" / "bess_dist_ctrl" / "config")
    assert find_config_dir() == installed
    checkout = _config_tree(tmp_path / "checkout" / "config")
    assert find_config_dir() == checkout
