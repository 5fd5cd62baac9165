"""Zones: the part of the feeder each BESS controller owns, and what it knows of it.

A zone agent knows, for the nodes of its own zone only: the rows of the tree Laplacians
``R^-1 = A^T D_r^-1 A`` and ``X^-1 = A^T D_x^-1 A`` (its own branches and the branches that cross
into adjacent zones), and the path impedance from the substation to each of its nodes (the
Thevenin impedance a utility publishes per node). It never holds R, X or another zone's data;
across a boundary it receives only the multipliers at the adjacent nodes of adjacent zones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bess_msgs_py import topics
from grid_sim_node.config import SystemConfig
from grid_sim_node.feeder import Feeder
from grid_sim_node.numbering import ROOT_NODE, node_number, node_numbers, reduced_index


@dataclass(frozen=True)
class ZoneModel:
    """Everything one zone agent knows about the network."""

    zone_id: int  # position of the BESS in config ``bess.nodes``
    bess_node: int  # 1-based node number of the zone's BESS
    nodes: np.ndarray  # reduced indices (node number - 2) of the zone's non-root nodes, sorted
    bess_local: int  # position of the BESS node within ``nodes``
    boundary_local: np.ndarray  # positions within ``nodes`` of nodes adjacent to another zone
    remote_nodes: np.ndarray  # reduced indices of the adjacent nodes in other zones
    remote_zone: np.ndarray  # zone id owning each remote node
    lap_r: np.ndarray  # (nz, nz + nr) rows of R^-1, columns [own nodes, remote nodes]
    lap_x: np.ndarray  # (nz, nz + nr) rows of X^-1
    path_r: np.ndarray  # (nz,) R_jj: path resistance from the root
    path_x: np.ndarray  # (nz,) X_jj

    @property
    def neighbour_zones(self) -> tuple[int, ...]:
        return tuple(sorted(set(int(z) for z in self.remote_zone)))

    @property
    def node_numbers(self) -> list[int]:
        """1-based node numbers of the zone's nodes (the root excluded)."""
        return node_numbers(self.nodes)

    @property
    def boundary_node_numbers(self) -> list[int]:
        """Node numbers of the zone's nodes that are adjacent to another zone (its packet's nodes)."""
        return node_numbers(self.nodes[self.boundary_local])

    def remote_node_numbers_of(self, zone_id: int) -> set[int]:
        """Node numbers a packet of adjacent zone ``zone_id`` must carry: its nodes adjacent to this zone."""
        return {node_number(v) for v, z in zip(self.remote_nodes, self.remote_zone, strict=True) if z == zone_id}


def zone_of_node(cfg: SystemConfig) -> np.ndarray:
    """Zone id of every reduced node index (root excluded)."""
    owner = np.full(cfg.buses.n_nodes - 1, -1)
    for zone_id, bess_node in enumerate(cfg.bess.nodes):
        nodes = [v for v in cfg.zones[bess_node] if v != ROOT_NODE]
        owner[reduced_index(nodes)] = zone_id
    return owner


def zone_node_numbers(cfg: SystemConfig) -> dict[int, list[int]]:
    """BESS node -> the node numbers of its zone, the root excluded (what its measurement carries)."""
    return {b: [v for v in cfg.zones[b] if v != ROOT_NODE] for b in cfg.bess.nodes}


def build_zone_models(cfg: SystemConfig, feeder: Feeder) -> list[ZoneModel]:
    """Cut the feeder into the zone models of the configuration."""
    return cut_zones(feeder, zone_of_node(cfg), cfg.bess.nodes)


def cut_zones(feeder: Feeder, owner: np.ndarray, bess_nodes: tuple[int, ...] | list[int]) -> list[ZoneModel]:
    """Zone models for an assignment ``owner`` (zone id per reduced node) and one BESS node per zone."""
    adj = feeder.neighbours()
    lap_r = feeder.laplacian(1.0 / feeder.r).tocsr()
    lap_x = feeder.laplacian(1.0 / feeder.x).tocsr()
    path_r = feeder.path_resistance()
    path_x = feeder.path_reactance()
    models = []
    for zone_id, bess_node in enumerate(bess_nodes):
        nodes = np.flatnonzero(owner == zone_id)
        remote = sorted({v for u in nodes for v in adj[u] if owner[v] != zone_id})
        remote_arr = np.asarray(remote, dtype=np.int64)
        boundary = [i for i, u in enumerate(nodes) if any(owner[v] != zone_id for v in adj[u])]
        cols = np.r_[nodes, remote_arr].astype(np.int64)
        models.append(ZoneModel(
            zone_id=zone_id,
            bess_node=bess_node,
            nodes=nodes,
            bess_local=int(np.flatnonzero(nodes == reduced_index(bess_node))[0]),
            boundary_local=np.asarray(boundary, dtype=np.int64),
            remote_nodes=remote_arr,
            remote_zone=owner[remote_arr] if len(remote_arr) else np.zeros(0, dtype=np.int64),
            lap_r=lap_r[nodes][:, cols].toarray(),
            lap_x=lap_x[nodes][:, cols].toarray(),
            path_r=path_r[nodes],
            path_x=path_x[nodes],
        ))
    return models


def feeder_links(cfg: SystemConfig) -> list[tuple[str, str]]:
    """Every (node, node) pair of one feeder that exchanges authenticated packets."""
    links = [(topics.PLANT_NODE, topics.zone_node(b)) for b in cfg.bess.nodes]
    links.append((topics.PLANT_NODE, topics.CENTRAL_NODE))
    for model in build_zone_models(cfg, Feeder(cfg.buses)):
        for z in model.neighbour_zones:
            nb = cfg.bess.nodes[z]
            if model.bess_node < nb:
                links.append((topics.zone_node(model.bess_node), topics.zone_node(nb)))
    return links
