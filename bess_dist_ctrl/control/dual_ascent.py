"""The dual-ascent update of one zone agent (paper eqs. 42-55, corrected; docs/derivation.md).

Every non-root node ``j`` carries a (virtual) injection ``P_j, Q_j`` whose bounds are 0 unless a
BESS sits there, so the problem has a BESS "at every node" and the Lagrangian minimiser is local:

    P = -(p_base + K dT e + theta + R^-1 (nu - dT kappa)) / (1 + K dT^2)          (52)-(53), corrected
    Q = -q_base - theta - X^-1 rho                                                (54), corrected

with ``theta = theta_up - theta_lo`` (voltage), ``nu`` (P bounds; a free equality multiplier at
nodes without BESS), ``rho`` (Q bounds, likewise) and ``kappa = kappa_up - kappa_lo`` (energy). Since
``R^-1`` and ``X^-1`` are tree Laplacians, a node needs ``nu - dT kappa`` and ``rho`` only from its
electrical neighbours. The multipliers then climb the dual gradient (43)-(50): the constraint
residuals, with the node voltages *measured* by the plant for the applied setpoints.

Step rules:
- ``paper_exact``: projected gradient ascent with the constant scalar steps of (43)-(50);
- ``accelerated`` (default): per-node steps from the inverse diagonal of the dual Hessian
  (``1 / (R_jj / c + X_jj)`` for voltages), zone-block steps for the equality multipliers (the
  agent inverts the Laplacian block of its own zone), and Nesterov momentum with adaptive restart,
  carried over from one control period to the next (``momentum_across_periods``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from bess_dist_ctrl.control.problem import PeriodProblem, period_problem
from grid_sim_node.battery import power_bounds
from grid_sim_node.config import SystemConfig
from grid_sim_node.numbering import node_number
from grid_sim_node.zones import ZoneModel

_MAX = np.maximum.reduce  # the ufunc's reduction: np.max's result without its Python wrapper (called per iteration)


def _clip(values: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """``values`` into ``[lower, upper]`` (a NaN stays NaN), as ``np.clip`` but without its Python wrapper."""
    out = np.maximum(values, lower)
    return np.minimum(out, upper, out=out)


PAPER_EXACT = "paper_exact"
ACCELERATED = "accelerated"
STEP_RULES = (PAPER_EXACT, ACCELERATED)


@dataclass(frozen=True)
class StepRule:
    """How the multipliers move: the rule and its step sizes."""

    mode: str = ACCELERATED
    scale: float = 0.45
    voltage_scale: float = 0.09  # the voltage multipliers' fraction of their Jacobi step (config/system.yaml)
    momentum_across_periods: bool = True
    local_step: bool = True  # accelerated mode: one more step on the zone's own P, Q and energy multipliers once
    # the neighbours' packets of a round are in, before the minimiser (``compute_setpoint``; config/system.yaml)
    paper_theta: float = 0.01
    paper_eta: float = 0.01
    paper_mu: float = 0.01
    paper_kappa: float = 0.01
    divergence_residual_pu: float = float("inf")  # a primal residual beyond this halves the steps (``update``)

    def __post_init__(self) -> None:
        if self.mode not in STEP_RULES:
            raise ValueError(f"step rule '{self.mode}' unknown; expected one of {STEP_RULES}")


@dataclass(frozen=True)
class ZoneLimits:
    """What a zone agent knows of its BESS and the band, for every period (the rest comes with the measurement)."""

    energy_ref_puh: float
    energy_min_puh: float
    energy_max_puh: float
    p_max: float
    q_max: float
    v_lower: float
    v_upper: float
    k_weight: float
    period_h: float

    @classmethod
    def of(cls, model: ZoneModel, problem: PeriodProblem) -> ZoneLimits:
        """The limits of zone ``model`` in a period problem (only that zone's entries are read)."""
        z = model.zone_id
        return cls(float(problem.energy_ref[z]), float(problem.energy_min[z]), float(problem.energy_max[z]),
                   float(problem.p_max[z]), float(problem.q_max[z]), problem.v_lower, problem.v_upper,
                   problem.k_weight, problem.period_h)

    @classmethod
    def from_config(cls, model: ZoneModel, cfg: SystemConfig) -> ZoneLimits:
        """The limits of zone ``model`` of the feeder described by ``cfg``."""
        m, k = cfg.buses.n_nodes - 1, len(cfg.bess.nodes)
        return cls.of(model, period_problem(cfg, np.zeros(m), np.zeros(m), np.zeros(k)))

    def period_data(self, p_base: np.ndarray, q_base: np.ndarray, energy_puh: float) -> ZonePeriodData:
        """The agent's data of one period from its zone's base injections and its BESS energy."""
        own = {f.name: getattr(self, f.name) for f in fields(ZoneLimits)}
        return ZonePeriodData(**own, p_base=np.asarray(p_base, dtype=float), q_base=np.asarray(q_base, dtype=float),
                              energy_puh=float(energy_puh))



@dataclass(frozen=True)
class ZonePeriodData(ZoneLimits):
    """What an agent knows of one control period: its limits and its own nodes' base injections and BESS energy."""

    p_base: np.ndarray  # (nz,) net injection (PV - load) at the zone's nodes, p.u.
    q_base: np.ndarray
    energy_puh: float  # BESS energy at the start of the period


class _Block:
    """Descriptor: block ``index`` (one value per zone node) of a :class:`Multipliers` buffer."""

    def __init__(self, index: int) -> None:
        self.index = index

    def __get__(self, obj: Multipliers | None, owner: type) -> np.ndarray:
        return obj.data[self.index * obj.nz:(self.index + 1) * obj.nz]  # a view

    def __set__(self, obj: Multipliers, value: np.ndarray) -> None:
        obj.data[self.index * obj.nz:(self.index + 1) * obj.nz] = value


class _Scalar:
    """Descriptor: one of the two scalars after the six blocks."""

    def __init__(self, offset: int) -> None:
        self.offset = offset

    def __get__(self, obj: Multipliers | None, owner: type) -> float:
        return float(obj.data[6 * obj.nz + self.offset])

    def __set__(self, obj: Multipliers, value: float) -> None:
        obj.data[6 * obj.nz + self.offset] = value


class Multipliers:
    """Multipliers of one zone in one flat buffer; entry ``i`` of each block is the zone's ``i``-th node."""

    theta_upper = _Block(0)  # voltage upper bound
    theta_lower = _Block(1)  # voltage lower bound
    nu_upper = _Block(2)  # P upper bound; the free equality multiplier at nodes without BESS
    nu_lower = _Block(3)  # P lower bound (BESS node only)
    rho_upper = _Block(4)  # Q upper bound; free at nodes without BESS
    rho_lower = _Block(5)  # Q lower bound (BESS node only)
    kappa_upper = _Scalar(0)  # energy upper bound
    kappa_lower = _Scalar(1)  # energy lower bound

    __slots__ = ("data", "nz")

    def __init__(self, data: np.ndarray, nz: int) -> None:
        self.data = data
        self.nz = nz

    @classmethod
    def zeros(cls, nz: int) -> Multipliers:
        return cls(np.zeros(6 * nz + 2), nz)

    def stacked(self) -> np.ndarray:
        return self.data.copy()


@dataclass(frozen=True)
class ZoneIterate:
    """The Lagrangian minimiser of one iteration and the setpoint that leaves the agent."""

    p_pu: np.ndarray  # (nz,) minimiser at every zone node (virtual where no BESS)
    q_pu: np.ndarray
    p_setpoint_pu: float  # BESS setpoint within every limit
    q_setpoint_pu: float


@dataclass
class ZoneAgent:
    """One BESS controller's numerical state; the ROS node and the in-process study both drive it."""

    model: ZoneModel
    rule: StepRule
    period: ZonePeriodData | None = None
    y: Multipliers = field(init=False)
    _y_prev: np.ndarray = field(init=False)
    _t: float = field(init=False, default=1.0)
    _iterate: ZoneIterate | None = field(init=False, default=None)
    _v_prev: np.ndarray | None = field(init=False, default=None)
    backoffs: int = field(init=False, default=0)  # periods in which the steps were halved (``update``)

    def __post_init__(self) -> None:
        nz = len(self.model.nodes)
        self.y = Multipliers.zeros(nz)
        self._y_prev = self.y.stacked()
        self._is_bess = np.zeros(nz, dtype=bool)
        self._is_bess[self.model.bess_local] = True
        self._free = ~self._is_bess
        self._free_index = np.flatnonzero(self._free)
        self._packet_columns: dict[tuple[tuple[int, tuple[int, ...]], int], int] = {}
        self._lower_bound = np.zeros(6 * nz + 2)
        self._lower_bound[2 * nz:3 * nz][self._free] = -np.inf
        self._lower_bound[4 * nz:5 * nz][self._free] = -np.inf
        self._upper_bound = np.full(6 * nz + 2, np.inf)

    def set_dual_box(self, theta: float, nu: float, rho: float, kappa: float) -> None:
        """Keep the dual iterate in a box (each bound far beyond any optimal multiplier of the problem), so
        that no input, however wrong, can make the ascent run away. Free multipliers get ``-bound`` below."""
        nz = len(self.model.nodes)
        self._upper_bound = np.r_[np.full(2 * nz, theta), np.full(2 * nz, nu), np.full(2 * nz, rho), kappa, kappa]
        self._lower_bound[2 * nz:3 * nz][self._free] = -nu
        self._lower_bound[4 * nz:5 * nz][self._free] = -rho
        self.y = Multipliers(np.clip(self.y.data, self._lower_bound, self._upper_bound), nz)

    # --- period ------------------------------------------------------------------------------
    def begin_period(self, data: ZonePeriodData) -> None:
        """Start a control period; multipliers are kept (warm start).

        The Nesterov momentum is kept too if ``rule.momentum_across_periods``: from one minute to the
        next the optimum drifts with PV and load, and the momentum carries that drift into the new
        period (the adaptive restart drops it where the drift turns). Otherwise it is reset.
        """
        self.period = data
        self._step_factor = 1.0  # 0.5 for the rest of a period knocked out of its region of convergence
        if not self.rule.momentum_across_periods:
            self._t = 1.0
            self._y_prev = self.y.stacked()
        self._v_prev = None
        self._build_steps(data)
        nz = len(self.model.nodes)
        self._c = 1.0 + data.k_weight * data.period_h**2
        # constant part of the minimiser's numerator: p_base + K dT e (e only at the BESS node)
        self._p_const = data.p_base.astype(float, copy=True)
        self._p_const[self.model.bess_local] += data.k_weight * data.period_h * (data.energy_ref_puh - data.energy_puh)
        lower, upper = power_bounds(data.p_max, data.energy_puh, data.energy_min_puh, data.energy_max_puh,
                                    data.period_h)
        self._p_bounds = (float(lower), float(upper))
        self._p_hi = np.where(self._is_bess, data.p_max, 0.0)
        self._q_hi = np.where(self._is_bess, data.q_max, 0.0)
        self._grad = np.zeros(6 * nz + 2)
        self._stack_nu = np.zeros(nz + len(self.model.remote_nodes))
        self._stack_rho = np.zeros(nz + len(self.model.remote_nodes))

    def reset(self) -> None:
        """Cold start: all multipliers to zero."""
        self.y = Multipliers.zeros(len(self.model.nodes))
        self._y_prev = self.y.stacked()
        self._t = 1.0
        self._v_prev = None

    def _build_steps(self, data: ZonePeriodData) -> None:
        nz = len(self.model.nodes)
        c = 1.0 + data.k_weight * data.period_h**2
        own_r = self.model.lap_r[:, :nz]
        own_x = self.model.lap_x[:, :nz]
        if self.rule.mode == PAPER_EXACT:
            r = self.rule
            self._diag_steps = np.r_[np.full(2 * nz, r.paper_theta), np.full(2 * nz, r.paper_eta),
                                     np.full(2 * nz, r.paper_mu), r.paper_kappa, r.paper_kappa]
            self._block_nu = self._block_rho = None
            return
        s = self.rule.scale
        theta = self.rule.voltage_scale / (self.model.path_r / c + self.model.path_x)
        nu = s * c / np.diag(own_r)
        rho = s / np.diag(own_x)
        kappa = s * c / (data.period_h**2 * own_r[self.model.bess_local, self.model.bess_local])
        self._diag_steps = np.r_[theta, theta, nu, nu, rho, rho, kappa, kappa]
        free = self._free_index
        if len(free):
            self._block_nu = s * c * np.linalg.inv(own_r[np.ix_(free, free)])
            self._block_rho = s * np.linalg.inv(own_x[np.ix_(free, free)])
        else:
            self._block_nu = self._block_rho = None

    # --- what crosses the boundary ----------------------------------------------------------
    def boundary_multipliers(self) -> np.ndarray:
        """(2, nb): ``nu - dT kappa`` and ``rho`` at the zone's boundary nodes (the neighbour packet)."""
        nu_eff, rho = self._effective()
        b = self.model.boundary_local
        return np.array((nu_eff[b], rho[b]))

    def _effective(self) -> tuple[np.ndarray, np.ndarray]:
        assert self.period is not None, "begin_period() first"
        y = self.y
        nu_eff = y.nu_upper - y.nu_lower
        nu_eff[self.model.bess_local] -= self.period.period_h * (y.kappa_upper - y.kappa_lower)
        return nu_eff, y.rho_upper - y.rho_lower

    # --- STEP 2 of the paper: the Lagrangian minimiser ---------------------------------------
    def compute_setpoint(self, remote: np.ndarray) -> ZoneIterate:
        """Minimise the Lagrangian over the zone's injections given the neighbours' multipliers.

        ``remote`` is (2, nr): ``nu - dT kappa`` and ``rho`` at ``model.remote_nodes``.

        With ``rule.local_step`` (accelerated mode) the agent first takes one step on its own multipliers
        whose residuals it computes itself, the P, Q and energy ones (not the voltages: they need the plant),
        with the neighbours' multipliers held at ``remote``, and minimises with the stepped values: the
        packets of the round are used twice, with no extra exchange. The neighbours minimise with what
        this zone sent; the next packet carries the stepped values on. At a fixed point the step is zero, so
        the fixed point is unchanged (docs/derivation.md, "Towards 50 iterations").
        """
        assert self.period is not None, "begin_period() first"
        self._stack_nu[len(self.model.nodes):] = remote[0]
        self._stack_rho[len(self.model.nodes):] = remote[1]
        p, q = self._minimiser()
        if self.rule.local_step and self.rule.mode == ACCELERATED:
            nz = len(self.model.nodes)
            grad = self._grad
            grad[:2 * nz] = 0.0  # the voltages are the plant's to measure: no step on theta here
            self._bound_gradient(p, q, grad)
            self.y = Multipliers(_clip(self.y.data + self._step(grad), self._lower_bound, self._upper_bound), nz)
            p, q = self._minimiser()
        p_sp, q_sp = self.limit(p[self.model.bess_local], q[self.model.bess_local])
        self._iterate = ZoneIterate(p, q, p_sp, q_sp)
        return self._iterate

    def _minimiser(self) -> tuple[np.ndarray, np.ndarray]:
        """(52')-(54') at every zone node, with the neighbours' values already in the stacks' tails."""
        nz = len(self.model.nodes)
        nu_eff, rho = self._effective()
        theta = self.y.theta_upper - self.y.theta_lower
        self._stack_nu[:nz] = nu_eff
        self._stack_rho[:nz] = rho
        p = -(self._p_const + theta + self.model.lap_r @ self._stack_nu) / self._c
        q = -self.period.q_base - theta - self.model.lap_x @ self._stack_rho
        return p, q

    def _bound_gradient(self, p: np.ndarray, q: np.ndarray, grad: np.ndarray) -> None:
        """The residuals of the P, Q and energy constraints at the minimiser ``p``, ``q`` into ``grad`` (every
        entry after the voltage blocks): the part of the dual gradient the agent computes itself."""
        data = self.period
        nz = len(self.model.nodes)
        b = self.model.bess_local
        energy_next = data.energy_puh - data.period_h * p[b]
        grad[2 * nz:3 * nz] = p - self._p_hi
        grad[3 * nz:4 * nz] = 0.0
        grad[3 * nz + b] = -data.p_max - p[b]
        grad[4 * nz:5 * nz] = q - self._q_hi
        grad[5 * nz:6 * nz] = 0.0
        grad[5 * nz + b] = -data.q_max - q[b]
        grad[6 * nz] = energy_next - data.energy_max_puh
        grad[6 * nz + 1] = data.energy_min_puh - energy_next

    def _step(self, grad: np.ndarray) -> np.ndarray:
        """The step for dual gradient ``grad``: per-node (Jacobi) steps, the zone-block steps of the equality
        multipliers, halved while backed off (``update``)."""
        nz = len(self.model.nodes)
        step = self._diag_steps * grad
        if self._step_factor != 1.0:
            step *= self._step_factor
        if self._block_nu is not None:
            free = self._free_index
            step[2 * nz + free] = self._step_factor * (self._block_nu @ grad[2 * nz + free])
            step[4 * nz + free] = self._step_factor * (self._block_rho @ grad[4 * nz + free])
        return step

    def limit(self, p_cmd: float, q_cmd: float) -> tuple[float, float]:
        """Clip a command into the BESS box: P range and SoC headroom, ``|Q| <= Q_max`` (linearised)."""
        d = self.period
        assert d is not None, "begin_period() first"
        lower, upper = self._p_bounds
        p = min(max(float(p_cmd), lower), upper) if np.isfinite(p_cmd) else min(max(0.0, lower), upper)
        q = min(max(float(q_cmd), -d.q_max), d.q_max) if np.isfinite(q_cmd) else 0.0
        return p, q

    # --- STEP 1 of the paper: the multiplier update -----------------------------------------
    def update(self, v_measured_pu: np.ndarray) -> tuple[float, float]:
        """Dual step with the zone's measured voltages; returns (max |dV|, primal residual)."""
        data, it = self.period, self._iterate
        assert data is not None and it is not None, "compute_setpoint() first"
        nz = len(self.model.nodes)
        b = self.model.bess_local
        v = np.asarray(v_measured_pu, dtype=float)
        grad = self._grad
        grad[:nz] = v - data.v_upper
        grad[nz:2 * nz] = data.v_lower - v
        self._bound_gradient(it.p_pu, it.q_pu, grad)
        y = self.y.data
        y_new = _clip(y + self._step(grad), self._lower_bound, self._upper_bound)
        if self.rule.mode == ACCELERATED:
            if (y_new - y) @ (y_new - self._y_prev) < 0.0:  # adaptive restart (O'Donoghue-Candes)
                self._t = 1.0
            t_next = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * self._t**2))
            y_next = _clip(y_new + (self._t - 1.0) / t_next * (y_new - self._y_prev), self._lower_bound,
                             self._upper_bound)
            self._t = t_next
        else:
            y_next = y_new
        self._y_prev = y_new
        self.y = Multipliers(y_next, nz)
        dv = np.inf if self._v_prev is None else float(_MAX(np.abs(v - self._v_prev)))
        self._v_prev = v
        free = self._free
        terms = (
            float(_MAX(np.abs(it.p_pu[free]), initial=0.0)),
            float(_MAX(np.abs(it.q_pu[free]), initial=0.0)),
            float(_MAX(grad[:2 * nz])),
            abs(it.p_pu[b]) - data.p_max,
            abs(it.q_pu[b]) - data.q_max,
            grad[6 * nz] / data.period_h,
            grad[6 * nz + 1] / data.period_h,
            0.0,
        )
        # Python's max keeps a NaN only where it comes first; a NaN anywhere (a non-finite input handed over in
        # process) must not pass for converged
        residual = math.nan if any(map(math.isnan, terms)) else max(terms)
        if residual > self.rule.divergence_residual_pu and self._step_factor == 1.0:
            # far outside anything the problem allows: a wrong input (or a neighbour restarted cold) has
            # knocked the ascent out of the region where the tuned steps converge. Halve them for the rest
            # of the period and drop the momentum; the next period starts with the tuned steps again.
            self._step_factor = 0.5
            self._y_prev = self.y.stacked()
            self._t = 1.0
            self.backoffs += 1
        return dv, residual

    # --- neighbour packets ------------------------------------------------------------------
    def remote_from_packets(self, packets: dict[int, tuple[list[int], np.ndarray]]) -> np.ndarray:
        """Pick the values at ``model.remote_nodes`` out of neighbour packets keyed by zone id.

        Only packets of adjacent zones are read; a missing neighbour or node raises ``KeyError``.
        """
        remote = np.empty((2, len(self.model.remote_nodes)))
        for i, (node, zone) in enumerate(zip(self.model.remote_nodes, self.model.remote_zone, strict=True)):
            numbers, values = packets[int(zone)]
            key = (int(zone), tuple(numbers))
            col = self._packet_columns.get((key, i))
            if col is None:
                try:
                    col = list(numbers).index(node_number(node))
                except ValueError:
                    raise KeyError(f"packet of zone {int(zone)} lacks node {node_number(node)}") from None
                self._packet_columns[(key, i)] = col
            remote[:, i] = values[:, col]
        return remote
