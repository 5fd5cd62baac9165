"""Packets a stranger on the ROS domain injects, for the fault campaigns (in-process and over DDS).

Each injector maps the round under way ``(period, iteration)`` to ``(relative topic, message or
CDR bytes)`` pairs: well-formed packets keyed ahead of the round, with absurd values, a forged hold,
unsigned packets and packets signed with an earlier run's keys (as if replayed from its bag).
BESS 25 is the victim, 21 (its neighbour zone 16's neighbour) the impersonated zone.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bess_msgs_py import topics
from bess_msgs_py.auth import Authenticator, create_keystore
from bess_msgs_py.messages import Multipliers, Setpoint
from grid_sim_node.config import SystemConfig
from grid_sim_node.zones import feeder_links

Injector = Callable[[int, int], list[tuple[str, object]]]


def forged_packets(kind: str) -> Injector:
    """Packets a stranger injects once per period (``kind`` future, absurd or hold), keyed to the round
    under way or beyond it."""
    victim, nb = 25, 21

    def inject(t: int, k: int) -> list[tuple[str, object]]:
        if kind == "future":
            return [(topics.multipliers(nb), Multipliers(t, k + 40, 0.0, [19, 20], np.full(2, 0.05), np.zeros(2))),
                    (topics.setpoint(victim), Setpoint(t + 3, 1, 0.0, 0.1, 0.0, 0.0, 0.0))]
        if kind == "absurd":
            return [(topics.multipliers(nb), Multipliers(t, k, 0.0, [19, 20], np.full(2, 1e6), np.full(2, -1e6))),
                    (topics.setpoint(victim), Setpoint(t, k, 0.0, 50.0, 50.0, 0.0, 0.0))]
        return [(topics.setpoint(victim), Setpoint(t, 0, 0.0, 50.0, 50.0, 0.0, 0.0))]  # forged hold

    return inject


def stranger_packets(cfg: SystemConfig, kind: str) -> Injector:
    """Well-formed packets keyed to the round under way (``kind`` unsigned or replayed), either unsigned or
    signed with an earlier run's keys (as if replayed from its bag): a setpoint driving BESS 25 hard and a
    neighbour packet to zone 16."""
    earlier: dict[str, Authenticator] = {}
    if kind == "replayed":
        directory = Path(tempfile.mkdtemp(prefix="bess_faults_earlier_"))
        create_keystore(directory, feeder_links(cfg))
        earlier = {n: Authenticator.load(directory, n) for n in ("bess_ctrl_25", "bess_ctrl_21")}

    def inject(t: int, k: int) -> list[tuple[str, object]]:
        sp = Setpoint(t, k, 0.0, 0.2, 0.15, 0.0, 0.0)
        mm = Multipliers(t, k + 1, 0.0, [19], np.full(1, 0.05), np.zeros(1))
        if kind == "unsigned":
            return [(topics.setpoint(25), sp.to_cdr()), (topics.multipliers(21), mm.to_cdr())]
        return [(topics.setpoint(25), earlier["bess_ctrl_25"].sign(topics.setpoint(25), *sp.dims_and_data(),
                                                                    [topics.PLANT_NODE])),
                (topics.multipliers(21), earlier["bess_ctrl_21"].sign(topics.multipliers(21), *mm.dims_and_data(),
                                                                       [topics.zone_node(16)]))]

    return inject
