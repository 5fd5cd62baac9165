"""Energy-honest day study (issue 11, items 5-6): what the batteries delivered, the SoC at both ends, the
substation's supply, and the balance they close with the net load and the plant's loss."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bess_dist_ctrl.studies.study import DAY_MODES, day_study
from grid_sim_node.config import retuned
from grid_sim_node.scenario import period_injections

ROOT = Path(__file__).resolve().parents[1]
BALANCE_TOL_MWH = 1e-9
PERIODS = {"lindistflow": 90, "distflow": 20}  # the first periods of the day (night: the batteries discharge)


def _net_load_mwh(cfg, periods: int) -> float:
    """Load minus PV over the first ``periods``, from the config's profiles (no BESS)."""
    return float(sum(-period_injections(cfg, t)[0].sum() for t in range(periods))) * cfg.control.period_h * cfg.base_mva


@pytest.mark.parametrize("plant", list(PERIODS))
def test_day_energies_close_the_balance_and_match_the_soc(cfg, plant):
    periods = PERIODS[plant]
    summary = day_study(cfg, plant, progress=False, periods=periods)
    capacity_mwh = cfg.bess.energy_capacity_puh * cfg.base_mva
    net_load = _net_load_mwh(cfg, periods)
    for name in DAY_MODES:
        e = summary[name]
        soc_start, soc_end = np.array(e["soc_start"]), np.array(e["soc_end"])
        np.testing.assert_allclose(soc_start, cfg.day_soc_initial, rtol=0, atol=1e-15)
        by_bess = np.array(e["bess_net_energy_by_bess_mwh"])
        # Coulomb counting: what a battery delivered is what its SoC lost
        np.testing.assert_allclose(by_bess, (soc_start - soc_end) * capacity_mwh, rtol=0, atol=BALANCE_TOL_MWH)
        assert abs(e["bess_net_energy_mwh"] - by_bess.sum()) < BALANCE_TOL_MWH
        # substation + BESS = net load + the real-power loss of the plant model in use
        balance = e["substation_energy_mwh"] + e["bess_net_energy_mwh"] - net_load - e["energy_loss_physical_mwh"]
        assert abs(balance) < BALANCE_TOL_MWH, (name, balance)
    assert summary["no_bess"]["bess_net_energy_mwh"] == 0.0
    assert summary["centralized"]["bess_net_energy_mwh"] > 0.0  # at night the batteries deliver energy


def test_day_json_from_the_command_line_carries_the_energy_fields(cfg):
    done = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.study", "day", "--json", "--quiet", "--periods", "5"],
                          cwd=ROOT, capture_output=True, text=True, check=True)
    out = json.loads(done.stdout)
    assert out["periods"] == 5 and out["variant"] == "config"
    for name in DAY_MODES:
        e = out[name]
        assert {"energy_loss_eq13_mwh", "energy_loss_physical_mwh", "bess_net_energy_mwh", "substation_energy_mwh",
                "soc_start", "soc_end", "bess_net_energy_by_bess_mwh"} <= set(e)
        assert len(e["soc_start"]) == len(e["soc_end"]) == len(e["bess_net_energy_by_bess_mwh"]) == len(cfg.bess.nodes)


def test_stressed_static_study_holds_the_upper_limit(cfg):
    """Item 0 in the studies: without control the stressed noon is far above the band, both controllers hold it."""
    done = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.study", "static", "--variant", "stressed",
                           "--json"],
                          cwd=ROOT, capture_output=True, text=True, check=True)
    out = json.loads(done.stdout)
    assert out["variant"] == "stressed"
    assert out["no_control"]["vmax_pu"] > cfg.v_upper_pu
    assert abs(out["centralized"]["vmax_pu"] - cfg.v_upper_pu) < 1e-9  # binding, not merely below
    assert abs(out["distributed"]["vmax_pu"] - cfg.v_upper_pu) < 10 * cfg.control.stop_voltage_change_pu
    assert out["distributed"]["max_setpoint_gap_pu"] < 10 * cfg.control.stop_primal_residual_pu


