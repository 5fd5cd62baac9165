"""Load and validate the system configuration (``config/system.yaml`` and the files it names).

Everything numeric about the modelled system comes from here, loaded and checked once. Bad input
raises :class:`ConfigError` naming the file, the field and what was expected.
"""

from __future__ import annotations

import csv
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from bess_msgs_py.errors import ConfigError
from bess_msgs_py.protocol import StopRule

ROS_PACKAGE = "bess_dist_ctrl"  # the ament package (package.xml) that installs config/ as share/<it>/config/
CHECKOUT_CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"  # beside the Python packages: a checkout


def find_config_dir() -> Path:
    """The folder of ``system.yaml`` and the nodes' parameter files (``ros/``), in this order:

    1. ``config/`` beside the Python packages: a checkout or a ``pip install -e .``, so editing the
       repository's config takes effect;
    2. ``share/bess_dist_ctrl/config`` of the ROS package found through ``ament_index_python``
       (``AMENT_PREFIX_PATH``, as ``ros2 run`` finds it): a colcon install tree, no checkout needed;
    3. ``<sys.prefix>/share/bess_dist_ctrl/config``: a plain ``pip install .`` (setup.py's data files).

    If none holds a ``system.yaml``, the checkout path (loading it then fails naming that path).
    """
    if (CHECKOUT_CONFIG_DIR / "system.yaml").is_file():
        return CHECKOUT_CONFIG_DIR
    candidates: list[Path] = []
    try:
        from ament_index_python.packages import get_package_share_directory
    except ImportError:  # pip users without ROS
        pass
    else:
        try:
            candidates.append(Path(get_package_share_directory(ROS_PACKAGE)) / "config")
        except (LookupError, OSError):  # not in the index, or AMENT_PREFIX_PATH unset
            pass
    candidates.append(Path(sys.prefix) / "share" / ROS_PACKAGE / "config")
    for folder in candidates:
        if (folder / "system.yaml").is_file():
            return folder
    return CHECKOUT_CONFIG_DIR


CONFIG_DIR = find_config_dir()
DEFAULT_SYSTEM_FILE = CONFIG_DIR / "system.yaml"
MINUTES_PER_DAY = 1440  # rows of the profile file: one per minute
SECONDS_PER_DAY = 86400.0
BUS_TABLE_COLUMNS = ("node", "ieee_bus", "parent_node", "r_pu", "x_pu", "p_load_peak_mw", "q_load_peak_mvar")


@dataclass(frozen=True)
class BusTable:
    """The feeder as data: node numbers 1..n, node 1 the root; every other node has one parent branch."""

    ieee_bus: tuple[str, ...]
    parent: np.ndarray  # (n,) 0-based parent index, -1 for the root
    r_pu: np.ndarray  # (n,) resistance of the branch feeding each node (0 at the root)
    x_pu: np.ndarray  # (n,) reactance of the branch feeding each node
    p_load_peak_pu: np.ndarray  # (n,) active load at 100 % of peak
    q_load_peak_pu: np.ndarray  # (n,) reactive load at 100 % of peak

    @property
    def n_nodes(self) -> int:
        return len(self.ieee_bus)


@dataclass(frozen=True)
class BessSpec:
    """Ratings of the BESS fleet, per unit on the system base (energy in p.u.-hours)."""

    nodes: tuple[int, ...]  # 1-based node numbers
    p_max_pu: np.ndarray
    s_max_pu: np.ndarray
    energy_capacity_puh: np.ndarray
    soc_min: np.ndarray
    soc_max: np.ndarray

    @property
    def q_max_pu(self) -> np.ndarray:
        """Linearised reactive limit of the paper (sec. 3.3): sqrt(S^2 - P_max^2)."""
        return np.sqrt(self.s_max_pu**2 - self.p_max_pu**2)

    @property
    def soc_reference(self) -> np.ndarray:
        """Eq. (4): the SoC median the regulation term pulls towards."""
        return 0.5 * (self.soc_min + self.soc_max)


