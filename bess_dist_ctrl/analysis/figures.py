"""The paper's figures as PNG files, drawn from recorded runs (and the static feeder/profile data).

Each ``fig_*`` function takes the runs and the system configuration, writes one titled PNG with
units on its axes, and returns its path; it raises :class:`FigureSkipped` naming what was missing when
the runs do not carry the data the figure needs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from bess_dist_ctrl.analysis.bags import BUS_VOLTAGE, SUMMARY, RunData
from bess_msgs_py.errors import FigureSkipped
from grid_sim_node.choices import CENTRALIZED, DISTRIBUTED, NONE, PAPER_EXACT
from grid_sim_node.config import SystemConfig
from grid_sim_node.numbering import ROOT_NODE, full_index


@dataclass(frozen=True)
class Figure:
    """One written figure."""

    key: str
    title: str
    path: Path


def _save(fig: plt.Figure, out: Path, key: str, title: str) -> Figure:
    fig.suptitle(title)
    fig.tight_layout()
    path = out / f"{key}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Figure(key, title, path)


# One look per control mode, so that curves which coincide stay visible: the centralised curve wide and pale
# underneath, the distributed one narrow, dashed and marked on top of it.
MODE_STYLES: dict[str, dict[str, object]] = {
    CENTRALIZED: {"color": "tab:blue", "ls": "-", "lw": 3.2, "alpha": 0.55, "zorder": 2},
    DISTRIBUTED: {"color": "tab:orange", "ls": "--", "lw": 1.3, "marker": "o", "ms": 3.5, "mfc": "none",
                  "zorder": 3},
    PAPER_EXACT: {"color": "tab:green", "ls": "-.", "lw": 1.3, "marker": "s", "ms": 3, "mfc": "none", "zorder": 3},
    NONE: {"color": "0.35", "ls": ":", "lw": 1.6, "zorder": 1},
}
_MARKERS_PER_LINE = 25  # markers along a curve: enough to tell it apart, few enough to see the curve
DIFF_COLOR = "tab:purple"


def run_style(run: RunData, n_points: int) -> dict[str, object]:
    """Matplotlib keyword arguments of a run's curve: its mode's style, markers thinned to ~25 per curve."""
    style = dict(MODE_STYLES.get(run.mode, {"ls": "-", "lw": 1.3}))
    if "marker" in style:
        style["markevery"] = max(1, n_points // _MARKERS_PER_LINE)
    return style


def voltage_limits(ax: plt.Axes, cfg: SystemConfig, which: Sequence[str] = ("upper", "lower")) -> None:
    """The voltage band's limit lines (from the config), each labelled for the legend."""
    values = {"upper": cfg.v_upper_pu, "lower": cfg.v_lower_pu}
    for name in which:
        ax.axhline(values[name], color="r", ls=(0, (6, 3)), lw=1, label=f"{name} limit {values[name]:g} p.u.")


def _pair(runs: Sequence[RunData]) -> tuple[RunData, RunData] | None:
    """The first centralised and the first distributed run among ``runs``, if both are there."""
    central = next((r for r in runs if r.mode == CENTRALIZED), None)
    dist = next((r for r in runs if r.mode == DISTRIBUTED), None)
    return (central, dist) if central is not None and dist is not None else None


def _axes(with_difference: bool, figsize: tuple[float, float] = (9, 4), rows: int = 1
          ) -> tuple[plt.Figure, list[plt.Axes], plt.Axes | None]:
    """A figure with ``rows`` main panels and, if asked, a difference panel below them sharing the x axis."""
    n = rows + (1 if with_difference else 0)
    heights = [3] * rows + ([1.6] if with_difference else [])
    height = figsize[1] * (sum(heights) / 3.0)
    fig, axes = plt.subplots(n, 1, figsize=(figsize[0], height), sharex=True, squeeze=False,
                             gridspec_kw={"height_ratios": heights})
    flat = list(axes[:, 0])
    return fig, flat[:rows], (flat[rows] if with_difference else None)


