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
  agent inverts the Laplacian block of its own zone), and Nesterov momentum with adaptive restart.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bess_dist_ctrl.zones import ZoneModel
from grid_sim_node.battery import power_bounds

PAPER_EXACT = "paper_exact"
ACCELERATED = "accelerated"
STEP_RULES = (PAPER_EXACT, ACCELERATED)


@dataclass(frozen=True)
class StepRule:
    """How the multipliers move: the rule and its step sizes."""

    mode: str = ACCELERATED
    scale: float = 0.45
    paper_theta: float = 0.01
    paper_eta: float = 0.01
    paper_mu: float = 0.01
    paper_kappa: float = 0.01

    def __post_init__(self) -> None:
        if self.mode not in STEP_RULES:
            raise ValueError(f"step rule '{self.mode}' unknown; expected one of {STEP_RULES}")


@dataclass(frozen=True)
class ZonePeriodData:
    """What an agent knows of one control period: its own nodes' base injections and its BESS."""

    p_base: np.ndarray  # (nz,) net injection (PV - load) at the zone's nodes, p.u.
    q_base: np.ndarray
    energy_puh: float  # BESS energy at the start of the period
    energy_ref_puh: float
    energy_min_puh: float
    energy_max_puh: float
    p_max: float
    q_max: float
    v_lower: float
    v_upper: float
    k_weight: float
    period_h: float