@dataclass(frozen=True)
class StaticCase:
    minute: int
    load_fraction: float
    pv_fraction: float
    soc_initial: float


@dataclass(frozen=True)
class ControlSettings:
    period_s: float
    stop_voltage_change_pu: float
    stop_primal_residual_pu: float
    max_iterations: int
    step_scale: float
    voltage_step_scale: float
    momentum_across_periods: bool
    local_step: bool
    paper_step_theta: float
    paper_step_eta: float
    paper_step_mu: float
    paper_step_kappa: float
    dual_bound_factor: float
    divergence_residual_pu: float

    @property
    def period_h(self) -> float:
        """The control period in hours."""
        return self.period_s / 3600.0

    @property
    def periods_per_day(self) -> int:
        """Control periods in 24 hours (``period_s`` divides a day; checked at load)."""
        return round(SECONDS_PER_DAY / self.period_s)

    @property
    def stop_rule(self) -> StopRule:
        """When a period's iteration ends (the one copy of the rule, :class:`StopRule`)."""
        return StopRule(self.stop_voltage_change_pu, self.stop_primal_residual_pu, self.max_iterations)


@dataclass(frozen=True)
class VoltVarCurve:
    """Piecewise-linear Q(V) through four points, constant outside them (IEEE 1547-2018 volt-var)."""

    v_pu: tuple[float, float, float, float]  # V1 < V2 <= V3 < V4
    q_fraction: tuple[float, float, float, float]  # Q at V1..V4, fraction of the apparent-power rating

    def q_fraction_at(self, voltage_pu: np.ndarray | float) -> np.ndarray:
        """Q (fraction of the apparent-power rating, injection positive) at each voltage."""
        return np.interp(voltage_pu, self.v_pu, self.q_fraction)


@dataclass(frozen=True)
class SystemConfig:
    """The whole modelled system, validated."""

    source: Path
    base_kv: float
    base_mva: float
    buses: BusTable
    source_voltage_pu: float
    v_lower_pu: float
    v_upper_pu: float
    pv_nodes: tuple[int, ...]
    pv_rating_pu: float
    bess: BessSpec
    zones: dict[int, tuple[int, ...]]  # BESS node -> nodes of its zone (1-based)
    soc_weight_k: float
    control: ControlSettings
    pv_fraction: np.ndarray  # (periods_per_day,) PV output per control period, fraction of rating
    load_fraction: np.ndarray  # (periods_per_day,) load per control period, fraction of peak
    static: StaticCase
    day_soc_initial: float
    fallback_volt_var: VoltVarCurve
    stressed_pv_scale: float  # cases.stressed.pv_scale: PV output multiplier of the stressed variant (issue 11)

    @property
    def periods_per_day(self) -> int:
        """Control periods of the 24-hour case."""
        return self.control.periods_per_day

    def case_periods(self, case: str) -> int:
        """Control periods of a case: 1 for the static case, a day's worth for the day."""
        return 1 if case == "static" else self.periods_per_day


def _get(tree: Mapping[str, Any], path: str, file: Path) -> Any:
    node: Any = tree
    for key in path.split("."):
        if not isinstance(node, Mapping) or key not in node:
            raise ConfigError(file, path, "is missing")
        node = node[key]
    return node


