"""The study entry point prints one JSON object with the documented fields."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STATIC_KEYS = {"loss_eq13_pu", "loss_physical_pu", "loss_distflow_pu", "total_cost_pu", "ratio", "vmax_pu", "vmin_pu",
               "violation_fraction"}


def _run(*args: str) -> dict:
    done = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.study", *args], cwd=ROOT, capture_output=True,
                          text=True, check=True)
    return json.loads(done.stdout)


def test_without_json_the_study_prints_a_line_of_figures_per_mode():
    done = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.study", "static"], cwd=ROOT, capture_output=True,
                          text=True, check=True)
    lines = done.stdout.splitlines()
    assert any(ln.startswith("centralized: ") and "loss_eq13_pu=" in ln for ln in lines), done.stdout
    assert not done.stdout.lstrip().startswith("{")


def test_static_json_has_every_field_and_the_paper_shape(tmp_path):
    out = _run("static", "--json", "--out", str(tmp_path))
    for name in ("no_control", "centralized", "distributed", "paper_exact"):
        assert STATIC_KEYS <= set(out[name]), name
    assert {"iterations", "max_setpoint_gap_pu"} <= set(out["distributed"]) & set(out["paper_exact"])
    assert "solve_ms" in out["centralized"]
    assert 0.27 <= out["no_control"]["violation_fraction"] <= 0.33
    assert out["centralized"]["violation_fraction"] == 0.0
    assert out["centralized"]["loss_eq13_pu"] < 0.5 * out["no_control"]["loss_eq13_pu"]
    assert out["distributed"]["max_setpoint_gap_pu"] <= 1e-3
    lines = (tmp_path / "static_distributed_iterations.csv").read_text().splitlines()
    assert len(lines) == out["distributed"]["iterations"] + 1


def test_static_on_the_nonlinear_plant_reports_its_own_voltages():
    lin = _run("static", "--json")
    non = _run("static", "--json", "--plant", "distflow")
    assert non["plant"] == "distflow"
    assert non["no_control"]["vmax_pu"] != lin["no_control"]["vmax_pu"]
    assert abs(non["no_control"]["loss_distflow_pu"] - lin["no_control"]["loss_distflow_pu"]) < 1e-12
    # on the DistFlow plant its own loss is the DistFlow loss; on LinDistFlow it is that of the linear flows
    assert abs(non["no_control"]["loss_physical_pu"] - non["no_control"]["loss_distflow_pu"]) < 1e-12
    assert abs(lin["no_control"]["loss_physical_pu"] - lin["no_control"]["loss_distflow_pu"]) > 1e-4


def test_bad_config_path_gives_a_clear_error(tmp_path):
    bad = tmp_path / "system.yaml"
    bad.write_text("base: {voltage_kv: 4.8}\n")
    done = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.study", "static", "--config", str(bad)], cwd=ROOT,
                          capture_output=True, text=True)
    assert done.returncode == 2
    assert "base.power_mva" in done.stderr and "Traceback" not in done.stderr
