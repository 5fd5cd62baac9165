"""The derived feeder, its numbering, and refusal of bad configuration."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from configfixtures import copy_config, edit_system_file

from grid_sim_node.config import CONFIG_DIR, ConfigError, load_system

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "feeders" / "ieee37"


def test_feeder_has_37_buses_rooted_at_799_with_775_behind_xfm1(cfg):
    assert cfg.buses.n_nodes == 37
    assert cfg.buses.ieee_bus[0] == "799"
    i775 = cfg.buses.ieee_bus.index("775")
    assert cfg.buses.ieee_bus[cfg.buses.parent[i775]] == "709"
    assert np.all(cfg.buses.parent[1:] < np.arange(1, 37))
    assert cfg.buses.p_load_peak_pu.sum() == pytest.approx(2.457)
    assert cfg.buses.q_load_peak_pu.sum() == pytest.approx(1.201)


def test_paper_placement_of_pv_and_bess(cfg):
    assert cfg.pv_nodes == (11, 12, 13, 14, 18, 19, 22, 23, 25, 29, 30, 32, 33, 35)
    assert cfg.bess.nodes == (9, 10, 16, 21, 25, 27, 33)


@pytest.mark.skipif(not SHARED.exists(), reason="shared/feeders/ieee37 not beside the checkout")
def test_derivation_script_reproduces_the_shipped_table(tmp_path):
    out = tmp_path / "feeder.csv"
    subprocess.run([sys.executable, str(CONFIG_DIR / "tools" / "derive_feeder.py"), "--source", str(SHARED),
                    "--out", str(out)], check=True, capture_output=True)
    assert out.read_text() == (CONFIG_DIR / "feeder_ieee37.csv").read_text()


def test_profiles_script_reproduces_the_shipped_profiles(tmp_path):
    out = tmp_path / "profiles.csv"
    subprocess.run([sys.executable, str(CONFIG_DIR / "tools" / "make_profiles.py"), "--out", str(out)],
                   check=True, capture_output=True)
    assert out.read_text() == (CONFIG_DIR / "profiles_1min.csv").read_text()


def test_modified_feeder_has_about_30_percent_overvoltage_in_the_static_case(cfg):
    from grid_sim_node.feeder import Feeder
    from grid_sim_node.powerflow import lindistflow
    from grid_sim_node.scenario import static_injections

    v = lindistflow(Feeder(cfg.buses), *static_injections(cfg), cfg.source_voltage_pu).voltage_pu
    assert 0.27 <= (v > 1.05).mean() <= 0.33


@pytest.mark.parametrize(("edit", "field"), [
    (lambda t: t["bess"].pop("p_max_mw"), "bess.p_max_mw"),
    (lambda t: t["pv"].__setitem__("nodes", [11, 99]), "pv.nodes"),
    (lambda t: t["bess"].__setitem__("nodes", [9, 10, 16, 21, 25, 27, 38]), "bess.nodes"),
    (lambda t: t["zones"].__setitem__(9, [4, 5, 6, 9]), "zones"),                    # 7, 8 uncovered
    (lambda t: t["zones"].__setitem__(33, [29, 30, 31, 33, 34, 35, 36, 37]), "zones"),  # 32 uncovered
    (lambda t: (t["zones"].__setitem__(9, [4, 6, 9]), t["zones"][25].extend([5, 7, 8])), "zones.9"),
    (lambda t: t["voltage_limits_pu"].__setitem__("lower", 1.1), "voltage_limits_pu"),
    (lambda t: t["control"].__setitem__("momentum_across_periods", "yes"), "control.momentum_across_periods"),
    (lambda t: t["control"].__setitem__("period_s", 7.0), "control.period_s"),    # does not divide a minute
    (lambda t: t["control"].__setitem__("period_s", 90.0), "control.period_s"),   # not whole minutes
    (lambda t: t["control"].__setitem__("period_s", 420.0), "control.period_s"),  # 7 min do not tile a day
])
def test_bad_config_is_refused_naming_the_field(tmp_path, edit, field):
    path = copy_config(tmp_path)
    edit_system_file(path, edit)
    with pytest.raises(ConfigError) as err:
        load_system(path)
    assert err.value.field.startswith(field)
    assert str(path) in str(err.value)


def _set_bus_table_cell(tmp_path: Path, line: int, column: str, value: str) -> Path:
    """Copy the config into ``tmp_path`` with one cell of the bus table replaced; return system.yaml."""
    path = copy_config(tmp_path)
    table = tmp_path / "feeder_ieee37.csv"
    lines = table.read_text().splitlines()
    col = lines[0].split(",").index(column)
    cells = lines[line].split(",")
    cells[col] = value
    lines[line] = ",".join(cells)
    table.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(("line", "column", "value"), [(5, "r_pu", "-0.001"), (5, "x_pu", "0"),
                                                        (10, "parent_node", "40")])
def test_bad_bus_table_cell_is_refused_naming_file_and_field(tmp_path, line, column, value):
    path = _set_bus_table_cell(tmp_path, line, column, value)
    with pytest.raises(ConfigError) as err:
        load_system(path)
    assert "feeder_ieee37.csv" in str(err.value) and column in err.value.field


def test_profile_of_wrong_length_is_refused(tmp_path):
    path = copy_config(tmp_path)
    prof = tmp_path / "profiles_1min.csv"
    prof.write_text("\n".join(prof.read_text().splitlines()[:-10]) + "\n")
    with pytest.raises(ConfigError) as err:
        load_system(path)
    assert "profiles_1min.csv" in str(err.value) and "1440" in str(err.value)


def test_zone_partition_is_the_derived_voronoi_partition():
    done = subprocess.run([sys.executable, str(CONFIG_DIR / "tools" / "derive_zones.py"), "--check"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.mark.parametrize("period_s", [120.0, 30.0])
def test_control_period_is_honoured_profiles_resampled_and_a_day_has_its_periods(tmp_path, cfg, period_s):
    """control.period_s = 120 makes a day of 720 two-minute periods (profiles averaged); 30 s, 2880 held ones."""
    from bess_dist_ctrl.control.inprocess import run_day
    from bess_msgs_py.protocol import stamp_s

    path = copy_config(tmp_path)
    edit_system_file(path, lambda t: t["control"].__setitem__("period_s", period_s))
    other = load_system(path)
    per_day = round(86400 / period_s)
    assert other.periods_per_day == other.case_periods("day") == per_day
    assert other.control.period_h == pytest.approx(period_s / 3600)
    assert other.pv_fraction.shape == other.load_fraction.shape == (per_day,)
    if period_s > 60:
        np.testing.assert_allclose(other.pv_fraction, cfg.pv_fraction.reshape(-1, 2).mean(axis=1))
    else:
        np.testing.assert_array_equal(other.pv_fraction[::2], cfg.pv_fraction)
        np.testing.assert_array_equal(other.pv_fraction[1::2], cfg.pv_fraction)
    assert stamp_s(3, 0, other.control.period_s) == 3 * period_s
    noon = per_day // 2
    run = run_day(other, "centralized", periods=noon + 3)
    assert run.p_pu.shape[0] == noon + 3
    # energy moves period_h per period: the SoC step of one period scales with its length
    step = np.abs(np.diff(run.soc, axis=0))[noon:].max()
    assert step <= cfg.bess.p_max_pu[0] * other.control.period_h / cfg.bess.energy_capacity_puh[0] + 1e-12
