"""bess_dist_ctrl.compare from fixture bags written from in-process runs (no ROS processes)."""

from __future__ import annotations

import base64
import csv
import io
import os
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import matplotlib.figure
import numpy as np
import pytest
from bagfixtures import FixtureOptions, write_day_bag, write_static_bag
from PIL import Image
from rosbags.rosbag2 import StoragePlugin

from bess_dist_ctrl.analysis import figures
from bess_dist_ctrl.analysis.bags import BagError, read_run
from bess_dist_ctrl.analysis.compare import compare
from bess_dist_ctrl.control import inprocess as runs
from grid_sim_node.battery import advance_energy

ROOT = Path(__file__).resolve().parents[1]
DAY_PERIODS = 20
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def bags(tmp_path_factory, cfg) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    out = {}
    for mode in ("none", "distributed", "centralized"):
        out[f"static_{mode}"] = root / f"static_{mode}"
        write_static_bag(out[f"static_{mode}"], cfg, mode)
    for mode in ("centralized", "distributed"):
        out[f"day_{mode}"] = root / f"day_{mode}"
        write_day_bag(out[f"day_{mode}"], cfg, mode, DAY_PERIODS)
    return out


@pytest.fixture(scope="module")
def drawn(tmp_path_factory, bags, cfg) -> tuple[Path, list[str], dict[str, matplotlib.figure.Figure]]:
    """compare() over every fixture bag, keeping each matplotlib figure (closed, still inspectable) by key."""
    out = tmp_path_factory.mktemp("out")
    kept: dict[str, matplotlib.figure.Figure] = {}
    save = figures._save

    def keep(fig, where, key, title):
        kept[key] = fig
        return save(fig, where, key, title)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(figures, "_save", keep)
        messages = compare(list(bags.values()), out)
    return out, messages, kept


@pytest.fixture(scope="module")
def compared(drawn) -> tuple[Path, list[str]]:
    return drawn[0], drawn[1]


def read_table(out: Path) -> dict[str, dict[str, str]]:
    with (out / "table2.csv").open() as fh:
        return {row["run"]: row for row in csv.DictReader(fh)}


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-m", "bess_dist_ctrl.compare", *args], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=120)


@pytest.mark.parametrize("mode", ["none", "distributed", "centralized"])
def test_static_table_matches_in_process_study(compared, cfg, mode):
    out, _ = compared
    row = read_table(out)[f"static_{mode}"]
    study = runs.run_static(cfg, mode)
    assert row["case"] == "static"
    assert float(row["ploss_pu"]) == pytest.approx(study.loss_eq13_pu, abs=1e-9)
    if mode == "none":  # no BESS, no regulation cost: the paper's table has no Total Loss for it either
        assert row["total_loss_pu"] == row["ratio_total_over_ploss"] == ""
    else:
        assert float(row["total_loss_pu"]) == pytest.approx(study.total_cost_pu, abs=1e-9)
        assert float(row["ratio_total_over_ploss"]) == pytest.approx(study.total_cost_pu / study.loss_eq13_pu,
                                                                     abs=1e-9)
    assert int(row["iterations_max"]) == study.iterations
    delivered = float(study.p_pu.sum()) * cfg.control.period_h * cfg.base_mva
    assert float(row["bess_net_energy_mwh"]) == pytest.approx(delivered, abs=1e-12)
    capacity = cfg.bess.energy_capacity_puh
    end = advance_energy(cfg.static.soc_initial * capacity, study.p_pu, cfg.control.period_h) / capacity
    assert float(row["soc_start_min"]) == float(row["soc_start_max"]) == pytest.approx(cfg.static.soc_initial,
                                                                                        abs=1e-12)
    assert float(row["soc_end_min"]) == pytest.approx(end.min(), abs=1e-12)
    assert float(row["soc_end_max"]) == pytest.approx(end.max(), abs=1e-12)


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
    delivered = float(study.p_pu.sum()) * cfg.control.period_h * cfg.base_mva
    assert delivered != 0.0
    assert float(row["bess_net_energy_mwh"]) == pytest.approx(delivered, abs=1e-12)
    for end, soc in (("start", study.soc[0]), ("end", study.soc[-1])):
        assert float(row[f"soc_{end}_min"]) == pytest.approx(soc.min(), abs=1e-12)
        assert float(row[f"soc_{end}_max"]) == pytest.approx(soc.max(), abs=1e-12)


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


