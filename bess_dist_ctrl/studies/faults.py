"""Fault campaign: the round machines under a seeded, deterministic fault schedule.

    python -m bess_dist_ctrl.faults --transport inprocess [--scenario NAME ...] [--periods N] --json

``inprocess`` runs the plant's and the zones' round machines of :mod:`bess_dist_ctrl.control.inprocess`
over a simulated network with a virtual steady clock: every message takes ``latency_s`` plus the
schedule's delay, and may be dropped, duplicated or reordered; zones and the plant can be killed
and restarted; forged, future-keyed and absurd packets are injected. Deadlines fire as events when
the virtual clock passes them, so a 2 s deadline costs no wall time. The stretch of the day runs
over the PV peak (periods 690.. of the 24-hour case, 11:30 on).

Each scenario is compared with the same periods without faults (``baseline_*``) and with every
BESS in local fallback (``fallback_*``: the inverters' own volt-var, no controller at all).

``ros`` runs the scenarios with real processes (:mod:`bess_dist_ctrl.ros.campaign`); its rows get the
same in-process references.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import random
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bess_dist_ctrl.control.injections import Injector, forged_packets, stranger_packets
from bess_dist_ctrl.control.inprocess import zone_rounds
from bess_dist_ctrl.control.rounds import ZoneRound
from bess_msgs_py import topics
from bess_msgs_py.auth import Authenticator, create_keystore
from bess_msgs_py.errors import BessError, MessageRejected
from bess_msgs_py.messages import Multipliers, Setpoint, ZoneMeasurement
from bess_msgs_py.protocol import OPTIMISED
from grid_sim_node.choices import DISTRIBUTED
from grid_sim_node.config import SystemConfig, load_system
from grid_sim_node.feeder import Feeder
from grid_sim_node.limits import over_voltage, under_voltage
from grid_sim_node.plant import Plant
from grid_sim_node.rounds import PeriodClosed, PlantRound, PlantRoundSettings, Rejected, Send
from grid_sim_node.scenario import period_injections
from grid_sim_node.zones import feeder_links

START_PERIOD = 690  # 11:30 with 60 s periods: the stretch contains the PV peak
LATENCY_S = 0.001  # one message's trip through the simulated network, s
TICK_S = 0.05  # the machines' deadline checks while nothing arrives, s (the nodes' timers do the same)
ROUND_DEADLINE_S = 2.0  # plant: wait for a round's setpoints, s
RESEND_AFTER_S = 0.25  # plant: repeat a late round's opening messages every this long, s
NEIGHBOUR_TIMEOUT_S = 1.0  # zone: wait for a neighbour's multipliers, s (below the plant's deadline)
PLANT_TIMEOUT_S = 10.0  # zone: the plant's watchdog, s
CATCH_UP_S = 0.3  # zone: after a lost plant, follow its newest measurement of this long, s
DEFAULT_PERIODS = {"inprocess": 60, "ros": 20}  # the stretch's default length per transport (ROS runs in wall time)
PERIOD_CAP_S = 600.0  # virtual time after which a period that has not closed counts as stalled, s


@dataclass
class Schedule:
    """A seeded fault schedule; periods are counted from the start of the stretch."""

    drop: float = 0.0  # probability that a message is lost
    delay_s: float = 0.0  # extra latency of every message, s
    duplicate: float = 0.0  # probability that a message is delivered twice
    reorder_s: float = 0.0  # random extra latency up to this, s (messages overtake each other)
    kill: tuple[int, int, int] | None = None  # (BESS node, killed at period, restarted at period)
    silent_multipliers: int | None = None  # BESS node whose multipliers never arrive
    plant_down: tuple[int, float] | None = None  # (period, seconds the plant is away before it restarts)
    deactivate: tuple[int, int, int] | None = None  # (BESS node, deactivated at period, activated at period)
    inject: Injector | None = None  # (period, iteration) -> [(topic, message or CDR bytes)] injected once a period
    authenticated: bool = False  # every round packet carries HMAC tags (bess_msgs_py.auth), checked on delivery


@dataclass
class Outcome:
    """What a scenario did, as the campaign reports it."""

    name: str
    periods: int = 0
    stalled: bool = False
    setpoints_beyond_ratings: int = 0
    v_max_pu: list[float] = field(default_factory=list)
    v_min_pu: list[float] = field(default_factory=list)
    modes: list[tuple[int, ...]] = field(default_factory=list)
    rejected: int = 0
    deadlines_missed: int = 0
    resent_rounds: int = 0  # rounds whose opening the plant had to repeat (a message of it was lost or late)
    ignored: int = 0  # setpoints the plant ignored as identical duplicates or late (counted, not rejections)


class SimulatedFeeder:
    """The plant round and the zone rounds of one feeder over a simulated network with a virtual clock."""

    def __init__(self, cfg: SystemConfig, schedule: Schedule, seed: int, with_zones: bool = True) -> None:
        self.cfg, self.schedule = cfg, schedule
        self.rng = random.Random(seed)
        self.feeder = Feeder(cfg.buses)
        self.plant = Plant(cfg, self.feeder, "lindistflow", cfg.day_soc_initial)
        self.offset = 0  # a restarted plant numbers its periods from 0 again
        self.plant_round = self._new_plant_round()
        self.zones: dict[int, ZoneRound | None] = {}
        if with_zones:
            for z in zone_rounds(cfg, self.feeder, DISTRIBUTED):
                z.neighbour_timeout_s, z.plant_timeout_s = NEIGHBOUR_TIMEOUT_S, PLANT_TIMEOUT_S
                z.authenticated, z.catch_up_s = schedule.authenticated, CATCH_UP_S
                self.zones[z.bess_node] = z
        self.neighbours_of = {b: [nb for nb, z in self.zones.items() if z is not None and b in z.neighbours]
                              for b in cfg.bess.nodes}
        self.now = 0.0
        self._queue: list[tuple[float, int, str, object]] = []
        self._seq = itertools.count()
        self.outcome = Outcome("")
        self.rejected_extra = 0  # rejections by machines that were later killed, and by the wire
        self.keystore: Path | None = None
        self.auth: dict[str, Authenticator] = {}
        if schedule.authenticated:  # one keystore for the run, one authenticator per node, as the nodes load them
            self.keystore = Path(tempfile.mkdtemp(prefix="bess_faults_keys_"))
            create_keystore(self.keystore, feeder_links(cfg))
            nodes = [topics.PLANT_NODE, *(topics.zone_node(b) for b in cfg.bess.nodes)]
            self.auth = {n: Authenticator.load(self.keystore, n) for n in nodes}

    def _new_plant_round(self) -> PlantRound:
        settings = PlantRoundSettings.from_config(self.cfg, DISTRIBUTED, None, ROUND_DEADLINE_S, RESEND_AFTER_S)
        return PlantRound(self.plant, settings,
                          lambda t: period_injections(self.cfg, START_PERIOD + self.offset + t))

    # --- the network --------------------------------------------------------------------------------
    def _send(self, actions: list) -> None:
        s = self.schedule
        for a in actions:
            if isinstance(a, Send):
                if isinstance(a.message, Setpoint) and not self._within_ratings(a):
                    self.outcome.setpoints_beyond_ratings += 1
                if a.topic == topics.multipliers(s.silent_multipliers or -1):
                    continue
                payload = self._signed(a) if self.auth else a.message
                copies = 1 + (self.rng.random() < s.duplicate)
                for _ in range(copies):
                    if self.rng.random() < s.drop:
                        continue
                    at = self.now + LATENCY_S + s.delay_s + self.rng.uniform(0.0, s.reorder_s)
                    heapq.heappush(self._queue, (at, next(self._seq), a.topic, payload))
            elif isinstance(a, PeriodClosed):
                self._closed = a
            elif isinstance(a, Rejected):
                pass  # counted by the machine that rejected it
            elif type(a).__name__ == "DeadlineMissed":
                self.outcome.deadlines_missed += 1

    def _within_ratings(self, send: Send) -> bool:
        unit = self.cfg.bess.nodes.index(int(send.topic.split("_")[1].split("/")[0]))
        return self.plant.within_ratings(send.message.p_setpoint_pu, send.message.q_setpoint_pu, unit)

    def _signed(self, send: Send) -> bytes | object:
        """The wire form of a round packet: tagged by its sender for its receivers (as the nodes' Wire does)."""
        if not (send.topic.endswith(("/setpoint", "/multipliers")) or send.topic.startswith("grid/zone_")):
            return send.message  # not a round packet: travels untagged
        bess = int(send.topic.split("_")[1].split("/")[0])
        if send.topic.endswith("/setpoint"):
            sender, receivers = topics.zone_node(bess), [topics.PLANT_NODE]
        elif send.topic.endswith("/multipliers"):
            sender, receivers = topics.zone_node(bess), [topics.zone_node(nb) for nb in self.neighbours_of[bess]]
        else:
            sender, receivers = topics.PLANT_NODE, [topics.zone_node(bess)]
        return self.auth[sender].sign(send.topic, *send.message.dims_and_data(), receivers)

    def _opened(self, topic: str, payload: object, receiver: str, sender: str, kind: type) -> object | None:
        """The message a receiver acts on, or None if the wire rejects it (unauthenticated, forged, replayed)."""
        if not self.auth:
            return payload
        try:
            if not isinstance(payload, bytes):
                raise MessageRejected(topic, "unauthenticated: not a tagged packet")
            return kind.from_msg(self.auth[receiver].verify(topic, payload, sender), topic)
        except MessageRejected:
            self.rejected_extra += 1
            return None

    def _deliver(self, topic: str, message: object) -> None:
        if topic.startswith("bess/node_") and topic.endswith("/setpoint"):
            bess = int(topic.split("_")[1].split("/")[0])
            sp = self._opened(topic, message, topics.PLANT_NODE, topics.zone_node(bess), Setpoint)
            if self.plant_round is not None and sp is not None:
                self._send(self.plant_round.on_setpoint(bess, sp, self.now))
        elif topic.startswith("grid/zone_"):
            bess = int(topic.split("_")[1].split("/")[0])
            zone = self.zones.get(bess)
            m = self._opened(topic, message, topics.zone_node(bess), topics.PLANT_NODE, ZoneMeasurement)
            if zone is not None and m is not None:
                self._send(zone.on_measurement(m, self.now))
        elif topic.endswith("/multipliers"):
            sender = int(topic.split("_")[1].split("/")[0])
            for nb in self.neighbours_of.get(sender, []):
                zone = self.zones.get(nb)
                mm = self._opened(topic, message, topics.zone_node(nb), topics.zone_node(sender), Multipliers)
                if zone is not None and mm is not None:
                    self._send(zone.on_multipliers(sender, mm, self.now))

    def _tick(self) -> None:
        if self.plant_round is not None:
            self._send(self.plant_round.on_tick(self.now))
        for zone in self.zones.values():
            if zone is not None:
                self._send(zone.on_tick(self.now))

    # --- a period -----------------------------------------------------------------------------------
    def run_period(self, t: int) -> PeriodClosed | None:
        """Run stretch period ``t`` under the schedule; None if it did not close within ``PERIOD_CAP_S``."""
        s = self.schedule
        self._lifecycle(t)
        self._closed: PeriodClosed | None = None
        self._send(self.plant_round.begin_period(self.now))
        injected = False
        start = self.now
        while self._closed is None:
            if s.inject is not None and not injected and self.plant_round.iteration >= 2:
                for topic, message in s.inject(t, self.plant_round.iteration):
                    heapq.heappush(self._queue, (self.now + LATENCY_S, next(self._seq), topic, message))
                injected = True
            if self._queue and self._queue[0][0] <= self.now + TICK_S:
                at, _, topic, message = heapq.heappop(self._queue)
                self.now = max(self.now, at)
                self._deliver(topic, message)
            else:
                self.now += TICK_S
            self._tick()
            if self.now - start > PERIOD_CAP_S:
                return None
        return self._closed

    def _lifecycle(self, t: int) -> None:
        s = self.schedule
        if s.kill is not None:
            bess, killed, restarted = s.kill
            if t == killed:
                self.rejected_extra += self.zones[bess].rejected
                self.zones[bess] = None  # SIGKILL: gone, mid-period, without a hold
            if t == restarted:
                fresh = next(z for z in zone_rounds(self.cfg, self.feeder, DISTRIBUTED) if z.bess_node == bess)
                fresh.neighbour_timeout_s, fresh.plant_timeout_s = NEIGHBOUR_TIMEOUT_S, PLANT_TIMEOUT_S
                fresh.authenticated, fresh.catch_up_s = s.authenticated, CATCH_UP_S
                self.zones[bess] = fresh  # a fresh process: cold multipliers, no period yet
        if s.deactivate is not None:
            bess, off, on = s.deactivate
            if t == off:
                self._send(self.zones[bess].deactivate(stamp_s=0.0))
            if t == on:
                self._send(self.zones[bess].activate())
        if s.plant_down is not None and t == s.plant_down[0]:
            self.now += s.plant_down[1]  # the plant is away: its last messages are lost, nothing arrives
            self._queue.clear()
            self._tick()  # the zones' watchdogs fire
            self.rejected_extra += self.plant_round.rejected
            self.outcome.resent_rounds += self.plant_round.resent_rounds
            self.outcome.ignored += self.plant_round.duplicates + self.plant_round.late
            self.offset += self.plant_round.period + 1
            self.plant_round = self._new_plant_round()  # restarted: numbers periods from 0 again


def run(cfg: SystemConfig, name: str, schedule: Schedule, periods: int, seed: int,
        with_zones: bool = True) -> Outcome:
    """Run one scenario over ``periods`` periods of the stretch."""
    sim = SimulatedFeeder(cfg, schedule, seed, with_zones)
    sim.outcome.name = name
    for t in range(periods):
        closed = sim.run_period(t)
        if closed is None:
            sim.outcome.stalled = True
            break
        sim.outcome.periods += 1
        v = closed.measurement.voltage_pu
        sim.outcome.v_max_pu.append(float(v.max()))
        sim.outcome.v_min_pu.append(float(v.min()))
        sim.outcome.modes.append(closed.bess_mode)
        applied = closed.measurement.applied
        for z in range(len(cfg.bess.nodes)):
            if not sim.plant.within_ratings(float(applied.p_pu[z]), float(applied.q_pu[z]), z):
                sim.outcome.setpoints_beyond_ratings += 1
    sim.outcome.rejected = sim.rejected_extra + (sim.plant_round.rejected if sim.plant_round else 0) + sum(
        z.rejected for z in sim.zones.values() if z is not None)
    if sim.plant_round is not None:
        sim.outcome.resent_rounds += sim.plant_round.resent_rounds
        sim.outcome.ignored += sim.plant_round.duplicates + sim.plant_round.late
    return sim.outcome


def _minutes(cfg: SystemConfig, outcome: Outcome) -> tuple[float, float]:
    per = cfg.control.period_s / 60.0
    return (float(over_voltage(np.array(outcome.v_max_pu), cfg.v_upper_pu).sum() * per),
            float(under_voltage(np.array(outcome.v_min_pu), cfg.v_lower_pu).sum() * per))


def scenarios(cfg: SystemConfig, periods: int) -> dict[str, Schedule]:
    """The campaign's scenarios (``periods`` long); BESS 21 is adjacent to 25 on the IEEE 37 zones."""
    third = max(periods // 3, 1)
    return {
        "controller_kill_restart": Schedule(kill=(21, third, third + 2)),
        "plant_kill_restart": Schedule(plant_down=(third, 15.0)),
        "neighbour_silent": Schedule(silent_multipliers=27),
        "drop_10pct": Schedule(drop=0.10),
        "delay_50ms": Schedule(delay_s=0.05),
        "duplicate_reorder": Schedule(duplicate=0.2, reorder_s=0.003),
        "future_packet": Schedule(inject=forged_packets("future")),
        "absurd_values": Schedule(inject=forged_packets("absurd")),
        "forged_hold": Schedule(inject=forged_packets("hold")),
        "lifecycle_cycle": Schedule(deactivate=(21, third, third + 2)),
        "unsigned_packet": Schedule(inject=stranger_packets(cfg, "unsigned"), authenticated=True),
        "replayed_packet": Schedule(inject=stranger_packets(cfg, "replayed"), authenticated=True),
    }


def rejoin_periods(cfg: SystemConfig, schedule: Schedule, outcome: Outcome) -> int | None:
    """Periods from a controller's restart (or re-activation) to its first optimised period; None if n/a."""
    event = schedule.kill or schedule.deactivate
    if event is None:
        return None
    bess, _, back = event
    z = cfg.bess.nodes.index(bess)
    for t in range(back, len(outcome.modes)):
        if outcome.modes[t][z] == OPTIMISED:
            return t - back
    return len(outcome.modes) - back


Minutes = tuple[float, float]  # (over, under) voltage minutes


def reference_minutes(cfg: SystemConfig, periods: int, seed: int = 1) -> tuple[Minutes, Minutes]:
    """(over, under) voltage minutes of the stretch's first ``periods`` periods without faults, and with every
    BESS in local fallback (no controller at all)."""
    return (_minutes(cfg, run(cfg, "baseline", Schedule(), periods, seed)),
            _minutes(cfg, run(cfg, "fallback", Schedule(), periods, seed, with_zones=False)))


def with_references(cfg: SystemConfig, rows: list[dict[str, object]], seed: int = 1) -> list[dict[str, object]]:
    """Rows of another transport completed with the in-process references of their own periods."""
    cache: dict[int, tuple[Minutes, Minutes]] = {}
    for row in rows:
        n = int(row["periods"])
        if n not in cache:
            cache[n] = reference_minutes(cfg, max(n, 1), seed)
        baseline, fallback = cache[n]
        row["baseline_overvoltage_minutes"], row["fallback_overvoltage_minutes"] = baseline[0], fallback[0]
    return rows


def campaign(cfg: SystemConfig, names: list[str], periods: int, seed: int) -> list[dict[str, object]]:
    """Run the named scenarios with their baseline and all-fallback references; JSON-ready rows."""
    table = scenarios(cfg, periods)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise BessError(f"unknown scenario(s) {unknown}; expected some of {sorted(table)}")
    baseline, fallback = reference_minutes(cfg, periods, seed)
    rows = []
    for name in names:
        out = run(cfg, name, table[name], periods, seed)
        over, under = _minutes(cfg, out)
        rows.append({"name": name, "transport": "inprocess", "periods": out.periods, "stalled": out.stalled,
                     "setpoints_beyond_ratings": out.setpoints_beyond_ratings, "overvoltage_minutes": over,
                     "undervoltage_minutes": under, "baseline_overvoltage_minutes": baseline[0],
                     "fallback_overvoltage_minutes": fallback[0],
                     "rejoin_periods": rejoin_periods(cfg, table[name], out),
                     "rejected": out.rejected, "deadlines_missed": out.deadlines_missed,
                     "resent_rounds": out.resent_rounds, "duplicate_or_late_setpoints": out.ignored,
                     "fallback_bess_periods": int(sum(m != OPTIMISED for modes in out.modes for m in modes))})
    return rows


RosCampaign = Callable[[list[str], int, int, str], list[dict[str, object]]]


def main(argv: list[str] | None = None, ros_campaign: RosCampaign | None = None,
         ros_scenarios: Callable[[], list[str]] | None = None) -> int:
    """Entry point of ``python -m bess_dist_ctrl.faults``; the entry module hands in the ROS campaign
    (``ros_campaign(names, periods, seed, config)``) and its scenario names, which this layer cannot import."""
    ap = argparse.ArgumentParser(prog="python -m bess_dist_ctrl.faults", description=__doc__.splitlines()[0])
    ap.add_argument("--transport", choices=("inprocess", "ros"), default="inprocess",
                    help="inprocess: the round machines over a simulated network; ros: real processes, a fault "
                         "relay, SIGKILL, network namespaces (bess_dist_ctrl.ros.campaign)")
    ap.add_argument("--scenario", nargs="+", default=None, metavar="NAME", help="scenarios to run (default: all)")
    ap.add_argument("--periods", type=int, default=None,
                    help=f"periods of the stretch from 11:30 (default {DEFAULT_PERIODS['inprocess']} in-process, "
                         f"{DEFAULT_PERIODS['ros']} over ROS)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the fault schedule (default 1)")
    ap.add_argument("--config", default=None, help="system configuration (default config/system.yaml)")
    ap.add_argument("--json", action="store_true", help="print one JSON object {\"scenarios\": [...]}")
    args = ap.parse_args(argv)
    periods = args.periods if args.periods is not None else DEFAULT_PERIODS[args.transport]
    if periods < 1:
        print(f"faults: --periods must be at least 1, got {periods}", file=sys.stderr)
        return 2
    try:
        cfg = load_system(args.config) if args.config else load_system()
        if args.transport == "ros":
            if ros_campaign is None or ros_scenarios is None:
                raise BessError("--transport ros needs the ROS campaign (run python -m bess_dist_ctrl.faults)")
            rows = with_references(cfg, ros_campaign(args.scenario or ros_scenarios(), periods, args.seed,
                                                     str(cfg.source)), args.seed)
        else:
            names = args.scenario or list(scenarios(cfg, periods))
            rows = campaign(cfg, names, periods, args.seed)
    except BessError as err:
        print(f"faults: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"scenarios": rows}))
    else:
        for r in rows:
            print(" ".join(f"{k}={v}" for k, v in r.items()))
    return 0