def _number(tree: Mapping[str, Any], path: str, file: Path, *, positive: bool = False,
            low: float | None = None, high: float | None = None) -> float:
    value = _get(tree, path, file)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(file, path, f"expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(file, path, f"expected a positive number, got {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ConfigError(file, path, f"expected a number in [{low}, {high}], got {value!r}")
    return float(value)


def _flag(tree: Mapping[str, Any], path: str, file: Path) -> bool:
    value = _get(tree, path, file)
    if not isinstance(value, bool):
        raise ConfigError(file, path, f"expected true or false, got {value!r}")
    return value


def _node_list(tree: Mapping[str, Any], path: str, file: Path, n_nodes: int) -> tuple[int, ...]:
    return _check_node_list(_get(tree, path, file), path, file, n_nodes)


def _check_node_list(value: Any, path: str, file: Path, n_nodes: int) -> tuple[int, ...]:
    if not isinstance(value, Sequence) or isinstance(value, str) or not value:
        raise ConfigError(file, path, "expected a non-empty list of node numbers")
    for node in value:
        if isinstance(node, bool) or not isinstance(node, int) or not 1 <= node <= n_nodes:
            raise ConfigError(file, path, f"node {node!r} does not exist (nodes are 1..{n_nodes})")
    if len(set(value)) != len(value):
        raise ConfigError(file, path, "lists a node twice")
    return tuple(value)


def load_bus_table(file: Path) -> BusTable:
    """Read and check the bus table: numbering 1..n, parents numbered before children, impedances >= 0."""
    try:
        with open(file, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as err:
        raise ConfigError(file, "bus_table", f"cannot be read: {err}") from err
    if not rows:
        raise ConfigError(file, "bus_table", "has no rows")
    missing = [c for c in BUS_TABLE_COLUMNS if c not in rows[0]]
    if missing:
        raise ConfigError(file, missing[0], "column is missing")
    n = len(rows)
    parent = np.empty(n, dtype=np.int64)
    values = {c: np.empty(n) for c in ("r_pu", "x_pu", "p_load_peak_mw", "q_load_peak_mvar")}
    for i, row in enumerate(rows):
        where = f"row {i + 2}"
        try:
            node = int(row["node"])
            par = int(row["parent_node"])
            for c in values:
                values[c][i] = float(row[c])
        except (TypeError, ValueError) as err:
            raise ConfigError(file, f"{where}", f"expected numbers: {err}") from err
        if node != i + 1:
            raise ConfigError(file, f"{where}.node", f"expected node {i + 1} (rows in node order)")
        if (i == 0) != (par == 0) or not 0 <= par <= i:
            raise ConfigError(file, f"{where}.parent_node",
                              f"expected 0 for node 1 and an earlier node (1..{i}) otherwise, got {par}")
        parent[i] = par - 1
        for c in values:
            if not math.isfinite(values[c][i]):
                raise ConfigError(file, f"{where}.{c}", "expected a finite number")
        if i > 0 and (values["r_pu"][i] <= 0 or values["x_pu"][i] <= 0):
            raise ConfigError(file, f"{where}.r_pu/x_pu", "expected a positive branch impedance")
    return BusTable(
        ieee_bus=tuple(r["ieee_bus"] for r in rows),
        parent=parent,
        r_pu=values["r_pu"],
        x_pu=values["x_pu"],
        p_load_peak_pu=values["p_load_peak_mw"],
        q_load_peak_pu=values["q_load_peak_mvar"],
    )


def _load_profiles(file: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        with open(file, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as err:
        raise ConfigError(file, "profiles.file", f"cannot be read: {err}") from err
    if len(rows) != MINUTES_PER_DAY:
        raise ConfigError(file, "profiles", f"expected {MINUTES_PER_DAY} rows (1-minute resolution), got {len(rows)}")
    out = []
    for column in ("pv_fraction", "load_fraction"):
        try:
            data = np.array([float(r[column]) for r in rows])
        except (KeyError, TypeError, ValueError) as err:
            raise ConfigError(file, column, f"expected a numeric column: {err}") from err
        if not np.all(np.isfinite(data)) or data.min() < 0:
            raise ConfigError(file, column, "expected finite values >= 0")
        out.append(data)
    return out[0], out[1]


def _volt_var(tree: Mapping[str, Any], file: Path) -> VoltVarCurve:
    base = "fallback.volt_var."
    v_ref = _number(tree, base + "v_ref_pu", file, low=0.95, high=1.05)
    points = []
    for key in ("v_pu", "q_fraction"):
        value = _get(tree, base + key, file)
        if (not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 4
                or any(isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) for x in value)):
            raise ConfigError(file, base + key, f"expected a list of four finite numbers, got {value!r}")
        points.append(tuple(float(x) for x in value))
    v, q = points
    if not (v[0] < v[1] <= v[2] < v[3]) or not v[1] <= v_ref <= v[2]:
        raise ConfigError(file, base + "v_pu", f"expected V1 < V2 <= v_ref <= V3 < V4, got {list(v)}, v_ref {v_ref}")
    if any(abs(x) > 1.0 for x in q):
        raise ConfigError(file, base + "q_fraction", f"expected fractions of the rating in [-1, 1], got {list(q)}")
    return VoltVarCurve(v, q)


def resample_profile(per_minute: np.ndarray, period_s: float) -> np.ndarray:
    """A 1-minute profile (one value per minute of the day) at control periods of ``period_s``.

    Periods of whole minutes take the mean of their minutes; a period that divides a minute holds
    that minute's value (the profile has no finer information). ``period_s = 60`` returns the
    profile unchanged.
    """
    if period_s >= 60.0:
        per = round(period_s / 60.0)
        return per_minute.reshape(-1, per).mean(axis=1)
    per = round(60.0 / period_s)
    return np.repeat(per_minute, per)


def _check_period(period_s: float, file: Path) -> float:
    """The control period must tile the day and the 1-minute profile (whole minutes, or a divisor of one)."""
    minutes = period_s / 60.0
    whole = period_s >= 60.0 and abs(minutes - round(minutes)) < 1e-9 and MINUTES_PER_DAY % round(minutes) == 0
    divisor = period_s < 60.0 and abs(60.0 / period_s - round(60.0 / period_s)) < 1e-9
    if not (whole or divisor):
        raise ConfigError(file, "control.period_s", "expected a number of seconds that divides 60 or a whole number "
                          f"of minutes that divides 1440, got {period_s:g}")
    return period_s


def _check_zones(raw: Any, file: Path, parent: np.ndarray, bess_nodes: tuple[int, ...]) -> dict[int, tuple[int, ...]]:
    n = len(parent)
    if not isinstance(raw, Mapping):
        raise ConfigError(file, "zones", "expected a mapping from BESS node to a list of nodes")
    if sorted(int(k) for k in raw) != sorted(bess_nodes):
        raise ConfigError(file, "zones", f"expected one zone per BESS node {list(bess_nodes)}, got {sorted(raw)}")
    owner = np.full(n, -1)
    zones: dict[int, tuple[int, ...]] = {}
    for key in raw:
        bess_node = int(key)
        field = f"zones.{bess_node}"
        nodes = _check_node_list(raw[key], field, file, n)
        if bess_node not in nodes:
            raise ConfigError(file, field, f"expected the zone to contain its BESS node {bess_node}")
        for node in nodes:
            if owner[node - 1] >= 0:
                raise ConfigError(file, field, f"node {node} is already in zone {owner[node - 1]}")
            owner[node - 1] = bess_node
        # connected on the tree: every node but one has its parent inside the zone
        inside = set(nodes)
        tops = [v for v in nodes if parent[v - 1] < 0 or (parent[v - 1] + 1) not in inside]
        if len(tops) != 1:
            raise ConfigError(file, field, f"expected a connected set of nodes, got {len(tops)} pieces (tops {tops})")
        zones[bess_node] = tuple(sorted(nodes))
    uncovered = [i + 1 for i in range(n) if owner[i] < 0]
    if uncovered:
        raise ConfigError(file, "zones", f"expected the zones to cover every node; not covered: {uncovered}")
    return zones


# The numbers an operator may retune while a feeder runs (node parameters of the same name; NaN = as in the
# system file): parameter name -> (field of system.yaml it overrides, how it is checked there)
LIVE_PARAMETERS: dict[str, tuple[str, dict[str, Any]]] = {
    "v_lower_pu": ("voltage_limits_pu.lower", {"positive": True}),
    "v_upper_pu": ("voltage_limits_pu.upper", {"positive": True}),
    "soc_weight_k": ("cost.soc_weight_k", {"low": 0.0}),
    "stop_voltage_change_pu": ("control.stop_voltage_change_pu", {"positive": True}),
    "stop_primal_residual_pu": ("control.stop_primal_residual_pu", {"positive": True}),
    "max_iterations": ("control.max_iterations", {"low": 1, "high": 100000}),
}


def retuned(cfg: SystemConfig, changes: Mapping[str, object]) -> SystemConfig:
    """``cfg`` with the live parameters in ``changes`` (names of :data:`LIVE_PARAMETERS`) replaced, each
    checked by the same rule as in the system file; ConfigError naming the parameter and the field if not."""
    values: dict[str, float] = {}
    for name, value in changes.items():
        if name not in LIVE_PARAMETERS:
            raise ConfigError(f"parameter {name}", name, f"expected one of {sorted(LIVE_PARAMETERS)}")
        path, rule = LIVE_PARAMETERS[name]
        tree: dict[str, Any] = {}
        node = tree
        *parents, leaf = path.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
        values[name] = _number(tree, path, Path(f"parameter {name}"), **rule)
    if "max_iterations" in values and values["max_iterations"] != int(values["max_iterations"]):
        raise ConfigError("parameter max_iterations", "control.max_iterations", "expected an integer")
    lower, upper = values.get("v_lower_pu", cfg.v_lower_pu), values.get("v_upper_pu", cfg.v_upper_pu)
    if lower >= upper:
        raise ConfigError("parameter v_lower_pu/v_upper_pu", "voltage_limits_pu",
                          f"expected lower < upper, got {lower} and {upper}")
    control = cfg.control
    for name in ("stop_voltage_change_pu", "stop_primal_residual_pu", "max_iterations"):
        if name in values:
            control = replace(control, **{name: int(values[name]) if name == "max_iterations" else values[name]})
    return replace(cfg, v_lower_pu=lower, v_upper_pu=upper,
                   soc_weight_k=values.get("soc_weight_k", cfg.soc_weight_k), control=control)


def _live(tree: Mapping[str, Any], name: str, file: Path) -> float:
    """A live-tunable field read from the system file, by the rule of :data:`LIVE_PARAMETERS`."""
    path, rule = LIVE_PARAMETERS[name]
    return _number(tree, path, file, **rule)


def load_system(file: Path | str = DEFAULT_SYSTEM_FILE) -> SystemConfig:
    """Load ``system.yaml`` and every file it names; raise :class:`ConfigError` on bad input."""
    file = Path(file)
    try:
        tree = yaml.safe_load(file.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(file, "<file>", f"cannot be read as YAML: {err}") from err
    if not isinstance(tree, Mapping):
        raise ConfigError(file, "<file>", "expected a YAML mapping at top level")
    base_kv = _number(tree, "base.voltage_kv", file, positive=True)
    base_mva = _number(tree, "base.power_mva", file, positive=True)
    buses = load_bus_table(file.parent / str(_get(tree, "feeder.bus_table", file)))
    n = buses.n_nodes
    to_pu = 1.0 / base_mva
    buses = BusTable(buses.ieee_bus, buses.parent, buses.r_pu, buses.x_pu,
                     buses.p_load_peak_pu * to_pu, buses.q_load_peak_pu * to_pu)
    v_lower = _live(tree, "v_lower_pu", file)
    v_upper = _live(tree, "v_upper_pu", file)
    if v_lower >= v_upper:
        raise ConfigError(file, "voltage_limits_pu", "expected lower < upper")
    bess_nodes = _node_list(tree, "bess.nodes", file, n)
    if 1 in bess_nodes:
        raise ConfigError(file, "bess.nodes", "node 1 is the slack bus and cannot host a BESS")
    m = len(bess_nodes)
    p_max = _number(tree, "bess.p_max_mw", file, positive=True) * to_pu
    s_max = _number(tree, "bess.s_max_mva", file, positive=True) * to_pu
    if s_max < p_max:
        raise ConfigError(file, "bess.s_max_mva", "expected s_max_mva >= p_max_mw")
    soc_min = _number(tree, "bess.soc_min", file, low=0.0, high=1.0)
    soc_max = _number(tree, "bess.soc_max", file, low=0.0, high=1.0)
    if soc_min >= soc_max:
        raise ConfigError(file, "bess.soc_min", "expected soc_min < soc_max")
    bess = BessSpec(
        nodes=bess_nodes,
        p_max_pu=np.full(m, p_max),
        s_max_pu=np.full(m, s_max),
        energy_capacity_puh=np.full(m, _number(tree, "bess.energy_capacity_mwh", file, positive=True) * to_pu),
        soc_min=np.full(m, soc_min),
        soc_max=np.full(m, soc_max),
    )
    pv_fraction, load_fraction = _load_profiles(file.parent / str(_get(tree, "profiles.file", file)))
    c = "control."
    control = ControlSettings(
        period_s=_check_period(_number(tree, c + "period_s", file, positive=True), file),
        stop_voltage_change_pu=_live(tree, "stop_voltage_change_pu", file),
        stop_primal_residual_pu=_live(tree, "stop_primal_residual_pu", file),
        max_iterations=int(_live(tree, "max_iterations", file)),
        step_scale=_number(tree, c + "step_scale", file, positive=True),
        voltage_step_scale=_number(tree, c + "voltage_step_scale", file, positive=True),
        momentum_across_periods=_flag(tree, c + "momentum_across_periods", file),
        local_step=_flag(tree, c + "local_step", file),
        paper_step_theta=_number(tree, c + "paper_step_theta", file, positive=True),
        paper_step_eta=_number(tree, c + "paper_step_eta", file, positive=True),
        paper_step_mu=_number(tree, c + "paper_step_mu", file, positive=True),
        paper_step_kappa=_number(tree, c + "paper_step_kappa", file, positive=True),
        dual_bound_factor=_number(tree, c + "dual_bound_factor", file, low=1.0),
        divergence_residual_pu=_number(tree, c + "divergence_residual_pu", file, positive=True),
    )
    static = StaticCase(
        minute=int(_number(tree, "cases.static.minute", file, low=0, high=MINUTES_PER_DAY - 1)),
        load_fraction=_number(tree, "cases.static.load_fraction", file, low=0.0, high=2.0),
        pv_fraction=_number(tree, "cases.static.pv_fraction", file, low=0.0, high=2.0),
        soc_initial=_number(tree, "cases.static.soc_initial", file, low=soc_min, high=soc_max),
    )
    return SystemConfig(
        source=file,
        base_kv=base_kv,
        base_mva=base_mva,
        buses=buses,
        source_voltage_pu=_number(tree, "feeder.source_voltage_pu", file, positive=True),
        v_lower_pu=v_lower,
        v_upper_pu=v_upper,
        pv_nodes=_node_list(tree, "pv.nodes", file, n),
        pv_rating_pu=_number(tree, "pv.rating_mw", file, low=0.0) * to_pu,
        bess=bess,
        zones=_check_zones(_get(tree, "zones", file), file, buses.parent, bess_nodes),
        soc_weight_k=_live(tree, "soc_weight_k", file),
        control=control,
        pv_fraction=resample_profile(pv_fraction, control.period_s),
        load_fraction=resample_profile(load_fraction, control.period_s),
        static=static,
        day_soc_initial=_number(tree, "cases.day.soc_initial", file, low=soc_min, high=soc_max),
        fallback_volt_var=_volt_var(tree, file),
        stressed_pv_scale=_number(tree, "cases.stressed.pv_scale", file, positive=True),
    )


def stressed_variant(cfg: SystemConfig) -> SystemConfig:
    """The stressed variant of ``cfg``: every PV at ``cases.stressed.pv_scale`` times its rating (issue 11)."""
    return replace(cfg, pv_rating_pu=cfg.pv_rating_pu * cfg.stressed_pv_scale)

