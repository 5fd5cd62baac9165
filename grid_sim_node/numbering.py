"""Node numbering, in one place.

Node numbers are the 1-based numbers of ``config/feeder_ieee37.csv``; node 1 is the root (slack).
Arrays come in two lengths:

- *full* arrays (length ``n``, e.g. node voltages) are indexed by ``node - 1``;
- *reduced* arrays (length ``m = n - 1``: injections, branches, the operators of
  :mod:`grid_sim_node.feeder`) leave the root out and are indexed by ``node - 2``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

ROOT_NODE = 1
_REDUCED_OFFSET = 2  # node number of reduced index 0
_FULL_OFFSET = 1  # node number of full index 0


def reduced_index(nodes: Sequence[int] | np.ndarray | int) -> np.ndarray:
    """Reduced index (into injection and branch arrays) of node numbers ``nodes`` (root excluded)."""
    return np.asarray(nodes, dtype=np.int64) - _REDUCED_OFFSET


def full_index(nodes: Sequence[int] | np.ndarray | int) -> np.ndarray:
    """Index into a full per-node array (voltages) of node numbers ``nodes``."""
    return np.asarray(nodes, dtype=np.int64) - _FULL_OFFSET


def node_numbers(reduced: Sequence[int] | np.ndarray) -> list[int]:
    """Node numbers of reduced indices."""
    return [int(k) + _REDUCED_OFFSET for k in np.asarray(reduced).ravel()]


def node_number(reduced: int | np.integer) -> int:
    """Node number of one reduced index."""
    return int(reduced) + _REDUCED_OFFSET


def reduced_to_full(reduced: np.ndarray) -> np.ndarray:
    """Full index of reduced indices: where a reduced node's voltage sits in a full voltage array."""
    return np.asarray(reduced, dtype=np.int64) + (_REDUCED_OFFSET - _FULL_OFFSET)