def difference_panel(ax: plt.Axes, x: np.ndarray, diff: np.ndarray, unit: str, label: str = "",
                     ls: str = "-") -> None:
    """Distributed minus centralised on its own axis, with the largest magnitude in the legend."""
    worst = float(np.max(np.abs(diff))) if diff.size else 0.0
    name = f"{label}: " if label else ""
    ax.plot(x, diff, color=DIFF_COLOR, lw=1.2, ls=ls,
            label=f"{name}distributed - centralised (max |diff| {worst:.2g} {unit})")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_ylabel(f"difference ({unit})")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)


def _day_runs(runs: Sequence[RunData], what: str) -> list[RunData]:
    days = [r for r in runs if r.summary is not None and not r.is_static]
    if not days:
        raise FigureSkipped(f"{what}: no 24-hour run with topic {SUMMARY}")
    return days


def _minutes(run: RunData) -> np.ndarray:
    assert run.summary is not None
    return run.summary.period.astype(float) / 60.0


def _depths(parent: np.ndarray) -> np.ndarray:
    depth = np.zeros(parent.size, dtype=int)
    for i in range(parent.size):
        j = i
        while parent[j] >= 0:
            depth[i] += 1
            j = parent[j]
    return depth


def fig1_feeder(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 1: the feeder tree with the PV and BESS nodes (config/feeder_ieee37.csv, system.yaml)."""
    parent = cfg.buses.parent
    depth = _depths(parent)
    x = np.zeros(parent.size)
    children: dict[int, list[int]] = {}
    for i, p in enumerate(parent):
        children.setdefault(int(p), []).append(i)
    counter = [0.0]

    def place(i: int) -> None:  # leaves left to right, parents centred over their children
        kids = children.get(i, [])
        for k in kids:
            place(k)
        if kids:
            x[i] = np.mean([x[k] for k in kids])
        else:
            x[i] = counter[0]
            counter[0] += 1.0

    place(0)
    fig, ax = plt.subplots(figsize=(10, 6))
    for i, p in enumerate(parent):
        if p >= 0:
            ax.plot([x[p], x[i]], [-depth[p], -depth[i]], color="0.6", lw=1)
    ax.scatter(x, -depth, s=25, color="0.3", zorder=2, label="node")
    pv = np.asarray(cfg.pv_nodes) - 1
    bess = np.asarray(cfg.bess.nodes) - 1
    ax.scatter(x[pv], -depth[pv], s=110, marker="s", facecolors="none", edgecolors="orange", lw=2, label="PV", zorder=3)
    ax.scatter(x[bess], -depth[bess], s=70, marker="^", color="tab:blue", label="BESS", zorder=4)
    for i in range(parent.size):
        ax.annotate(str(i + 1), (x[i], -depth[i]), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlabel("lateral position (-)")
    ax.set_ylabel("branches from the substation (-)")
    ax.legend(loc="lower left")
    return _save(fig, out, "fig01_feeder", "Fig. 1: modified IEEE 37-node feeder with PV and BESS nodes")


def _profile(cfg: SystemConfig, out: Path, key: str, title: str, series: np.ndarray, label: str) -> Figure:
    fig, ax = plt.subplots(figsize=(8, 4))
    hours = np.arange(series.size) / 60.0
    ax.plot(hours, series)
    ax.set_xlabel("time of day (h)")
    ax.set_ylabel(label)
    ax.set_xlim(0, 24)
    ax.grid(alpha=0.3)
    return _save(fig, out, key, title)


def fig2_pv(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 2: the PV generation profile (config/profiles_1min.csv) in MW per PV unit."""
    mw = cfg.pv_fraction * cfg.pv_rating_pu * cfg.base_mva
    return _profile(cfg, out, "fig02_pv_profile", "Fig. 2: PV generation profile", mw, "PV output per unit (MW)")


def fig6_load(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 6: the feeder load profile (config/profiles_1min.csv) in MW."""
    mw = cfg.load_fraction * float(cfg.buses.p_load_peak_pu.sum()) * cfg.base_mva
    return _profile(cfg, out, "fig06_load_profile", "Fig. 6: total load profile", mw, "total active load (MW)")


def _static_distributed(runs: Sequence[RunData], what: str) -> RunData:
    cands = [r for r in runs if r.is_static and r.iterations is not None and r.iterations.iteration.size > 1]
    if not cands:
        raise FigureSkipped(f"{what}: no static run with per-iteration topic {BUS_VOLTAGE}")
    return next((r for r in cands if r.mode == "distributed"), cands[0])


def fig3_voltage_convergence(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 3: the highest and lowest voltage of the non-slack nodes over the iterations of the static case."""
    run = _static_distributed(runs, "Fig 3")
    it = run.iterations
    assert it is not None
    v = non_slack_voltages(it.nodes, it.voltage_pu)
    span = f"nodes {int(it.nodes[it.nodes != ROOT_NODE].min())}-{int(it.nodes.max())}"
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(it.iteration, v.max(axis=1), color="tab:red", label=f"highest voltage, {span}")
    ax.plot(it.iteration, v.min(axis=1), color="tab:blue", ls="--", label=f"lowest voltage, {span}")
    voltage_limits(ax, cfg)
    ax.set_xlabel("iteration (-)")
    ax.set_ylabel("voltage (p.u.)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, out, "fig03_voltage_convergence", f"Fig. 3: voltage convergence, static case ({run.name}; "
                 f"slack node {ROOT_NODE} left out)")


def non_slack_voltages(nodes: np.ndarray, voltage_pu: np.ndarray) -> np.ndarray:
    """The columns of a (iterations, nodes) voltage array that belong to nodes other than the slack bus."""
    return voltage_pu[:, np.asarray(nodes) != ROOT_NODE]


def fig4_loss_convergence(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 4: network loss over the iterations of the static case (needs a per-iteration loss block)."""
    run = _static_distributed(runs, "Fig 4")
    it = run.iterations
    assert it is not None
    if it.loss_eq13_pu is None:
        raise FigureSkipped(f"Fig 4: run {run.name}: topic {BUS_VOLTAGE} carries no per-iteration "
                                 "loss_eq13_pu block")
    fig, ax = plt.subplots(figsize=(8, 4))
    kw = cfg.base_mva * 1000.0
    ax.plot(it.iteration, it.loss_eq13_pu * kw, label="Ploss, eq. (13)")
    if it.regulation_cost_pu is not None:
        ax.plot(it.iteration, (it.loss_eq13_pu + it.regulation_cost_pu) * kw, ls="--",
                label="Total Loss (Ploss + EF)")
    ax.legend()
    ax.set_xlabel("iteration (-)")
    ax.set_ylabel("loss (kW)")
    ax.grid(alpha=0.3)
    return _save(fig, out, "fig04_loss_convergence", f"Fig. 4: loss convergence, static case ({run.name})")


def fig5_node_voltages(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 5: every node's voltage at the last iteration of the static case, per run, and the difference
    distributed - centralised where both ran."""
    static = [r for r in runs if r.is_static and r.iterations is not None]
    if not static:
        raise FigureSkipped(f"Fig 5: no static run with topic {BUS_VOLTAGE}")
    pair = _pair(static)
    fig, (ax,), diff_ax = _axes(pair is not None)
    for r in static:
        assert r.iterations is not None
        style = run_style(r, r.iterations.nodes.size)
        style.pop("markevery", None)  # a marker on every node: 37 points
        style.setdefault("marker", "s" if r.mode == CENTRALIZED else ".")  # distributed: open circles
        style.setdefault("ms", 4)
        ax.plot(r.iterations.nodes, r.iterations.voltage_pu[-1], label=r.name, **style)
    voltage_limits(ax, cfg)
    ax.set_ylabel("voltage (p.u.)")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    if pair is not None and diff_ax is not None:
        c, d = (r.iterations for r in pair)
        assert c is not None and d is not None
        difference_panel(diff_ax, d.nodes, d.voltage_pu[-1] - c.voltage_pu[-1][full_index(d.nodes)], "p.u.")
    (diff_ax or ax).set_xlabel("node number (-)")
    return _save(fig, out, "fig05_node_voltages", "Fig. 5: node voltages, static case (last iteration)")


def _common_periods(central: RunData, dist: RunData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Periods both runs recorded, and the row of each in its own summary."""
    assert central.summary is not None and dist.summary is not None
    common, ic, idist = np.intersect1d(central.summary.period, dist.summary.period, return_indices=True)
    return common, ic, idist


def _day_line(runs: Sequence[RunData], cfg: SystemConfig, out: Path, key: str, title: str, ylabel: str, unit: str,
              series: Callable[[RunData], np.ndarray], limits: Sequence[str] = ()) -> Figure:
    days = _day_runs(runs, title.split(":")[0])
    pair = _pair(days)
    fig, (ax,), diff_ax = _axes(pair is not None)
    for r in days:
        y = series(r)
        ax.plot(_minutes(r), y, label=r.name, **run_style(r, y.size))
    voltage_limits(ax, cfg, limits)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if pair is not None and diff_ax is not None:
        central, dist = pair
        common, ic, idist = _common_periods(central, dist)
        difference_panel(diff_ax, common / 60.0, series(dist)[idist] - series(central)[ic], unit)
    (diff_ax or ax).set_xlabel("time of day (h)")
    return _save(fig, out, key, title)


def fig7_vmax(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 7: the daily maximum node voltage per period."""
    return _day_line(runs, cfg, out, "fig07_daily_vmax", "Fig. 7: maximum node voltage over the day",
                     "voltage (p.u.)", "p.u.", lambda r: r.summary.v_max_pu, ("upper",))  # type: ignore[union-attr]


def fig8_vmin(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 8: the daily minimum node voltage per period."""
    return _day_line(runs, cfg, out, "fig08_daily_vmin", "Fig. 8: minimum node voltage over the day",
                     "voltage (p.u.)", "p.u.", lambda r: r.summary.v_min_pu, ("lower",))  # type: ignore[union-attr]


def fig9_loss(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 9: the network loss (eq. 13) per period over the day."""
    return _day_line(runs, cfg, out, "fig09_daily_loss", "Fig. 9: network loss over the day", "loss, eq. (13) (kW)",
                     "kW", lambda r: r.summary.loss_eq13_pu * cfg.base_mva * 1000.0)  # type: ignore[union-attr]


def _central_and_distributed(runs: Sequence[RunData], what: str) -> tuple[RunData, RunData]:
    days = _day_runs(runs, what)
    by_mode = {r.mode: r for r in days}
    if "centralized" not in by_mode or "distributed" not in by_mode:
        raise FigureSkipped(f"{what}: needs a centralized and a distributed 24-hour run (have: "
                      f"{', '.join(r.name for r in days)})")
    return by_mode["centralized"], by_mode["distributed"]


def _soc_figure(runs: Sequence[RunData], cfg: SystemConfig, out: Path, which: str) -> Figure:
    numbers = {"centralized": ("fig10_soc_centralized", "Fig. 10: BESS SoC, centralised control"),
               "distributed": ("fig11_soc_distributed", "Fig. 11: BESS SoC, distributed control"),
               "difference": ("fig12_soc_difference", "Fig. 12: SoC difference, distributed - centralised")}
    key, title = numbers[which]
    what = title.split(":")[0]
    if which == "difference":
        central, dist = _central_and_distributed(runs, what)
    else:
        found = [r for r in _day_runs(runs, what) if r.mode == which]
        if not found:
            raise FigureSkipped(f"{what}: needs a {which} 24-hour run with topic {SUMMARY}")
        central = dist = found[0]
    assert central.summary is not None and dist.summary is not None
    common, ic, idist = _common_periods(central, dist)
    fig, ax = plt.subplots(figsize=(9, 4))
    for z, node in enumerate(central.summary.bess_nodes):
        c, d = central.summary.soc[ic, z], dist.summary.soc[idist, z]
        y = {"centralized": c, "distributed": d, "difference": d - c}[which]
        ax.plot(common / 60.0, 100.0 * y, label=f"BESS node {node}")
    if which != "difference":
        for name, soc in (("upper", cfg.bess.soc_max), ("lower", cfg.bess.soc_min)):
            for value in np.unique(soc):
                ax.axhline(100.0 * value, color="r", ls=(0, (6, 3)), lw=1, label=f"SoC {name} limit {100 * value:g} %")
    ax.set_xlabel("time of day (h)")
    ax.set_ylabel("SoC difference (percentage points)" if which == "difference" else "SoC (%)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return _save(fig, out, key, title)


def fig10_soc_central(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 10: each BESS's SoC under centralised control."""
    return _soc_figure(runs, cfg, out, "centralized")


def fig11_soc_distributed(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 11: each BESS's SoC under distributed control."""
    return _soc_figure(runs, cfg, out, "distributed")


def fig12_soc_difference(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 12: the SoC difference between distributed and centralised control."""
    return _soc_figure(runs, cfg, out, "difference")


def energy_absorbed_released_mwh(run: RunData, cfg: SystemConfig) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative energy the BESS fleet absorbed (charged, P < 0) and released (discharged, P > 0), MWh,
    after each period, from the applied injections of the period summary."""
    assert run.summary is not None
    p = run.summary.p_applied_pu
    to_mwh = cfg.control.period_h * cfg.base_mva
    absorbed = np.cumsum(np.clip(-p, 0.0, None).sum(axis=1)) * to_mwh
    released = np.cumsum(np.clip(p, 0.0, None).sum(axis=1)) * to_mwh
    return absorbed, released


def fig13_energy_buffered(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> Figure:
    """Fig 13: energy buffered by the BESS fleet: cumulative energy absorbed (charged) and released
    (discharged), MWh, from p_applied; the difference distributed - centralised below."""
    days = _day_runs(runs, "Fig 13")
    pair = _pair(days)
    fig, (ax_in, ax_out), diff_ax = _axes(pair is not None, rows=2)
    for r in days:
        absorbed, released = energy_absorbed_released_mwh(r, cfg)
        ax_in.plot(_minutes(r), absorbed, label=f"{r.name} absorbed", **run_style(r, absorbed.size))
        ax_out.plot(_minutes(r), released, label=f"{r.name} released", **run_style(r, released.size))
    ax_in.set_ylabel("absorbed, cumulative (MWh)")
    ax_out.set_ylabel("released, cumulative (MWh)")
    for ax in (ax_in, ax_out):
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    if pair is not None and diff_ax is not None:
        central, dist = pair
        common, ic, idist = _common_periods(central, dist)
        (c_in, c_out), (d_in, d_out) = (energy_absorbed_released_mwh(r, cfg) for r in pair)
        difference_panel(diff_ax, common / 60.0, d_in[idist] - c_in[ic], "MWh", "absorbed")
        difference_panel(diff_ax, common / 60.0, d_out[idist] - c_out[ic], "MWh", "released", ls="--")
    (diff_ax or ax_out).set_xlabel("time of day (h)")
    return _save(fig, out, "fig13_energy_buffered",
                 "Fig. 13: energy absorbed (charging) and released (discharging) by the BESS fleet")


FIGURES: tuple[Callable[[Sequence[RunData], SystemConfig, Path], Figure], ...] = (
    fig1_feeder, fig2_pv, fig3_voltage_convergence, fig4_loss_convergence, fig5_node_voltages, fig6_load,
    fig7_vmax, fig8_vmin, fig9_loss, fig10_soc_central, fig11_soc_distributed, fig12_soc_difference,
    fig13_energy_buffered)


def make_all(runs: Sequence[RunData], cfg: SystemConfig, out: Path) -> tuple[list[Figure], list[str]]:
    """Draw every figure that the runs allow; return the figures and one message per skipped figure."""
    figures: list[Figure] = []
    skipped: list[str] = []
    for draw in FIGURES:
        try:
            figures.append(draw(runs, cfg, out))
        except FigureSkipped as why:
            skipped.append(str(why))
    return figures, skipped
