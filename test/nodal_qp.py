"""The period problem assembled a second, independent way, for the tests (issue 11).

The code (``bess_dist_ctrl.control.problem`` / ``central_qp``) reduces the problem to the BESS
set-points with the path matrices ``R = A^-1 D_r A^-T``. Here it is written in the *nodal*
LinDistFlow form instead, from an explicit branch-node incidence matrix built from the bus table's
``parent_node`` column (``config/feeder_ieee37.csv`` as :class:`grid_sim_node.config.BusTable` has it)
and nothing else of the model:

    variables  z = [P_b (k), Q_b (k), P_line (m), Q_line (m), V (m)]
    min   1/2 P_line^T D_r P_line + 1/2 Q_line^T D_x Q_line + K/2 (e + dT P_b)^T R_bb (e + dT P_b)
    s.t.  M^T P_line = p_base + B P_b,  M^T Q_line = q_base + B Q_b      (power balance at every node)
          M V_full = D_r P_line + D_x Q_line,  V_root = V0                (voltage drop on every branch)
          V_lower <= V <= V_upper,  |P_b| <= P_max,  |Q_b| <= sqrt(S^2 - P_max^2),
          E_min <= E - dT P_b <= E_max

with ``M[branch, from] = 1``, ``M[branch, to] = -1`` and ``R_bb[i, j]`` the resistance the root
paths of BESS ``i`` and ``j`` share, summed branch by branch while walking the parents. The KKT
check takes only the code's set-points ``(P_b, Q_b)``; it solves for its own multipliers (the
equality ones free, those of the constraints it finds tight non-negative) and reports the smallest
stationarity residual any such multipliers leave.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import lsq_linear
from scipy.sparse.linalg import spsolve

from grid_sim_node.config import SystemConfig

FAMILIES = ("v_upper", "v_lower", "p_rating", "s_rating", "soc_floor", "soc_ceiling")
TIGHT_PU = 1e-8  # a constraint whose slack is below this counts as tight


@dataclass(frozen=True)
class NodalQP:
    """One period's problem in nodal form: ``min 1/2 z^T H z + g^T z + const``, ``Aeq z = beq``, ``G z <= h``."""

    k: int
    m: int
    hessian: sp.csr_matrix
    linear: np.ndarray
    a_eq: sp.csr_matrix
    b_eq: np.ndarray
    g_in: sp.csr_matrix
    h_in: np.ndarray
    family: np.ndarray  # (rows of G,) name of the constraint family of each inequality row
    unit: np.ndarray  # (rows of G,) BESS (or node, for voltages) index of each row

    def block(self, z: np.ndarray, name: str) -> np.ndarray:
        """One block of ``z``: ``p_bess``, ``q_bess``, ``p_line``, ``q_line`` or ``v``."""
        k, m = self.k, self.m
        start = {"p_bess": 0, "q_bess": k, "p_line": 2 * k, "q_line": 2 * k + m, "v": 2 * k + 2 * m}[name]
        return z[start:start + (k if name.endswith("bess") else m)]


def incidence(cfg: SystemConfig) -> sp.csr_matrix:
    """Branch-node incidence (m branches x n nodes) from the bus table: +1 at the parent, -1 at the node fed."""
    parent = cfg.buses.parent
    n = len(parent)
    fed = np.arange(1, n)
    rows = np.r_[fed - 1, fed - 1]
    cols = np.r_[parent[fed], fed]
    return sp.csr_matrix((np.r_[np.ones(n - 1), -np.ones(n - 1)], (rows, cols)), shape=(n - 1, n))


def shared_path_resistance(cfg: SystemConfig, nodes: tuple[int, ...]) -> np.ndarray:
    """``R_bb``: resistance common to the root paths of each pair of (1-based) nodes, by walking the parents."""
    parent, r = cfg.buses.parent, cfg.buses.r_pu

    def path(node: int) -> set[int]:
        out, j = set(), node - 1
        while parent[j] >= 0:
            out.add(int(j))  # the branch feeding full index j
            j = parent[j]
        return out

    paths = [path(b) for b in nodes]
    return np.array([[sum(r[j] for j in a & b) for b in paths] for a in paths])