@dataclass
class Multipliers:
    """Multipliers of one zone; index ``i`` is the zone's ``i``-th node."""

    theta_upper: np.ndarray
    theta_lower: np.ndarray
    nu_upper: np.ndarray  # free (equality) at nodes without BESS
    nu_lower: np.ndarray  # used only at the BESS node
    rho_upper: np.ndarray  # free at nodes without BESS
    rho_lower: np.ndarray
    kappa_upper: float = 0.0
    kappa_lower: float = 0.0

    @classmethod
    def zeros(cls, nz: int) -> Multipliers:
        return cls(*(np.zeros(nz) for _ in range(6)))

    def stacked(self) -> np.ndarray:
        return np.r_[self.theta_upper, self.theta_lower, self.nu_upper, self.nu_lower,
                     self.rho_upper, self.rho_lower, self.kappa_upper, self.kappa_lower]

    @classmethod
    def from_stacked(cls, v: np.ndarray, nz: int) -> Multipliers:
        parts = [v[i * nz:(i + 1) * nz].copy() for i in range(6)]
        return cls(*parts, float(v[6 * nz]), float(v[6 * nz + 1]))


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

    def __post_init__(self) -> None:
        nz = len(self.model.nodes)
        self.y = Multipliers.zeros(nz)
        self._y_prev = self.y.stacked()
        self._is_bess = np.zeros(nz, dtype=bool)
        self._is_bess[self.model.bess_local] = True
        self._free = ~self._is_bess
        self._lower_bound = np.zeros(6 * nz + 2)
        self._lower_bound[2 * nz:3 * nz][self._free] = -np.inf
        self._lower_bound[4 * nz:5 * nz][self._free] = -np.inf

    # --- period ------------------------------------------------------------------------------
    def begin_period(self, data: ZonePeriodData) -> None:
        """Start a control period; multipliers are kept (warm start), momentum is reset."""
        self.period = data
        self._t = 1.0
        self._y_prev = self.y.stacked()
        self._v_prev = None
        self._build_steps(data)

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
        theta = s / (self.model.path_r / c + self.model.path_x)
        nu = s * c / np.diag(own_r)
        rho = s / np.diag(own_x)
        kappa = s * c / (data.period_h**2 * own_r[self.model.bess_local, self.model.bess_local])
        self._diag_steps = np.r_[theta, theta, nu, nu, rho, rho, kappa, kappa]
        free = np.flatnonzero(self._free)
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
        return np.vstack([nu_eff[b], rho[b]])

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
        """
        data = self.period
        assert data is not None, "begin_period() first"
        nu_eff, rho = self._effective()
        theta = self.y.theta_upper - self.y.theta_lower
        c = 1.0 + data.k_weight * data.period_h**2
        gap = np.zeros(len(self.model.nodes))
        gap[self.model.bess_local] = data.energy_ref_puh - data.energy_puh
        lap_nu = self.model.lap_r @ np.r_[nu_eff, remote[0]]
        lap_rho = self.model.lap_x @ np.r_[rho, remote[1]]
        p = -(data.p_base + data.k_weight * data.period_h * gap + theta + lap_nu) / c
        q = -data.q_base - theta - lap_rho
        p_sp, q_sp = self.limit(p[self.model.bess_local], q[self.model.bess_local])
        self._iterate = ZoneIterate(p, q, p_sp, q_sp)
        return self._iterate

    def limit(self, p_cmd: float, q_cmd: float) -> tuple[float, float]:
        """Clip a command into the BESS box: P range and SoC headroom, ``|Q| <= Q_max`` (linearised)."""
        d = self.period
        assert d is not None
        lower, upper = power_bounds(d.p_max, d.energy_puh, d.energy_min_puh, d.energy_max_puh, d.period_h)
        p = float(np.clip(p_cmd, lower, upper)) if np.isfinite(p_cmd) else float(np.clip(0.0, lower, upper))
        q = float(np.clip(q_cmd, -d.q_max, d.q_max)) if np.isfinite(q_cmd) else 0.0
        return p, q

    # --- STEP 1 of the paper: the multiplier update -----------------------------------------
    def update(self, v_measured_pu: np.ndarray) -> tuple[float, float]:
        """Dual step with the zone's measured voltages; returns (max |dV|, primal residual)."""
        data, it = self.period, self._iterate
        assert data is not None and it is not None, "compute_setpoint() first"
        nz = len(self.model.nodes)
        b = self.model.bess_local
        v = np.asarray(v_measured_pu, dtype=float)
        p_hi = np.where(self._is_bess, data.p_max, 0.0)
        q_hi = np.where(self._is_bess, data.q_max, 0.0)
        energy_next = data.energy_puh - data.period_h * it.p_pu[b]
        grad = np.r_[v - data.v_upper, data.v_lower - v,
                     it.p_pu - p_hi, np.where(self._is_bess, -p_hi - it.p_pu, 0.0),
                     it.q_pu - q_hi, np.where(self._is_bess, -q_hi - it.q_pu, 0.0),
                     energy_next - data.energy_max_puh, data.energy_min_puh - energy_next]
        step = self._diag_steps * grad
        if self._block_nu is not None:
            free = np.flatnonzero(self._free)
            step[2 * nz + free] = self._block_nu @ grad[2 * nz + free]
            step[4 * nz + free] = self._block_rho @ grad[4 * nz + free]
        y = self.y.stacked()
        y_new = np.maximum(y + step, self._lower_bound)
        if self.rule.mode == ACCELERATED:
            if (y_new - y) @ (y_new - self._y_prev) < 0.0:  # adaptive restart (O'Donoghue-Candes)
                self._t = 1.0
            t_next = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * self._t**2))
            y_next = np.maximum(y_new + (self._t - 1.0) / t_next * (y_new - self._y_prev), self._lower_bound)
            self._t = t_next
        else:
            y_next = y_new
        self._y_prev = y_new
        self.y = Multipliers.from_stacked(y_next, nz)
        dv = np.inf if self._v_prev is None else float(np.max(np.abs(v - self._v_prev)))
        self._v_prev = v
        residual = np.r_[np.abs(it.p_pu[self._free]), np.abs(it.q_pu[self._free]),
                         np.maximum(grad[:2 * nz], 0.0),
                         max(abs(it.p_pu[b]) - data.p_max, 0.0), max(abs(it.q_pu[b]) - data.q_max, 0.0),
                         max(grad[-2], 0.0) / data.period_h, max(grad[-1], 0.0) / data.period_h]
        return dv, float(residual.max())

    # --- neighbour packets ------------------------------------------------------------------
    def remote_from_packets(self, packets: dict[int, tuple[list[int], np.ndarray]]) -> np.ndarray:
        """Pick the values at ``model.remote_nodes`` out of neighbour packets keyed by zone id.

        Only packets of adjacent zones are read; a missing neighbour or node raises ``KeyError``.
        """
        remote = np.empty((2, len(self.model.remote_nodes)))
        for i, (node, zone) in enumerate(zip(self.model.remote_nodes, self.model.remote_zone, strict=True)):
            numbers, values = packets[int(zone)]
            try:
                col = list(numbers).index(int(node) + 2)
            except ValueError:
                raise KeyError(f"packet of zone {int(zone)} lacks node {int(node) + 2}") from None
            remote[:, i] = values[:, col]
        return remote
