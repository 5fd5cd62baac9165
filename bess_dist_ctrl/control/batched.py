"""Every zone agent of a feeder stepped in one vectorised operation over flat arrays (issue 12, item 3).

:class:`BatchedZones` holds the multipliers of all zones at once and applies, to all of them together,
exactly the maths of :class:`~bess_dist_ctrl.control.dual_ascent.ZoneAgent` (the Lagrangian minimiser,
the setpoint clip, the dual step with its per-node and zone-block steps, the dual box, Nesterov momentum
with adaptive restart per zone, the divergence back-off per zone). The per-agent code stays the reference
and what the ROS nodes run; a test checks the iterates equal to it to 1e-12.

Flat layout: the zones' nodes are concatenated in zone order (``N`` entries, zone ``z`` at
``offsets[z]:offsets[z + 1]``); the multipliers are four blocks of ``N`` (theta upper, theta lower,
nu upper, rho upper) and four of ``Z`` (nu lower, rho lower at the BESS: at every other node the
per-agent lower multipliers of P and Q have neither a gradient nor a value, so they are not kept;
kappa upper, lower). :meth:`BatchedZones.zone_multipliers` gives a zone's per-agent buffer. Because
the zones partition the nodes, the neighbours' boundary multipliers a zone receives are simply the
flat entries of the remote nodes, and the minimiser of all zones is one product with the feeder's
tree Laplacian in flat numbering. Small feeders use dense operators (a 36-node matrix-vector
product costs less than the call overhead of a sparse one); above ``dense_below`` nodes they are
sparse, so the cost per iteration stays linear in the feeder size, and the zone blocks of the dual
step are dense per zone, applied as one stacked product per zone size (:class:`ZoneBlocks`).

:class:`BatchedRunner` drives the zones and the plant of one zone mode (``distributed`` or
``paper_exact``) period by period as the round machines do in a loss-free run, with the interface of
:class:`~bess_dist_ctrl.control.inprocess.ModeRunner` (``plant``, ``run_period``). On the
LinDistFlow plant the voltages of an iteration are the period's base voltages plus the response to
the applied BESS setpoints (``R p + X q`` at every node, linear time); the period's closing
measurement is the plant's own :meth:`~grid_sim_node.plant.Plant.measure`. On the DistFlow plant,
and when recording iterations, every iteration is the plant's own measurement.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

from bess_dist_ctrl.control.dual_ascent import ACCELERATED, PAPER_EXACT, StepRule, ZoneLimits
from bess_dist_ctrl.control.rounds import PLAUSIBLE_VOLTAGE_PU, DualBounds
from bess_msgs_py.errors import ConfigError, ProtocolError
from grid_sim_node.battery import active_power_bounds, limit_setpoints, power_bounds
from grid_sim_node.choices import ZONE_MODES
from grid_sim_node.config import SystemConfig
from grid_sim_node.feeder import Feeder
from grid_sim_node.plant import Plant, PlantMeasurement
from grid_sim_node.powerflow import lindistflow
from grid_sim_node.zones import ZoneModel, build_zone_models

if TYPE_CHECKING:
    from bess_dist_ctrl.control.inprocess import PeriodOutcome

DENSE_BELOW = 200  # flat operators of fewer nodes than this are dense (faster than sparse calls at that size)
_SUM, _MIN, _MAX = np.add.reduce, np.minimum.reduce, np.maximum.reduce  # the ufuncs' reductions: less call overhead
_FMAX = np.fmax.reduce  # the largest value that is not NaN (NaN only if all are)


_NESTEROV_T = np.ones(1)  # the momentum's t after j steps since a restart: t_0 = 1, t_j+1 = (1 + sqrt(1 + 4 t_j^2)) / 2
_NESTEROV_COEF = np.zeros(1)  # (t_j-1 - 1) / t_j, the extrapolation weight of step j (ZoneAgent.update)


def _extend_nesterov(j: int) -> None:
    """Extend the tables to step ``j`` and beyond, with ZoneAgent.update's expressions (so bit for bit its t)."""
    global _NESTEROV_T, _NESTEROV_COEF
    t = [float(x) for x in _NESTEROV_T]
    coef = [float(x) for x in _NESTEROV_COEF]
    while len(t) <= 2 * j + 64:
        t_next = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t[-1] ** 2))
        coef.append((t[-1] - 1.0) / t_next)
        t.append(float(t_next))
    _NESTEROV_T, _NESTEROV_COEF = np.array(t), np.array(coef)


_extend_nesterov(512)


def _rect(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, shape: tuple[int, int],
          dense: bool) -> np.ndarray | sp.csr_matrix:
    """An operator from triplets (duplicates summed), dense or CSR."""
    mat = sp.csr_matrix((vals, (rows, cols)), shape=shape)
    return mat.toarray() if dense else mat