def build(cfg: SystemConfig, p_base: np.ndarray, q_base: np.ndarray, energy_puh: np.ndarray) -> NodalQP:
    """Assemble the nodal problem of one period from the configuration and the operating point."""
    n = cfg.buses.n_nodes
    m, bess = n - 1, cfg.bess
    k = len(bess.nodes)
    dt = cfg.control.period_s / 3600.0
    kw = cfg.soc_weight_k
    r, x = cfg.buses.r_pu[1:], cfg.buses.x_pu[1:]
    inc = incidence(cfg)
    m_root, m_rest = inc[:, :1], inc[:, 1:]  # the root column and the other nodes
    place = sp.csr_matrix((np.ones(k), (np.asarray(bess.nodes) - 2, np.arange(k))), shape=(m, k))
    zk, zm, zmk = sp.csr_matrix((k, k)), sp.csr_matrix((m, m)), sp.csr_matrix((m, k))
    r_bb = shared_path_resistance(cfg, bess.nodes)
    energy_ref = 0.5 * (bess.soc_min + bess.soc_max) * bess.energy_capacity_puh  # eq. (4)
    gap = energy_ref - np.asarray(energy_puh, dtype=float)
    hessian = sp.block_diag([kw * dt**2 * r_bb, zk, sp.diags(r), sp.diags(x), zm], format="csr")
    linear = np.r_[kw * dt * (r_bb @ gap), np.zeros(k + 3 * m)]
    a_eq = sp.bmat([
        [-place, zmk, m_rest.T, zm, zm],
        [zmk, -place, zm, m_rest.T, zm],
        [zmk, zmk, -sp.diags(r), -sp.diags(x), m_rest],
    ], format="csr")
    b_eq = np.r_[p_base, q_base, -np.asarray(m_root.toarray()).ravel() * cfg.source_voltage_pu]
    eye_k, eye_m = sp.identity(k), sp.identity(m)
    s_limit = np.sqrt(bess.s_max_pu**2 - bess.p_max_pu**2)  # paper sec. 3.3: the S rating, linearised
    energy = np.asarray(energy_puh, dtype=float)
    e_min, e_max = bess.soc_min * bess.energy_capacity_puh, bess.soc_max * bess.energy_capacity_puh
    rows = [  # (family, rows over z, right-hand side, unit index)
        ("v_upper", sp.hstack([sp.csr_matrix((m, 2 * k + 2 * m)), eye_m]), np.full(m, cfg.v_upper_pu), np.arange(m)),
        ("v_lower", sp.hstack([sp.csr_matrix((m, 2 * k + 2 * m)), -eye_m]), np.full(m, -cfg.v_lower_pu), np.arange(m)),
        ("p_rating", sp.hstack([eye_k, sp.csr_matrix((k, k + 3 * m))]), bess.p_max_pu, np.arange(k)),
        ("p_rating", sp.hstack([-eye_k, sp.csr_matrix((k, k + 3 * m))]), bess.p_max_pu, np.arange(k)),
        ("s_rating", sp.hstack([zk, eye_k, sp.csr_matrix((k, 3 * m))]), s_limit, np.arange(k)),
        ("s_rating", sp.hstack([zk, -eye_k, sp.csr_matrix((k, 3 * m))]), s_limit, np.arange(k)),
        ("soc_floor", sp.hstack([dt * eye_k, sp.csr_matrix((k, k + 3 * m))]), energy - e_min, np.arange(k)),
        ("soc_ceiling", sp.hstack([-dt * eye_k, sp.csr_matrix((k, k + 3 * m))]), e_max - energy, np.arange(k)),
    ]
    return NodalQP(k, m, hessian, linear, a_eq, b_eq, sp.vstack([g for _, g, _, _ in rows], format="csr"),
                   np.concatenate([h for _, _, h, _ in rows]),
                   np.concatenate([[f] * len(h) for f, _, h, _ in rows]), np.concatenate([u for *_, u in rows]))


def elastic(qp: NodalQP, penalty: float, curvature: float) -> NodalQP:
    """``qp`` with the band made elastic: a slack ``s >= 0`` per node, ``V_lower - s <= V <= V_upper + s``, and
    ``penalty * sum(s) + curvature / 2 * sum(s^2)`` added to the objective. ``z`` gets the slacks appended."""
    m = qp.m
    n_z = qp.hessian.shape[0]
    band = np.isin(qp.family, ("v_upper", "v_lower"))
    s_cols = sp.csr_matrix((np.full(int(band.sum()), -1.0), (np.flatnonzero(band), qp.unit[band])),
                           shape=(len(qp.family), m))
    g_in = sp.bmat([[qp.g_in, s_cols], [sp.csr_matrix((m, n_z)), -sp.identity(m)]], format="csr")
    return NodalQP(qp.k, m, sp.block_diag([qp.hessian, curvature * sp.identity(m)], format="csr"),
                   np.r_[qp.linear, np.full(m, penalty)], sp.hstack([qp.a_eq, sp.csr_matrix((qp.a_eq.shape[0], m))],
                                                                   format="csr"),
                   qp.b_eq, g_in, np.r_[qp.h_in, np.zeros(m)], np.r_[qp.family, ["slack"] * m],
                   np.r_[qp.unit, np.arange(m)])