def test_k_sweep_trades_loss_for_terminal_energy(cfg):
    """The SoC weight K moves the day from a full discharge (the config's K: every battery ends at its
    floor) to nearly equal terminal energy (a large K holds the SoC at its reference, here the start):
    the batteries deliver less, end nearer the start and the loss rises towards the no-BESS day."""
    from bess_dist_ctrl.studies.study import k_sweep_study

    out = k_sweep_study(cfg, "lindistflow", [cfg.soc_weight_k, 30.0, 3000.0])
    rows = out["k_sweep"]
    start = np.array(rows[0]["soc_start"])
    energy = [r["bess_net_energy_mwh"] for r in rows]
    end_gap = [float(np.abs(np.array(r["soc_end"]) - start).max()) for r in rows]
    loss = [r["energy_loss_physical_mwh"] for r in rows]
    assert energy[0] > energy[1] > energy[2] and end_gap[0] > end_gap[1] > end_gap[2]
    assert np.allclose(rows[0]["soc_end"], cfg.bess.soc_min)  # the config's K: every battery empties
    assert abs(energy[2]) < 0.05 and end_gap[2] < 0.01  # about equal terminal energy
    assert loss[0] < loss[1] < loss[2] < out["no_bess"]["energy_loss_physical_mwh"]
    for r in rows:
        assert r["overvoltage_minutes"] == 0.0 and r["undervoltage_minutes"] == 0.0


def test_k_sweep_refuses_a_negative_weight():
    done = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.study", "day", "--k-sweep", "0.6", "-1", "--json"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "cost.soc_weight_k" in done.stderr, done.stderr


def test_an_end_of_day_target_returns_the_batteries_and_keeps_most_of_the_saving(cfg):
    """The K schedule (--soc-target): the system file's K until the hour, then rising to the final K at midnight.
    Centralised day: the batteries end near their reference SoC (about equal terminal energy, as the constant
    K = 3000 of the sweep), yet the loss falls well below what that constant K leaves, because they may still
    cycle during the day; the band holds."""
    from bess_dist_ctrl.control.inprocess import run_day
    from bess_dist_ctrl.studies.study import _day_entry, end_of_day_weights
    from grid_sim_node.choices import CENTRALIZED, NONE

    weights = end_of_day_weights(cfg, 18.0, 3000.0)
    first = round(18 * 3600 / cfg.control.period_s)
    assert weights(first - 1) == cfg.soc_weight_k and weights(cfg.periods_per_day - 1) == 3000.0
    assert weights(first) < weights(first + 60) < 3000.0
    target = _day_entry(cfg, run_day(cfg, CENTRALIZED, soc_weight_k=weights))
    constant = _day_entry(cfg, run_day(retuned(cfg, {"soc_weight_k": 3000.0}), CENTRALIZED))
    no_bess = _day_entry(cfg, run_day(cfg, NONE))
    reference = cfg.bess.soc_reference
    assert np.abs(np.array(target["soc_end"]) - reference).max() < 0.01
    assert abs(target["bess_net_energy_mwh"]) < 0.05
    assert target["energy_loss_eq13_mwh"] < 0.6 * constant["energy_loss_eq13_mwh"]
    assert constant["energy_loss_eq13_mwh"] < no_bess["energy_loss_eq13_mwh"]
    assert target["overvoltage_minutes"] == 0.0 and target["undervoltage_minutes"] == 0.0


def test_the_distributed_controller_follows_a_live_k_schedule(cfg):
    """K changed on every node between periods: the distributed day equals the centralised one to the stop rule."""
    from bess_dist_ctrl.control.inprocess import run_day
    from grid_sim_node.choices import CENTRALIZED, DISTRIBUTED

    periods = 30

    def weights(t: int) -> float:
        return cfg.soc_weight_k if t < 10 else 1000.0

    central = run_day(cfg, CENTRALIZED, periods=periods, soc_weight_k=weights)
    dist = run_day(cfg, DISTRIBUTED, periods=periods, soc_weight_k=weights)
    unscheduled = run_day(cfg, CENTRALIZED, periods=periods)
    assert np.abs(central.soc[-1] - unscheduled.soc[-1]).max() > 1e-4  # the schedule changes the day
    assert np.abs(dist.soc - central.soc).max() < 1e-4
    assert np.abs(dist.p_pu - central.p_pu).max() < 10 * cfg.control.stop_primal_residual_pu


def test_the_end_of_day_target_refuses_bad_input():
    for args, named in ((["day", "--soc-target", "25", "3000"], "--soc-target"),
                        (["day", "--soc-target", "18", "-1"], "cost.soc_weight_k"),
                        (["static", "--soc-target", "18", "3000"], "--soc-target"),
                        (["day", "--soc-target", "18", "3000", "--kernel", "batched"], "kernel")):
        done = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.study", *args, "--json", "--quiet"],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and named in done.stderr, (args, done.stderr)
