"""bess_dist_ctrl.compare from fixture bags written from in-process runs (no ROS processes)."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bagfixtures import FixtureOptions, write_day_bag, write_static_bag
from rosbags.rosbag2 import StoragePlugin

from bess_dist_ctrl.analysis.bags import BagError, read_run
from bess_dist_ctrl.analysis.compare import compare
from bess_dist_ctrl.control import inprocess as runs

ROOT = Path(__file__).resolve().parents[1]
DAY_PERIODS = 20
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def bags(tmp_path_factory, cfg) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    out = {}
    for mode in ("none", "distributed"):
        out[f"static_{mode}"] = root / f"static_{mode}"
        write_static_bag(out[f"static_{mode}"], cfg, mode)
    for mode in ("centralized", "distributed"):
        out[f"day_{mode}"] = root / f"day_{mode}"
        write_day_bag(out[f"day_{mode}"], cfg, mode, DAY_PERIODS)
    return out


@pytest.fixture(scope="module")
def compared(tmp_path_factory, bags, cfg) -> tuple[Path, list[str]]:
    out = tmp_path_factory.mktemp("out")
    return out, compare(list(bags.values()), out)


def read_table(out: Path) -> dict[str, dict[str, str]]:
    with (out / "table2.csv").open() as fh:
        return {row["run"]: row for row in csv.DictReader(fh)}


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-m", "bess_dist_ctrl.compare", *args], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=120)


@pytest.mark.parametrize("mode", ["none", "distributed"])
def test_static_table_matches_in_process_study(compared, cfg, mode):
    out, _ = compared
    row = read_table(out)[f"static_{mode}"]
    study = runs.run_static(cfg, mode)
    assert row["case"] == "static"
    assert float(row["ploss_pu"]) == pytest.approx(study.loss_eq13_pu, abs=1e-9)
    assert float(row["total_loss_pu"]) == pytest.approx(study.total_cost_pu, abs=1e-9)
    assert float(row["ratio_total_over_ploss"]) == pytest.approx(study.total_cost_pu / study.loss_eq13_pu, abs=1e-9)
    assert int(row["iterations_max"]) == study.iterations


@pytest.mark.parametrize("mode", ["centralized", "distributed"])
def test_day_table_matches_in_process_study(compared, cfg, mode):
    out, _ = compared
    row = read_table(out)[f"day_{mode}"]
    study = runs.run_day(cfg, mode, periods=DAY_PERIODS)
    assert row["case"] == "day"
    assert float(row["energy_lost_mwh"]) == pytest.approx(study.loss_eq13_pu.sum() * cfg.base_mva / 60.0, abs=1e-9)
    assert float(row["peak_loss_pu"]) == pytest.approx(study.loss_eq13_pu.max(), abs=1e-9)
    assert float(row["minutes_above_upper"]) == float((study.v_max_pu > 1.05).sum())  # 1-minute periods
    assert float(row["minutes_below_lower"]) == float((study.v_min_pu < 0.95).sum())
    assert float(row["soc_min"]) == pytest.approx(study.soc[1:].min(), abs=1e-9)
    assert float(row["soc_max"]) == pytest.approx(study.soc[1:].max(), abs=1e-9)
    assert float(row["iterations_mean"]) == pytest.approx(study.iterations.mean(), abs=1e-9)
    assert int(row["iterations_max"]) == study.iterations.max()


def test_reader_series_match_study(bags, cfg):
    run = read_run(bags["day_distributed"])
    study = runs.run_day(cfg, "distributed", periods=DAY_PERIODS)
    assert run.summary is not None and not run.is_static
    np.testing.assert_allclose(run.summary.v_max_pu, study.v_max_pu, atol=1e-12)
    np.testing.assert_allclose(run.summary.v_min_pu, study.v_min_pu, atol=1e-12)
    np.testing.assert_allclose(run.summary.soc, study.soc[1:], atol=1e-12)
    np.testing.assert_allclose(run.battery_soc[cfg.bess.nodes[0]], study.soc[1:, 0], atol=1e-6)
    static = read_run(bags["static_distributed"])
    outcome = runs.run_static(cfg, "distributed")
    assert static.iterations is not None
    assert static.iterations.voltage_pu.shape == (outcome.iterations, cfg.buses.n_nodes)
    np.testing.assert_allclose(static.iterations.voltage_pu.max(axis=1), [h.v_max_pu for h in outcome.history])
    np.testing.assert_allclose(static.iterations.voltage_pu[-1], outcome.measurement.voltage_pu, atol=1e-12)


def test_figures_written_as_png_and_report_embeds_them(compared):
    out, messages = compared
    pngs = sorted(out.glob("fig*.png"))
    keys = {p.name.split("_")[0] for p in pngs}
    assert keys == {f"fig{i:02d}" for i in range(1, 14)}
    for png in pngs:
        assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 5000
    assert not any("Fig 4" in m for m in messages)
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == len(pngs)
    assert "static_distributed" in page and "system.yaml" in page
    rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    assert rev in page


def test_edited_bag_changes_table_and_figures(tmp_path, cfg, bags, compared):
    out, _ = compared
    edited = tmp_path / "day_distributed"
    write_day_bag(edited, cfg, "distributed", DAY_PERIODS, FixtureOptions(loss_scale=3.0))
    out2 = tmp_path / "out"
    compare([edited, bags["day_centralized"]], out2)
    before, after = read_table(out)["day_distributed"], read_table(out2)["day_distributed"]
    assert float(after["energy_lost_mwh"]) == pytest.approx(3.0 * float(before["energy_lost_mwh"]), rel=1e-12)
    assert float(after["peak_loss_pu"]) == pytest.approx(3.0 * float(before["peak_loss_pu"]), rel=1e-12)
    assert (out2 / "fig09_daily_loss.png").read_bytes() != (out / "fig09_daily_loss.png").read_bytes()


def test_block_order_namespace_and_sqlite_do_not_matter(tmp_path, cfg, compared):
    out, _ = compared
    bag = tmp_path / "static_distributed"
    write_static_bag(bag, cfg, "distributed", FixtureOptions(namespace="feeder_a", reverse_blocks=True,
                                                             storage=StoragePlugin.SQLITE3))
    out2 = tmp_path / "out"
    messages = compare([bag], out2)
    assert read_table(out2)["static_distributed"]["ploss_pu"] == read_table(out)["static_distributed"]["ploss_pu"]
    assert (out2 / "fig04_loss_convergence.png").read_bytes()[:8] == PNG_MAGIC
    assert not any("Fig 4" in m for m in messages)


def test_bag_without_per_iteration_loss_skips_fig4_with_a_message(tmp_path, cfg):
    bag = tmp_path / "static_distributed"
    write_static_bag(bag, cfg, "distributed", FixtureOptions(loss_per_iteration=False))
    messages = compare([bag], tmp_path / "out")
    assert not (tmp_path / "out" / "fig04_loss_convergence.png").exists()
    assert any("Fig 4" in m and "grid/bus_voltage" in m for m in messages)


def test_missing_topic_is_named_with_skipped_outputs(tmp_path, cfg, bags):
    bag = tmp_path / "static_centralized"
    write_static_bag(bag, cfg, "centralized", FixtureOptions(drop_topics=("grid/period_summary",)))
    result = run_cli(str(bag), str(bags["static_distributed"]), "--out", str(tmp_path / "out"))
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    line = next(ln for ln in result.stderr.splitlines() if "static_centralized" in ln)
    assert "grid/period_summary" in line and "Table 2" in line
    assert "static_centralized" not in read_table(tmp_path / "out")


@pytest.mark.parametrize("damage", ["truncate", "garbage", "absent"])
def test_corrupt_bag_gives_one_line_error(tmp_path, bags, damage):
    bag = tmp_path / "broken"
    if damage != "absent":
        shutil.copytree(bags["day_distributed"], bag)
        data = next(bag.glob("*.mcap"))
        raw = data.read_bytes()
        data.write_bytes(raw[: len(raw) // 2] if damage == "truncate" else b"\x00garbage" * 100)
    result = run_cli(str(bag), "--out", str(tmp_path / "out"))
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and str(bag) in lines[0]
    with pytest.raises(BagError):
        read_run(bag)


def test_static_run_without_bus_voltage_skips_figs_3_to_5(tmp_path, cfg):
    bag = tmp_path / "static_distributed"
    write_static_bag(bag, cfg, "distributed", FixtureOptions(drop_topics=("grid/bus_voltage",)))
    messages = compare([bag], tmp_path / "out")
    assert any("static_distributed" in m and "grid/bus_voltage" in m and "Figs 3-5" in m for m in messages)
    assert not list((tmp_path / "out").glob("fig0[345]_*.png"))
    assert "static_distributed" in read_table(tmp_path / "out")  # the table row needs only the summary
