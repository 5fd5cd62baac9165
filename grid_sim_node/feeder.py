"""The radial feeder as sparse operators (a network as data plus solvers over it).

Indexing: node 0 is the root (slack, held at V0). Every other node ``k`` is fed by exactly one
branch, also numbered ``k``; the reduced vectors used by the operators have length ``m = n - 1``
and entry ``k - 1`` for node/branch ``k``. Nodes are in topological order (parent before child).

With the reduced incidence matrix ``A`` (``A[k, k] = 1``, ``A[k, parent(k)] = -1``) the
LinDistFlow relations of the paper, eqs. (8)-(10), read

    A^T P_line = -p,   A V = V0 a - (D_r P_line + D_x Q_line)

so ``V = V0 + R p + X q`` with ``R = A^-1 D_r A^-T``, ``X = A^-1 D_x A^-T``, and the inverses
``R^-1 = A^T D_r^-1 A``, ``X^-1 = A^T D_x^-1 A`` are sparse weighted tree Laplacians.
``p`` and ``q`` are net injections into the grid (generation minus load).
Every solve is a triangular sparse solve, linear in n. Below ``DENSE_BELOW`` nodes the feeder also
keeps the path matrix ``A^-1`` (0/1 entries: branch ``j`` lies on the root path of node ``k``) as a
dense array and applies it and its transpose by matrix products instead: on IEEE 37 a product costs
1.4 us against 6-7 us for the call of a sparse solve, and the power flows make several per sweep.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from grid_sim_node.config import BessSpec, BusTable, SystemConfig
from grid_sim_node.numbering import node_number, node_numbers

DENSE_BELOW = 200  # feeders of fewer nodes than this apply their path matrix dense (see the module docstring)


@dataclass(frozen=True)
class TreeWalk:
    """A depth-first walk of the feeder's tree, in reduced numbering.

    Node ``k``'s subtree is the preorder range ``first[k] : first[k] + size[k]``, so a subtree sum (the flow
    on branch ``k``) is a difference of two prefix sums in preorder. In the Euler tour (``2 m`` steps) the walk
    enters ``k`` at step ``enter[k]`` and leaves it at ``leave[k]``; with ``+w`` at every entry and ``-w`` at
    every exit, the prefix sum at ``enter[k]`` is the sum of ``w`` along the root path of ``k``. Both are numpy
    prefix sums, linear in the feeder size, without a sparse solve.
    """

    first: np.ndarray
    size: np.ndarray
    enter: np.ndarray
    leave: np.ndarray


@dataclass
class Feeder:
    """Sparse operators of a radial feeder built from a :class:`BusTable`."""

    buses: BusTable

    def __post_init__(self) -> None:
        parent = self.buses.parent
        n = len(parent)
        m = n - 1
        rows = np.arange(m)
        child = np.arange(1, n)
        has_parent = parent[child] > 0
        data = np.r_[np.ones(m), -np.ones(has_parent.sum())]
        ii = np.r_[rows, rows[has_parent]]
        jj = np.r_[rows, parent[child][has_parent] - 1]
        self.incidence = sp.csc_matrix((data, (ii, jj)), shape=(m, m))
        self._lu = splu(self.incidence, permc_spec="NATURAL", diag_pivot_thresh=0.0)
        self.r = self.buses.r_pu[1:].copy()
        self.x = self.buses.x_pu[1:].copy()
        # parent index in reduced numbering, -1 where the parent is the root
        self.parent_reduced = parent[1:] - 1
        self._path: np.ndarray | None = None  # dense A^-1 (rows: nodes, columns: branches) on small feeders
        self._flows: np.ndarray | None = None  # its transpose A^-T, C-contiguous
        if n < DENSE_BELOW:
            path = np.zeros((m, m))
            for k in range(m):  # walk up from every node: exact 0/1 entries, parents before children
                j = k
                while j >= 0:
                    path[k, j] = 1.0
                    j = self.parent_reduced[j]
            self._path = path
            self._flows = np.ascontiguousarray(path.T)

    @property
    def n_nodes(self) -> int:
        return self.buses.n_nodes

    @property
    def m(self) -> int:
        """Number of non-root nodes (= number of branches)."""
        return self.buses.n_nodes - 1

    # --- flows and voltages -------------------------------------------------------------------
    def branch_flows(self, injection: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
        """Flow on each branch towards its node: solve ``A^T F = -injection + extra`` (one column per column
        of ``injection``, shape (m,) or (m, k))."""
        rhs = -injection if extra is None else extra - injection
        if self._flows is not None:
            return self._flows @ rhs
        return self._lu.solve(np.ascontiguousarray(rhs, dtype=float), trans="T")

    def path_sum(self, per_branch: np.ndarray) -> np.ndarray:
        """Sum of a per-branch quantity along the path from the root to each node: ``A^-1 v``."""
        if self._path is not None:
            return self._path @ per_branch
        return self._lu.solve(np.ascontiguousarray(per_branch, dtype=float))

    def apply_r(self, p: np.ndarray) -> np.ndarray:
        """``R p`` (the voltage rise from active injections ``p``) in linear time."""
        return self.path_sum(-self.r * self.branch_flows(p))

    def apply_x(self, q: np.ndarray) -> np.ndarray:
        """``X q`` in linear time."""
        return self.path_sum(-self.x * self.branch_flows(q))

    def r_columns(self, nodes_reduced: np.ndarray) -> np.ndarray:
        """Columns of R for the given reduced node indices, as an (m, k) array."""
        return self._columns(self.r, nodes_reduced)

    def r_block(self, nodes_reduced: np.ndarray) -> np.ndarray:
        """R restricted to the given reduced node indices (rows and columns), as a (k, k) array."""
        return self.r_columns(nodes_reduced)[nodes_reduced]

    def x_columns(self, nodes_reduced: np.ndarray) -> np.ndarray:
        """Columns of X for the given reduced node indices, as an (m, k) array."""
        return self._columns(self.x, nodes_reduced)

    def _columns(self, d: np.ndarray, cols: np.ndarray) -> np.ndarray:
        unit = np.zeros((self.m, len(cols)))
        unit[cols, np.arange(len(cols))] = 1.0
        flows = self._lu.solve(unit, trans="T")
        return self._lu.solve(d[:, None] * flows)

    def path_resistance(self) -> np.ndarray:
        """Diagonal of R: resistance of the path from the root to each node."""
        return self.path_sum(self.r)

    def path_reactance(self) -> np.ndarray:
        """Diagonal of X: reactance of the path from the root to each node."""
        return self.path_sum(self.x)

    def laplacian(self, weight_per_branch: np.ndarray) -> sp.csr_matrix:
        """Grounded tree Laplacian ``A^T diag(w) A``; ``w = 1/r`` gives ``R^-1``."""
        a = self.incidence
        return (a.T @ sp.diags(weight_per_branch) @ a).tocsr()

    def tree_walk(self) -> TreeWalk:
        """The depth-first walk of the tree (:class:`TreeWalk`), children in node order."""
        m, parent = self.m, self.parent_reduced
        children: list[list[int]] = [[] for _ in range(m + 1)]  # entry m: the root's
        for k in range(m):
            children[int(parent[k]) if parent[k] >= 0 else m].append(k)
        first, size = np.zeros(m, dtype=np.int64), np.ones(m, dtype=np.int64)
        enter, leave = np.zeros(m, dtype=np.int64), np.zeros(m, dtype=np.int64)
        for k in range(m - 1, -1, -1):  # children after parents: sizes from the leaves up
            if parent[k] >= 0:
                size[parent[k]] += size[k]
        order, step = 0, 0
        stack: list[tuple[int, bool]] = [(k, False) for k in reversed(children[m])]
        while stack:
            k, done = stack.pop()
            if done:
                leave[k] = step
            else:
                first[k], enter[k] = order, step
                order += 1
                stack.append((k, True))
                stack.extend((c, False) for c in reversed(children[k]))
            step += 1
        return TreeWalk(first, size, enter, leave)

    def neighbours(self) -> list[list[int]]:
        """Adjacency lists in reduced numbering (the root excluded)."""
        adj: list[list[int]] = [[] for _ in range(self.m)]
        for k, p in enumerate(self.parent_reduced):
            if p >= 0:
                adj[k].append(int(p))
                adj[int(p)].append(k)
        return adj


def synthetic_buses(n_nodes: int, seed: int = 0) -> BusTable:
    """A random radial feeder of ``n_nodes`` nodes for scaling benchmarks.

    Branch impedances are drawn from the IEEE 37 range and scaled down with the feeder size so
    voltages stay plausible; parents are chosen among recent nodes, giving long laterals.
    """
    rng = np.random.default_rng(seed)
    parent = np.empty(n_nodes, dtype=np.int64)
    parent[0] = -1
    for k in range(1, n_nodes):
        parent[k] = rng.integers(max(0, k - 8), k)
    scale = 37.0 / n_nodes
    r = np.r_[0.0, rng.uniform(1e-3, 1e-2, n_nodes - 1) * scale]
    x = np.r_[0.0, rng.uniform(5e-4, 5e-3, n_nodes - 1) * scale]
    p_load = np.r_[0.0, rng.uniform(0.0, 0.15, n_nodes - 1) * scale]
    return BusTable(
        ieee_bus=tuple(f"s{k}" for k in range(n_nodes)),
        parent=parent,
        r_pu=r,
        x_pu=x,
        p_load_peak_pu=p_load,
        q_load_peak_pu=0.5 * p_load,
    )


def synthetic_system(cfg: SystemConfig, n_nodes: int, zone_size: int) -> tuple[SystemConfig, Feeder]:
    """``cfg`` on the synthetic feeder of ``n_nodes`` nodes (:func:`synthetic_buses`, seed ``n_nodes``), cut into
    connected zones of up to ``zone_size`` nodes grown in topological order (a child joins its parent's zone until
    it is full), one small BESS at each zone's first node; no PV, source at 1 p.u. For scaling benchmarks and
    tests."""
    buses = synthetic_buses(n_nodes, seed=n_nodes)
    feeder = Feeder(buses)
    owner = np.zeros(feeder.m, dtype=np.int64)
    sizes: list[int] = []
    bess = []
    for k in range(feeder.m):
        parent = feeder.parent_reduced[k]
        if parent >= 0 and sizes[owner[parent]] < zone_size:
            owner[k] = owner[parent]
            sizes[owner[k]] += 1
        else:
            owner[k] = len(sizes)
            sizes.append(1)
            bess.append(node_number(k))
    z = len(sizes)
    spec = BessSpec(nodes=tuple(bess), p_max_pu=np.full(z, 0.05), s_max_pu=np.full(z, np.hypot(0.05, 0.03)),
                    energy_capacity_puh=np.ones(z), soc_min=np.full(z, 0.1), soc_max=np.ones(z))
    zones = {b: tuple(node_numbers(np.flatnonzero(owner == i))) for i, b in enumerate(bess)}
    return replace(cfg, buses=buses, bess=spec, zones=zones, pv_nodes=(), source_voltage_pu=1.0), feeder