def markdown_tables(text: str) -> list[list[list[str]]]:
    """The tables of a markdown text, each as rows of cells (header first, the --- line left out)."""
    found: list[list[list[str]]] = []
    rows: list[list[str]] = []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            if not line.startswith("|---"):
                rows.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif rows:
            found.append(rows)
            rows = []
    return found


def test_table2_has_human_headers_units_and_energy(compared, cfg):
    out, _ = compared
    text = (out / "table2.md").read_text()
    assert not any(name in text for name in ("ploss_pu", "total_loss_pu", "ratio_total", "minutes_above"))
    (static, day) = [{row[0]: dict(zip(t[0], row, strict=True)) for row in t[1:]} for t in markdown_tables(text)]
    no_bess = static["static_none"]
    assert no_bess["Total Loss = Ploss + EF (p.u.)"] == no_bess["Total / Ploss (-)"] == "\u2014"
    assert float(static["static_distributed"]["Total / Ploss (-)"]) > 1.0
    study = runs.run_day(cfg, "distributed", periods=DAY_PERIODS)
    row = day["day_distributed"]
    assert f"minutes above {cfg.v_upper_pu:g} p.u." in row and f"minutes below {cfg.v_lower_pu:g} p.u." in row
    delivered = float(study.p_pu.sum()) * cfg.control.period_h * cfg.base_mva
    assert row["BESS net energy delivered (MWh)"] == f"{delivered:.3f}"
    end = study.soc[-1]
    assert end.max() - end.min() > 1e-3  # the fleet ends apart: the cell shows the range
    assert row["SoC start \u2192 end"] == f"{study.soc[0].min():.3f} \u2192 {end.min():.3f}\u2013{end.max():.3f}"
    assert row["energy lost, eq. (13) (MWh)"] == f"{study.loss_eq13_pu.sum() * cfg.base_mva / 60.0:.4f}"
    page = (out / "report.html").read_text()
    assert page.count('<table class="results">') == 2 and "Total Loss = Ploss + EF (p.u.)" in page


def _lines(ax) -> dict[str, np.ndarray]:
    return {ln.get_label(): np.asarray(ln.get_ydata(), dtype=float) for ln in ax.get_lines()}


def _legend(ax) -> list[str]:
    legend = ax.get_legend()
    return [t.get_text() for t in legend.get_texts()] if legend else []


def test_fig3_extremes_leave_out_the_slack_bus(drawn, bags):
    run = read_run(bags["static_distributed"])
    assert run.iterations is not None
    v = run.iterations.voltage_pu
    lines = _lines(drawn[2]["fig03_voltage_convergence"].axes[0])
    highest = next(y for k, y in lines.items() if k.startswith("highest"))
    lowest = next(y for k, y in lines.items() if k.startswith("lowest"))
    np.testing.assert_array_equal(highest, v[:, 1:].max(axis=1))
    np.testing.assert_array_equal(lowest, v[:, 1:].min(axis=1))
    assert not np.allclose(lowest, v.min(axis=1))  # with the slack bus the minimum would be its flat line


COINCIDING = {"fig05_node_voltages": ("static", 1), "fig07_daily_vmax": ("day", 1), "fig08_daily_vmin": ("day", 1),
              "fig09_daily_loss": ("day", 1), "fig13_energy_buffered": ("day", 2)}