def _operator(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, n: int, dense: bool) -> np.ndarray | sp.csr_matrix:
    """An ``n`` x ``n`` operator from triplets (duplicates summed), dense or CSR."""
    return _rect(rows, cols, vals, (n, n), dense)


class ZoneBlocks:
    """A block-diagonal operator of dense square blocks, applied as one stacked ``matmul`` per block size.

    The zone blocks of the dual step (each zone's inverse on its free nodes) at large feeders: a sparse product
    costs about one multiply-add per stored entry, the stacked products of equal-size blocks a fraction of it.
    The operator works on vectors in its own order, the blocks sorted by size (``order``: the input blocks in
    that order); each block's product is a dense matrix-vector product as the zone agent computes it, so a
    non-finite entry stays within its zone.
    """

    def __init__(self, blocks: Sequence[np.ndarray]) -> None:
        sizes = np.array([b.shape[0] for b in blocks], dtype=np.int64)
        self.order = np.argsort(sizes, kind="stable")
        self._groups: list[tuple[int, int, np.ndarray]] = []
        start = 0
        for f in np.unique(sizes):
            members = self.order[sizes[self.order] == f]
            stop = start + int(f) * len(members)
            self._groups.append((start, stop, np.stack([blocks[i] for i in members])))
            start = stop
        self.shape = (start, start)

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        out = np.empty(self.shape[0])
        for a, b, stack in self._groups:
            f = stack.shape[1]
            np.matmul(stack, x[a:b].reshape(-1, f, 1), out=out[a:b].reshape(-1, f, 1))
        return out