def complete_elastic(qp: NodalQP, cfg: SystemConfig, p_bess: np.ndarray, q_bess: np.ndarray) -> np.ndarray:
    """:func:`complete` for an :func:`elastic` problem: the slacks are the band violations."""
    k, m = qp.k, qp.m
    a = qp.a_eq.tocsc()[:, :2 * k + 3 * m]
    rest = spsolve(a[:, 2 * k:], qp.b_eq - a[:, :k] @ p_bess - a[:, k:2 * k] @ q_bess)
    v = rest[2 * m:]
    return np.r_[p_bess, q_bess, rest, np.maximum(np.maximum(v - cfg.v_upper_pu, cfg.v_lower_pu - v), 0.0)]


def complete(qp: NodalQP, p_bess: np.ndarray, q_bess: np.ndarray) -> np.ndarray:
    """The whole ``z`` for given BESS set-points: flows and voltages from the equality constraints."""
    k = qp.k
    a = qp.a_eq.tocsc()
    rest = spsolve(a[:, 2 * k:], qp.b_eq - a[:, :k] @ p_bess - a[:, k:2 * k] @ q_bess)
    return np.r_[p_bess, q_bess, rest]


def unconstrained(qp: NodalQP) -> np.ndarray:
    """Minimiser under the equality constraints only (no band, rating or SoC limit): one KKT linear solve."""
    kkt = sp.bmat([[qp.hessian, qp.a_eq.T], [qp.a_eq, None]], format="csc")
    return spsolve(kkt, np.r_[-qp.linear, qp.b_eq])[:qp.hessian.shape[0]]


@dataclass(frozen=True)
class KKTReport:
    """How well a point satisfies the KKT conditions of a :class:`NodalQP`."""

    stationarity: float  # smallest max-abs residual of grad f + Aeq^T lam + G_tight^T mu over lam free, mu >= 0
    primal: float  # largest violation of an equality or inequality constraint
    gradient_scale: float  # max |grad f| at the point, for scale
    tight: dict[str, np.ndarray]  # family -> unit indices with a tight constraint
    binding: dict[str, np.ndarray]  # family -> unit indices whose multiplier is positive (beyond noise)
    multipliers: np.ndarray  # mu of the tight rows
    tight_rows: np.ndarray

    @property
    def tight_families(self) -> set[str]:
        return {f for f, units in self.tight.items() if len(units)}

    @property
    def binding_families(self) -> set[str]:
        return {f for f, units in self.binding.items() if len(units)}


def kkt(qp: NodalQP, z: np.ndarray, tight_pu: float = TIGHT_PU) -> KKTReport:
    """KKT residuals of ``z`` with multipliers of the test's own (least squares with sign bounds)."""
    grad = qp.hessian @ z + qp.linear
    slack = qp.h_in - qp.g_in @ z
    primal = max(float(np.max(np.abs(qp.a_eq @ z - qp.b_eq))), float(np.max(np.maximum(-slack, 0.0))))
    tight_rows = np.flatnonzero(slack < tight_pu)
    n_eq = qp.a_eq.shape[0]
    system = sp.hstack([qp.a_eq.T, qp.g_in[tight_rows].T], format="csr")
    lower = np.r_[np.full(n_eq, -np.inf), np.zeros(len(tight_rows))]
    sol = lsq_linear(system.toarray(), -grad, bounds=(lower, np.full(n_eq + len(tight_rows), np.inf)),
                     method="bvls", tol=1e-14, lsmr_tol="auto")
    mu = sol.x[n_eq:]
    residual = float(np.max(np.abs(system @ sol.x + grad)))
    noise = 1e-6 * max(float(np.max(np.abs(grad))), 1e-12)
    tight = {f: np.unique(qp.unit[tight_rows][qp.family[tight_rows] == f]) for f in FAMILIES}
    strong = tight_rows[mu > noise]
    binding = {f: np.unique(qp.unit[strong][qp.family[strong] == f]) for f in FAMILIES}
    return KKTReport(residual, primal, float(np.max(np.abs(grad))), tight, binding, mu, tight_rows)