@pytest.mark.parametrize("key", sorted(COINCIDING))
def test_coinciding_curves_stay_visible_with_a_difference_panel(drawn, key):
    case, panels = COINCIDING[key]
    fig = drawn[2][key]
    assert len(fig.axes) == panels + 1
    diff_ax = fig.axes[-1]
    diffs = [np.asarray(ln.get_ydata(), dtype=float) for ln in diff_ax.get_lines()
             if "distributed - centralised" in ln.get_label()]
    assert len(diffs) == panels and all("distributed - centralised" in t for t in _legend(diff_ax))
    for ax, diff in zip(fig.axes[:panels], diffs, strict=True):
        by_label = {ln.get_label().split(" ")[0]: ln for ln in ax.get_lines()}
        central, dist = by_label[f"{case}_centralized"], by_label[f"{case}_distributed"]
        look = [(ln.get_linestyle(), ln.get_marker(), ln.get_linewidth()) for ln in (central, dist)]
        assert look[0][0] != look[1][0] and look[0][1] != look[1][1] and look[0][2] > look[1][2]
        assert dist.get_zorder() > central.get_zorder()  # the narrow curve on top of the wide one
        np.testing.assert_allclose(diff, np.asarray(dist.get_ydata()) - np.asarray(central.get_ydata()),
                                   rtol=0, atol=1e-15)


def test_fig13_shows_energy_absorbed_and_released(drawn, cfg):
    fig = drawn[2]["fig13_energy_buffered"]
    absorbed, released = (_lines(ax) for ax in fig.axes[:2])
    study = runs.run_day(cfg, "distributed", periods=DAY_PERIODS)
    to_mwh = cfg.control.period_h * cfg.base_mva
    expect_in = np.cumsum(np.clip(-study.p_pu, 0, None).sum(axis=1)) * to_mwh
    expect_out = np.cumsum(np.clip(study.p_pu, 0, None).sum(axis=1)) * to_mwh
    assert expect_out[-1] > 0.0
    np.testing.assert_allclose(absorbed["day_distributed absorbed"], expect_in, atol=1e-12)
    np.testing.assert_allclose(released["day_distributed released"], expect_out, atol=1e-12)


def test_every_limit_line_is_in_a_legend(drawn, cfg):
    limits = {cfg.v_upper_pu, cfg.v_lower_pu, *(100.0 * cfg.bess.soc_min), *(100.0 * cfg.bess.soc_max)}
    checked = 0
    for fig in drawn[2].values():
        for ax in fig.axes:
            for ln in ax.get_lines():
                y = np.asarray(ln.get_ydata(), dtype=float)
                if y.size == 2 and y[0] == y[1] and any(abs(y[0] - limit) < 1e-12 for limit in limits):
                    assert ln.get_label() in _legend(ax), (fig.texts, ln.get_label())
                    checked += 1
    assert checked >= 10  # Figs 3 and 5 both limits, 7 and 8 one each, 10 and 11 the SoC limits


class _Page(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str]]] = []
        self.style = ""
        self._in_style = False

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, {k: v or "" for k, v in attrs}))
        self._in_style = tag == "style"

    def handle_endtag(self, tag):
        self._in_style = False

    def handle_data(self, data):
        if self._in_style:
            self.style += data


def test_report_is_self_contained_and_every_figure_decodes(compared):
    out, _ = compared
    page = _Page()
    page.feed((out / "report.html").read_text())
    names = {tag for tag, _ in page.tags}
    assert not names & {"script", "link", "iframe", "object", "embed", "base", "video", "audio", "source"}
    for tag, attrs in page.tags:
        for attr in ("src", "href", "srcset", "poster", "data", "action", "background"):
            if attr in attrs:
                assert attrs[attr].startswith(("data:", "#")), (tag, attr, attrs[attr][:80])
        assert "url(" not in attrs.get("style", "")
    assert page.style and "url(" not in page.style and "@import" not in page.style
    images = [attrs for tag, attrs in page.tags if tag == "img"]
    pngs = {p.stem: p for p in out.glob("fig*.png")}
    assert len(images) == len(pngs) == 13
    figure_ids = [attrs["id"] for tag, attrs in page.tags if tag == "figure"]
    for fid, attrs in zip(figure_ids, images, strict=True):
        head, _, data = attrs["src"].partition(",")
        assert head == "data:image/png;base64"
        raw = base64.b64decode(data, validate=True)
        assert raw == pngs[fid].read_bytes()
        with Image.open(io.BytesIO(raw)) as img:
            img.load()  # decodes every pixel; a truncated or corrupt PNG raises here
            assert img.format == "PNG" and img.width > 300 and img.height > 200