class BatchedZones:
    """The numerical state of every zone agent of a feeder at once (see the module docstring)."""

    def __init__(self, models: Sequence[ZoneModel], rule: StepRule, limits: Sequence[ZoneLimits],
                 bounds: DualBounds | None = None, dense_below: int = DENSE_BELOW) -> None:
        if len(models) != len(limits) or not models:
            raise ConfigError("batched", "zones", "one ZoneLimits per zone model, at least one zone")
        self.rule = rule
        self._watch = math.isfinite(rule.divergence_residual_pu)
        z_count = len(models)
        sizes = np.array([len(mo.nodes) for mo in models], dtype=np.int64)
        self.offsets = np.r_[0, np.cumsum(sizes)].astype(np.int64)
        self._starts = self.offsets[:-1]
        n = int(self.offsets[-1])
        self.n, self.z = n, z_count
        self.nodes = np.concatenate([mo.nodes for mo in models]).astype(np.int64)  # reduced index of each entry
        if len(np.unique(self.nodes)) != n:
            raise ConfigError("batched", "zones", "zones overlap: a node belongs to two zones")
        flat_of = {int(v): i for i, v in enumerate(self.nodes)}
        self.zone_of = np.repeat(np.arange(z_count), sizes)  # zone of each flat node
        self.bess = self._starts + np.array([mo.bess_local for mo in models], dtype=np.int64)
        is_bess = np.zeros(n, dtype=bool)
        is_bess[self.bess] = True
        self.free = np.flatnonzero(~is_bess)
        # scalars every zone shares (one period problem per feeder)
        lim0 = limits[0]
        shared = (lim0.k_weight, lim0.period_h, lim0.v_lower, lim0.v_upper)
        if any((lim.k_weight, lim.period_h, lim.v_lower, lim.v_upper) != shared for lim in limits):
            raise ConfigError("batched", "limits", "zones disagree on K, the period or the voltage band")
        self.k_weight, self.period_h, self.v_lower, self.v_upper = shared
        self.energy_ref = np.array([lim.energy_ref_puh for lim in limits])
        self.energy_min = np.array([lim.energy_min_puh for lim in limits])
        self.energy_max = np.array([lim.energy_max_puh for lim in limits])
        self.p_max = np.array([lim.p_max for lim in limits])
        self.q_max = np.array([lim.q_max for lim in limits])
        self._pq_max = np.vstack([self.p_max, self.q_max])
        self._neg_pq_max = -self._pq_max
        self._pq_hi = np.zeros((2, n))  # the P and Q upper bounds at every node: the BESS's ratings, else 0
        self._pq_hi[:, self.bess] = self._pq_max
        self.c = 1.0 + self.k_weight * self.period_h**2
        dense = n < dense_below
        # the Laplacian rows of every zone, columns in flat numbering (own nodes, then remote nodes), R^-1 and
        # X^-1 as one block-diagonal operator on (nu - dT kappa, rho) stacked
        rows, cols, vals_r, vals_x = [], [], [], []
        for mo, off in zip(models, self._starts, strict=True):
            col_flat = np.r_[off + np.arange(len(mo.nodes)), [flat_of[int(v)] for v in mo.remote_nodes]]
            rr, cc = np.nonzero((mo.lap_r != 0) | (mo.lap_x != 0))
            rows.append(off + rr)
            cols.append(col_flat[cc].astype(np.int64))
            vals_r.append(mo.lap_r[rr, cc])
            vals_x.append(mo.lap_x[rr, cc])
        rows_a, cols_a = np.concatenate(rows), np.concatenate(cols)
        lap_r = sp.csr_matrix((np.concatenate(vals_r), (rows_a, cols_a)), shape=(n, n))
        lap_x = sp.csr_matrix((np.concatenate(vals_x), (rows_a, cols_a)), shape=(n, n))
        # the minimiser is linear in the multipliers: (P, Q) = -(base + M y), with
        #   P = (theta + R^-1 (nu - dT kappa e_BESS)) / c,  Q = theta + X^-1 rho  (ZoneAgent.compute_setpoint)
        eye = sp.identity(n, format="csr")
        at_bess = lap_r @ sp.csr_matrix((np.ones(z_count), (self.bess, np.arange(z_count))), shape=(n, z_count))
        h = self.period_h
        none_n, none_z = sp.csr_matrix((n, n)), sp.csr_matrix((n, z_count))
        at_bess_x = lap_x @ sp.csr_matrix((np.ones(z_count), (self.bess, np.arange(z_count))), shape=(n, z_count))
        # columns: theta upper, theta lower, nu upper, rho upper (N each); nu lower, rho lower, kappa upper, lower (Z)
        m_p = sp.hstack([eye, -eye, lap_r, none_n, -at_bess, none_z, -h * at_bess, h * at_bess]) / self.c
        m_q = sp.hstack([eye, -eye, none_n, lap_x, none_z, -at_bess_x, none_z, none_z])
        m_all = sp.vstack([m_p, m_q]).tocsr()
        self._minimiser = m_all.toarray() if dense else m_all
        self._build_steps(models, dense)
        # the dual box (rounds.DualBounds, as ZoneRound sets it on its agent; none by default, as ZoneAgent)
        bounds = bounds or DualBounds()
        size_y = 4 * n + 4 * z_count
        self.lower_bound = np.zeros(size_y)
        self.lower_bound[2 * n + self.free] = -bounds.nu
        self.lower_bound[3 * n + self.free] = -bounds.rho
        self.upper_bound = np.r_[np.full(2 * n, bounds.theta), np.full(n, bounds.nu), np.full(n, bounds.rho),
                                 np.full(z_count, bounds.nu), np.full(z_count, bounds.rho),
                                 np.full(2 * z_count, bounds.kappa)]
        # each multiplier's zone (for the per-zone momentum coefficient), and the per-zone sum of a product
        self._zone_of_y = np.r_[np.tile(self.zone_of, 4), np.tile(np.arange(z_count), 4)]
        self._zone_sum = _rect(self._zone_of_y, np.arange(size_y), np.ones(size_y), (z_count, size_y), dense)
        # the local step (ZoneAgent.compute_setpoint): each zone's minimiser split into its own multipliers' part
        # and its neighbours' (held at what they sent while the zone steps its own)
        self._local = rule.local_step and rule.mode == ACCELERATED
        self._tail = 2 * n  # the local step moves the entries after theta's only: the own columns of those
        if self._local:
            coo = m_all.tocoo()
            own = np.tile(self.zone_of, 2)[coo.row] == self._zone_of_y[coo.col]
            own &= coo.col >= self._tail
            self._m_own_sparse = sp.csr_matrix((coo.data[own], (coo.row[own], coo.col[own] - self._tail)),
                                               shape=(m_all.shape[0], size_y - self._tail))
            self._m_own = self._m_own_sparse.toarray() if dense else self._m_own_sparse
            # a dense product would carry one zone's NaN (a non-finite input handed over in process) into every
            # zone at once: with a non-finite value about, the step goes sparse. (That keeps a NaN at a one-node
            # zone where the agents keep it; one at a node without BESS spreads differently in the two codes,
            # before the local step too: docs/mutation.md, the batched kernel.)
            self._block_local = self._block if not isinstance(self._block, np.ndarray) else sp.csr_matrix(self._block)
        self.y = np.zeros(size_y)
        self._grad = np.zeros(size_y)
        self._step = np.zeros(size_y)
        self._pq = np.zeros((2, n))
        self._pq_b: np.ndarray | None = None
        self._per_zone = np.zeros((6, z_count))  # the terms of every zone's primal residual (the last stays 0)
        self._per_zone_pq, self._per_zone_energy = self._per_zone[1:3], self._per_zone[3:5]
        self._views(n, z_count)
        self.reset()
        self.backoffs = np.zeros(z_count, dtype=np.int64)
        self.begin_period(np.zeros(int(self.nodes.max()) + 1), np.zeros(int(self.nodes.max()) + 1),
                          0.5 * (self.energy_min + self.energy_max))

    # --- set-up ------------------------------------------------------------------------------------
    def _views(self, n: int, z: int) -> None:
        """Views into the gradient and step buffers and index arrays, made once: at IEEE 37 size each view or index
        array made inside the loop costs about as much as the arithmetic on it (the same operations either way)."""
        g = self._grad
        self._g_upper, self._g_lower = g[:n], g[n:2 * n]
        self._g_pq = g[2 * n:4 * n].reshape(2, n)  # nu upper, rho upper: P, Q minus their upper bounds
        self._g_pq_b = g[4 * n:4 * n + 2 * z].reshape(2, z)  # nu lower, rho lower at the BESS
        self._g_energy_max, self._g_energy_min = g[4 * n + 2 * z:4 * n + 3 * z], g[4 * n + 3 * z:]
        self._g_energy = g[4 * n + 2 * z:].reshape(2, z)
        self._bess_pq = np.r_[self.bess, n + self.bess]  # the BESS entries of the flat (2, N) minimiser
        self._slices: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = {}
        for start in (0, self._tail):
            rows = None if self._block is None else self._block_rows - start
            self._slices[start] = (self.diag_steps[start:], g[start:], self._step[start:], rows)
        self._lower_tail, self._upper_tail = self.lower_bound[self._tail:], self.upper_bound[self._tail:]
        self._g_voltage = g[:2 * n].reshape(2, n)
        self._node_terms = np.zeros((4, n))
        self._node_terms_flat = self._node_terms.reshape(-1)
        self._bess_terms = np.r_[2 * n + self.bess, 3 * n + self.bess]
        self._pq_flat = self._pq.reshape(-1)

    def _build_steps(self, models: Sequence[ZoneModel], dense: bool) -> None:
        """The step sizes of ``ZoneAgent._build_steps``, for every zone (they depend on no period data but
        ``K`` and the period, which every period shares)."""
        n, h, c, r = self.n, self.period_h, self.c, self.rule
        self._block = None
        if r.mode == PAPER_EXACT:
            z = self.z
            self.diag_steps = np.r_[np.full(2 * n, r.paper_theta), np.full(n, r.paper_eta), np.full(n, r.paper_mu),
                                    np.full(z, r.paper_eta), np.full(z, r.paper_mu), np.full(2 * z, r.paper_kappa)]
            return
        s = r.scale
        theta, nu, rho, kappa = [], [], [], []
        b_rows, b_cols, b_nu, b_rho = [], [], [], []
        b_zone, b_free = [], []  # per block: its zone, its free nodes in flat numbering
        for zone, (mo, off) in enumerate(zip(models, self._starts, strict=True)):
            nz = len(mo.nodes)
            own_r, own_x = mo.lap_r[:, :nz], mo.lap_x[:, :nz]
            theta.append(r.voltage_scale / (mo.path_r / c + mo.path_x))
            nu.append(s * c / np.diag(own_r))
            rho.append(s / np.diag(own_x))
            kappa.append(s * c / (h**2 * own_r[mo.bess_local, mo.bess_local]))
            free = np.flatnonzero(np.arange(nz) != mo.bess_local)
            if len(free):
                inv_r = s * c * np.linalg.inv(own_r[np.ix_(free, free)])
                inv_x = s * np.linalg.inv(own_x[np.ix_(free, free)])
                ii, jj = np.meshgrid(off + free, off + free, indexing="ij")
                b_rows.append(ii.ravel())
                b_cols.append(jj.ravel())
                b_nu.append(inv_r.ravel())
                b_rho.append(inv_x.ravel())
                b_zone.append(zone)
                b_free.append(off + free)
        th, nu_a, rho_a, ka = np.concatenate(theta), np.concatenate(nu), np.concatenate(rho), np.array(kappa)
        self.diag_steps = np.r_[th, th, nu_a, rho_a, nu_a[self.bess], rho_a[self.bess], ka, ka]
        if b_rows and dense:
            # zone blocks on the free nodes' nu upper and rho upper multipliers, stacked: positions in ``_block_rows``
            pos = np.full(n, -1, dtype=np.int64)
            pos[self.free] = np.arange(len(self.free))
            nf = len(self.free)
            rows, cols = pos[np.concatenate(b_rows)], pos[np.concatenate(b_cols)]
            self._block = _operator(np.r_[rows, nf + rows], np.r_[cols, nf + cols],
                                    np.r_[np.concatenate(b_nu), np.concatenate(b_rho)], 2 * nf, dense)
            self._block_rows = np.r_[2 * n + self.free, 3 * n + self.free]
            self._block_zone = np.r_[self.zone_of[self.free], self.zone_of[self.free]]
        elif b_rows:
            # the same blocks, each zone's nu and rho block dense, applied size by size (ZoneBlocks); the block rows
            # in the operator's order
            blocks = [v.reshape(len(f), len(f)) for v, f in zip(b_nu + b_rho, b_free + b_free, strict=True)]
            targets = [2 * n + f for f in b_free] + [3 * n + f for f in b_free]  # the nu blocks' rows, the rho ones'
            zones = b_zone + b_zone
            self._block = ZoneBlocks(blocks)
            self._block_rows = np.concatenate([targets[i] for i in self._block.order])
            self._block_zone = np.concatenate([np.full(len(targets[i]), zones[i]) for i in self._block.order])

    def reset(self) -> None:
        """Cold start: all multipliers to zero, no momentum."""
        self.y = np.zeros_like(self.y)
        self._y_prev = self.y.copy()
        self._since = np.zeros(self.z, dtype=np.int64)  # steps since the momentum's restart: t = _NESTEROV_T[since]
        self._since_bound = 0
        self._v_prev: np.ndarray | None = None

    # --- period ------------------------------------------------------------------------------------
    def begin_period(self, p_base: np.ndarray, q_base: np.ndarray, energy_puh: np.ndarray) -> None:
        """Start a period: ``p_base``, ``q_base`` at every non-root node (reduced vectors), BESS energies per
        zone. Multipliers (and, with ``momentum_across_periods``, the momentum) are kept."""
        h, n = self.period_h, self.n
        self._step_factor = np.ones(self.z)
        self._backed_off = False
        if not self.rule.momentum_across_periods:
            self._since = np.zeros(self.z, dtype=np.int64)
            self._since_bound = 0
            self._y_prev = self.y.copy()
        self._v_prev = None
        self.energy = np.asarray(energy_puh, dtype=float).copy()
        base = np.empty((2, n))  # the constant part of the minimiser: p_base + K dT e (e at the BESS), q_base
        base[0] = np.asarray(p_base, dtype=float)[self.nodes]
        base[1] = np.asarray(q_base, dtype=float)[self.nodes]
        base[0, self.bess] += self.k_weight * h * (self.energy_ref - self.energy)
        base[0] /= self.c
        self._neg_base = -base.reshape(-1)  # flat, as the minimiser's product
        self.p_lower, self.p_upper = power_bounds(self.p_max, self.energy, self.energy_min, self.energy_max, h)
        self._sp_lower = np.vstack([self.p_lower, -self.q_max])  # ZoneAgent.limit: the P range, |Q| <= Q_max
        self._sp_upper = np.vstack([self.p_upper, self.q_max])

    def effective(self) -> np.ndarray:
        """(3, N): ``theta``, ``nu - dT kappa`` and ``rho`` at every flat node (the last two: what the neighbour
        packets carry)."""
        n, z, y = self.n, self.z, self.y
        out = np.vstack([y[:n] - y[n:2 * n], y[2 * n:3 * n], y[3 * n:4 * n]])
        lower = y[4 * n:4 * n + 2 * z].reshape(2, z)
        out[1, self.bess] -= lower[0] + self.period_h * (y[4 * n + 2 * z:4 * n + 3 * z] - y[4 * n + 3 * z:])
        out[2, self.bess] -= lower[1]
        return out

    def compute_setpoints(self) -> tuple[np.ndarray, np.ndarray]:
        """Every zone's Lagrangian minimiser (kept for the update) and its BESS setpoint within the limits."""
        pq, pq_flat = self._pq, self._pq_flat
        np.subtract(self._neg_base, self._minimiser @ self.y, out=pq_flat)
        if self._local:
            # every zone's own multipliers stepped (the entries after theta's: the voltages are the plant's to
            # measure); the neighbours' part stays as they sent it, so the minimiser moves by the own columns only.
            # The same operations as ZoneAgent's, in its order: a reordered form (one affine map of the minimiser)
            # was about 4 us per iteration faster but moved restart decisions at ties, 8e-6 p.u. apart by the day's end
            y, t0 = self.y, self._tail
            # every multiplier has a column in the minimiser, so a non-finite one shows in ``pq`` too
            finite = math.isfinite(_SUM(pq_flat))
            held = y[t0:]
            self._bound_gradient(pq, pq_flat.take(self._bess_pq).reshape(2, self.z))
            stepped = np.add(held, self._step_of(self._block if finite else self._block_local, t0))
            np.maximum(stepped, self._lower_tail, out=stepped)
            np.minimum(stepped, self._upper_tail, out=stepped)
            own = self._m_own if finite else self._m_own_sparse
            pq_flat -= own @ np.subtract(stepped, held, out=held)  # held: now the step taken
            y[t0:] = stepped
        pq_b = pq_flat.take(self._bess_pq).reshape(2, self.z)
        self._pq_b = pq_b
        if not math.isfinite(_SUM(pq_b, axis=None)):  # ZoneAgent.limit: a non-finite command becomes 0
            pq_b = np.where(np.isfinite(pq_b), pq_b, 0.0)
        sp_ = np.minimum(np.maximum(pq_b, self._sp_lower), self._sp_upper)
        return sp_[0], sp_[1]

    def update(self, v_nodes_pu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Dual step of every zone with the measured voltages at the flat nodes; returns per zone
        (max |dV|, primal residual)."""
        pq, pq_b = self._pq, self._pq_b
        if pq_b is None:
            raise ProtocolError("BatchedZones.update before compute_setpoints")
        v = np.asarray(v_nodes_pu, dtype=float)
        np.subtract(v, self.v_upper, out=self._g_upper)
        np.subtract(self.v_lower, v, out=self._g_lower)
        y = self.y
        self._bound_gradient(pq, pq_b)
        y_new = np.add(y, self._step_of())
        np.maximum(y_new, self.lower_bound, out=y_new)
        np.minimum(y_new, self.upper_bound, out=y_new)
        if self.rule.mode == ACCELERATED:
            ahead = y_new - self._y_prev
            dot = self._zone_sum @ ((y_new - y) * ahead)
            since = self._since
            since[dot < 0.0] = 0  # adaptive restart (O'Donoghue-Candes), per zone: t back to 1
            since += 1
            self._since_bound += 1  # no zone's count is above this
            if self._since_bound >= len(_NESTEROV_COEF):
                self._since_bound = int(since.max())
                if self._since_bound >= len(_NESTEROV_COEF):
                    _extend_nesterov(self._since_bound)
            ahead *= _NESTEROV_COEF[since].take(self._zone_of_y)  # per zone, on every block
            y_next = np.add(y_new, ahead, out=ahead)
            np.maximum(y_next, self.lower_bound, out=y_next)
            np.minimum(y_next, self.upper_bound, out=y_next)
        else:
            y_next = y_new
        self._y_prev = y_new
        self.y = y_next
        if self._v_prev is None:
            dv = np.full(self.z, np.inf)
        else:
            dv = np.maximum.reduceat(np.abs(v - self._v_prev), self._starts)
        self._v_prev = v
        terms = self._node_terms  # rows: V - V_max, V_min - V, |P|, |Q| at every flat node
        terms[:2] = self._g_voltage
        np.abs(pq, out=terms[2:])
        self._node_terms_flat.put(self._bess_terms, -np.inf)  # only the free nodes' |P|, |Q| (set, not added)
        node = _MAX(terms, axis=0)
        per_zone = self._per_zone  # rows: the zone's nodes, |P_b| - P_max, |Q_b| - Q_max, the energy bounds / dT, 0
        np.maximum.reduceat(node, self._starts, out=per_zone[0])
        np.subtract(np.abs(pq_b, out=self._per_zone_pq), self._pq_max, out=self._per_zone_pq)
        np.divide(self._g_energy, self.period_h, out=self._per_zone_energy)
        residual = _MAX(per_zone, axis=0)
        # per zone, as each agent tests its own (a NaN residual in one zone must not hide another's: fmax skips NaN)
        if self._watch and _FMAX(residual) > self.rule.divergence_residual_pu:
            self._back_off(residual)
        return dv, residual

    def _bound_gradient(self, pq: np.ndarray, pq_b: np.ndarray) -> None:
        """``ZoneAgent._bound_gradient`` of every zone: the P, Q and energy residuals at the minimiser into the
        gradient (every entry after the voltage blocks)."""
        np.subtract(pq, self._pq_hi, out=self._g_pq)
        np.subtract(self._neg_pq_max, pq_b, out=self._g_pq_b)
        energy_next = self.energy - self.period_h * pq_b[0]
        np.subtract(energy_next, self.energy_max, out=self._g_energy_max)
        np.subtract(self.energy_min, energy_next, out=self._g_energy_min)

    def _step_of(self, block_operator: np.ndarray | sp.csr_matrix | None = None, start: int = 0) -> np.ndarray:
        """``ZoneAgent._step`` of every zone on the gradient: per-node steps, the zone blocks (``block_operator``, by
        default the kernel's own), halved where a zone backed off; of the entries from ``start`` (0 or the local
        step's tail: the blocks lie after theta's entries)."""
        diag, g, step, rows = self._slices[start]
        np.multiply(diag, g, out=step)
        factor = self._step_factor
        if self._backed_off:
            step *= factor[self._zone_of_y[start:]]
        if rows is not None:
            block = (self._block if block_operator is None else block_operator) @ self._grad.take(self._block_rows)
            if self._backed_off:
                block = factor[self._block_zone] * block
            step[rows] = block
        return step

    def _back_off(self, residual: np.ndarray) -> None:
        """``ZoneAgent.update``: a zone knocked far outside the problem halves its steps and drops its momentum
        for the rest of the period."""
        knocked = (residual > self.rule.divergence_residual_pu) & (self._step_factor == 1.0)
        if not knocked.any():
            return
        self._step_factor[knocked] = 0.5
        self._backed_off = True
        self._since[knocked] = 0  # t = 1: no momentum in the next step (whatever the previous iterate was)
        self.backoffs[knocked] += 1

    # --- views for tests and reports -----------------------------------------------------------------
    def zone_multipliers(self, zone: int) -> np.ndarray:
        """Zone ``zone``'s multipliers in the per-agent layout (``ZoneAgent.y.data``)."""
        n, z, y = self.n, self.z, self.y
        a, b = self.offsets[zone], self.offsets[zone + 1]
        nu_lower, rho_lower = np.zeros(b - a), np.zeros(b - a)
        nu_lower[self.bess[zone] - a] = y[4 * n + zone]
        rho_lower[self.bess[zone] - a] = y[4 * n + z + zone]
        return np.r_[y[a:b], y[n + a:n + b], y[2 * n + a:2 * n + b], nu_lower, y[3 * n + a:3 * n + b], rho_lower,
                     y[4 * n + 2 * z + zone], y[4 * n + 3 * z + zone]]

    def minimiser(self) -> np.ndarray:
        """(2, N): the last Lagrangian minimiser (P, Q) at every flat node."""
        return self._pq.copy()


class _LinearResponse:
    """Voltages of the LinDistFlow plant at given nodes for BESS setpoints: base voltages plus ``R p + X q``.

    Dense rows of ``[R X]`` at the BESS columns when they are small (``len(nodes) k < dense_entries``), else
    prefix sums over a walk of the tree (:meth:`~grid_sim_node.feeder.Feeder.tree_walk`: the branch flows as
    subtree sums, the voltage drops as root-path sums; linear in the feeder size, without the plant's sparse
    solves, which cost about twice as much at 10,000 buses; a test checks them equal).
    """

    def __init__(self, plant: Plant, nodes: np.ndarray, dense_entries: int = 40_000) -> None:
        self.plant = plant
        feeder = plant.feeder
        self.index = plant.bess_index
        self.nodes = np.asarray(nodes, dtype=np.int64)  # reduced indices of the voltages wanted
        self.dense = len(self.nodes) * len(self.index) < dense_entries
        if self.dense:
            self.sensitivity = np.hstack([feeder.r_columns(self.index), feeder.x_columns(self.index)])[self.nodes]
        else:
            walk, m = feeder.tree_walk(), feeder.m
            # prefix sums of the P and Q injections in preorder, one row each with a leading 0: the flow on
            # branch k is minus its subtree's injection, prefix[first] - prefix[first + size]
            self._prefix = np.zeros((2, m + 1))
            self._inject_at = walk.first[self.index] + 1
            self._from = np.r_[walk.first, m + 1 + walk.first]
            self._to = np.r_[walk.first + walk.size, m + 1 + walk.first + walk.size]
            self._tour = np.zeros(2 * m)
            self._enter, self._leave = walk.enter, walk.leave
            self._enter_at_nodes = walk.enter[self.nodes]
            self._r, self._x = feeder.r, feeder.x
        self.base = np.ones(len(self.nodes))
        self._applied = np.zeros((2, len(self.index)))
        self._applied_flat = self._applied.reshape(-1)

    def begin_period(self) -> None:
        """The voltages without BESS of the plant's current operating point, and its inverters' P range."""
        plant = self.plant
        cfg = plant.cfg
        full = lindistflow(plant.feeder, plant.p_base, plant.q_base, cfg.source_voltage_pu).voltage_pu
        self.base = full[self.nodes + 1]
        self.p_lower, self.p_upper = active_power_bounds(cfg.bess, plant.energy_puh, cfg.control.period_h)
        self.s_sq = cfg.bess.s_max_pu**2

    def voltage(self, p_pu: np.ndarray, q_pu: np.ndarray) -> np.ndarray:
        """The voltages at ``nodes`` with the setpoints applied through the inverter limits, as ``Plant.measure``
        (``battery.limit_setpoints`` with this period's P range; a test checks them equal)."""
        applied = self._applied  # (2, k): the applied P and Q, one vector for the dense product
        p, q = applied[0], applied[1]
        if not math.isfinite(_SUM(p_pu) + _SUM(q_pu)):  # a NaN or an infinity (or an overflow: the same result)
            plant = self.plant
            limited = limit_setpoints(plant.cfg.bess, plant.energy_puh, p_pu, q_pu, plant.cfg.control.period_h)
            p[:], q[:] = limited.p_pu, limited.q_pu
        else:
            np.maximum(p_pu, self.p_lower, out=p)
            np.minimum(p, self.p_upper, out=p)
            q_limit = np.sqrt(np.maximum(self.s_sq - p**2, 0.0))
            np.maximum(q_pu, -q_limit, out=q)
            np.minimum(q, q_limit, out=q)
        if self.dense:
            return self.base + self.sensitivity @ self._applied_flat
        prefix = self._prefix
        prefix.fill(0.0)
        prefix[:, self._inject_at] = applied  # one BESS per node (the config refuses a node listed twice)
        np.cumsum(prefix, axis=1, out=prefix)
        flat = prefix.reshape(-1)
        flows = (flat.take(self._from) - flat.take(self._to)).reshape(2, -1)  # P, Q on every branch
        drop = self._r * flows[0] + self._x * flows[1]  # r P + x Q per branch
        tour = self._tour
        tour[self._enter] = drop
        tour[self._leave] = -drop
        np.cumsum(tour, out=tour)
        return self.base - tour.take(self._enter_at_nodes)


class BatchedRunner:
    """One zone mode of one feeder in process with the batched kernel; the interface of ``ModeRunner``."""

    def __init__(self, cfg: SystemConfig, feeder: Feeder, mode: str, plant_model: str, soc_initial: float,
                 injections: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None,
                 n_periods: int | None = None, dense_below: int = DENSE_BELOW) -> None:
        from bess_dist_ctrl.control.inprocess import step_rule  # inprocess chooses this runner: import it late

        if mode not in ZONE_MODES:
            raise ConfigError("mode", "mode", f"the batched kernel runs the zone modes {ZONE_MODES}, got {mode!r}")
        self.cfg, self.mode = cfg, mode
        self.plant = Plant(cfg, feeder, plant_model, soc_initial)
        self.injections = injections
        self.n_periods = n_periods
        self.period = -1
        models = build_zone_models(cfg, feeder)
        self.zones = BatchedZones(models, step_rule(cfg, mode), [ZoneLimits.from_config(mo, cfg) for mo in models],
                                  DualBounds.from_config(cfg, feeder), dense_below)
        self._response = _LinearResponse(self.plant, self.zones.nodes) if plant_model == "lindistflow" else None
        self._v_index = self.zones.nodes + 1  # full-vector positions of the flat nodes

    def run_period(self, p_base: np.ndarray | None = None, q_base: np.ndarray | None = None,
                   record: bool = False) -> PeriodOutcome:
        """Run the next period to its close, as ``ModeRunner.run_period`` does in a loss-free run."""
        from bess_dist_ctrl.control.inprocess import IterationRecord, PeriodOutcome

        t = self.period + 1
        if self.n_periods is not None and t >= self.n_periods:
            raise ProtocolError(f"the case has {self.n_periods} periods; period {t} is beyond it")
        if p_base is None:
            if self.injections is None:
                raise ProtocolError("BatchedRunner: run_period() needs the period's injections")
            p_base, q_base = self.injections(t)
        self.period = t
        plant, zones, stop = self.plant, self.zones, self.cfg.control.stop_rule
        plant.set_operating_point(p_base, q_base)
        zones.begin_period(plant.p_base, plant.q_base, plant.energy_puh)
        fast = self._response is not None and not record
        if fast:
            self._response.begin_period()
        history = []
        low, high = PLAUSIBLE_VOLTAGE_PU
        measurement: PlantMeasurement | None = None
        k = 0
        while True:
            k += 1
            p_sp, q_sp = zones.compute_setpoints()
            if fast:
                v = self._response.voltage(p_sp, q_sp)
            else:
                measurement = plant.measure(p_sp, q_sp)
                v = measurement.voltage_pu[self._v_index]
            if not (low <= _MIN(v) and _MAX(v) <= high):  # as ZoneRound rejects such a measurement
                raise ProtocolError(f"in-process round rejected a message: voltage outside the plausible {low}-{high} "
                                    "p.u.")
            dv, residual = zones.update(v)
            if record:
                voltage = measurement.voltage_pu
                history.append(IterationRecord(k, float(voltage.max()), float(voltage.min()),
                                               measurement.flow.loss_eq13_pu, p_sp, q_sp,
                                               float(np.where(np.isnan(dv), np.inf, dv).max()),
                                               float(np.where(np.isnan(residual), np.inf, residual).max())))
            # the plant's stop rule: every zone's figures met (StopRule.met); a NaN never meets it
            converged = bool(_MAX(dv) < stop.voltage_change_pu and _MAX(residual) < stop.primal_residual_pu)
            if converged or k >= stop.max_iterations:
                # the round that carried these figures to the plant: its setpoints are speculative, not applied,
                # but every zone computed them and took its local step (ZoneRound; the next period starts there)
                zones.compute_setpoints()
                break
        if measurement is None or fast:
            measurement = plant.measure(p_sp, q_sp)
        applied = measurement.applied
        regulation = plant.regulation_cost_pu(applied.p_pu)
        plant.advance(applied)
        return PeriodOutcome(applied.p_pu.copy(), applied.q_pu.copy(), measurement, k, converged, regulation,
                             0.0, history)
