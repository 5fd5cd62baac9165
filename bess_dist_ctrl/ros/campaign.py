"""The fault campaign over DDS: every node its own process, faults done to them for real.

    python -m bess_dist_ctrl.faults --transport ros [--scenario NAME ...] [--periods N] --json

Each scenario is one bringup of the distributed 24-hour case from 11:30 (the PV peak), on a domain of
its own, run in a child process (``python -m bess_dist_ctrl.ros.campaign NAME``) so that it can live
in a network namespace. The faults:

- a fault relay node (:mod:`bess_dist_ctrl.ros.relay`) inserted by remapping every sender's round
  topics: drop, delay, duplicate and reorder, corrupt, and one zone's multipliers silenced;
- SIGKILL of a controller, of the plant or of the recorder, and a fresh process started in its place
  (configure and activate through its lifecycle services, as its supervisor would);
- a controller deactivated and activated again;
- packets published by a stranger node: future-keyed, absurd, a forged hold (without authentication,
  so that the plausibility checks are what stops them), unsigned and replayed from another run (with);
- a busy process on every core for the whole run;
- a network partition: the plant, recorder and bringup in one Linux network namespace, the
  controllers in another, joined by a veth pair (addresses in 10.231.0.0/30, nothing leaves the
  machine, discovery over that link only); the link goes down for several seconds and comes back.

The measures come from what bringup received (its own reliable subscription to the period
summaries) and from the bag: ``messages_lost_in_bag`` counts the once-a-period messages (the period
summary and every BESS's BatteryState) the plant published that the bag lacks; for
``recorder_kill`` only those published before the kill count, and the bag is first recovered with
``python -m bess_dist_ctrl.recover``; ``bag_lost_s`` is the wall time before the kill it lacks.
The fallback and baseline references are the in-process figures of the same periods (a ROS run
equals the in-process run exactly: test_ros_system), added by the command that runs the campaign.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rosbags.highlevel import AnyReader
from std_msgs.msg import Float64MultiArray

from bess_dist_ctrl.analysis.bags import TYPESTORE, recover
from bess_dist_ctrl.control.injections import Injector, forged_packets, stranger_packets
from bess_dist_ctrl.ros.bringup import Bringup, Launch, StopSignal, install_stop_signals, parse_args
from bess_msgs_py import topics
from bess_msgs_py.errors import BessError, LaunchError
from bess_msgs_py.messages import PeriodSummary
from bess_msgs_py.protocol import OPTIMISED
from grid_sim_node.config import DEFAULT_SYSTEM_FILE, SystemConfig, load_system
from grid_sim_node.limits import over_voltage, under_voltage
from grid_sim_node.ros import timing
from grid_sim_node.ros.common import ROUND_QOS

START_PERIOD = 690  # 11:30 with 60 s periods, as the in-process campaign
RELAY_MODULE = "bess_dist_ctrl.ros.relay"
PLANT_TIMEOUT_S = 4.0  # the controllers' plant watchdog in this campaign (the plant restart waits it out), s
RESTART_SETTLE_S = 5.0  # a killed node's entities linger in the graph: discovery settles before its restart, s
RESEND_AFTER_S = 0.05  # the plant repeats a late round after this (a round over DDS takes ~5 ms), s
PARTITION_S = 6.0  # how long the link between the namespaces is down, s
PARTITION_PACE = 60.0  # partition_heal's real-time factor: a 60 s period lasts 1 s
NETNS_ADDRESSES = ("10.231.0.1/30", "10.231.0.2/30")  # plant side, controller side (inside our namespaces only)
CAMPAIGN_TIMEOUT_S = 600.0  # one scenario's bound, s


@dataclass
class RosScenario:
    """One scenario over DDS; periods are counted from the start of the stretch."""

    relay: dict[str, object] | None = None  # fault relay parameters (None: no relay)
    authentication: bool = True
    kill: tuple[str, float] | None = None  # (node, at fraction of the stretch): SIGKILL, then a fresh process
    deactivate: tuple[str, float, int] | None = None  # (node, at fraction, periods later activated again)
    inject: str | None = None  # a forged_packets or stranger_packets kind, once a period
    busy: bool = False  # a busy process on every core for the whole run
    partition: bool = False  # plant and controllers in two network namespaces; the link down mid-run
    real_time_factor: float = 0.0  # 0: lock-step; F: a period lasts period_s / F wall seconds
    tolerated: set[str] = field(default_factory=set)


def scenarios() -> dict[str, RosScenario]:
    """The campaign's scenarios over DDS (the in-process ones, and partition_heal, cpu_starvation)."""
    return {
        "controller_kill_restart": RosScenario(kill=("bess_ctrl_21", 1 / 3), tolerated={"bess_ctrl_21"}),
        "plant_kill_restart": RosScenario(kill=(topics.PLANT_NODE, 1 / 3), tolerated={topics.PLANT_NODE}),
        "neighbour_silent": RosScenario(relay={"silent_multipliers": "[27]"}),
        "drop_10pct": RosScenario(relay={"drop": 0.10}),
        "delay_50ms": RosScenario(relay={"delay_s": 0.05}),
        "duplicate_reorder": RosScenario(relay={"duplicate": 0.2, "reorder_s": 0.003}),
        "corrupt_5pct": RosScenario(relay={"corrupt": 0.05}),
        "future_packet": RosScenario(inject="future", authentication=False),
        "absurd_values": RosScenario(inject="absurd", authentication=False),
        "forged_hold": RosScenario(inject="hold", authentication=False),
        "lifecycle_cycle": RosScenario(deactivate=("bess_ctrl_21", 1 / 3, 2)),
        "unsigned_packet": RosScenario(inject="unsigned"),
        "replayed_packet": RosScenario(inject="replayed"),
        "recorder_kill": RosScenario(kill=(topics.RECORDER_NODE, 1 / 3), tolerated={topics.RECORDER_NODE}),
        # paced (a period lasts 1 s): in lock-step a feeder whose controllers are all cut off runs its periods
        # in fallback as fast as the plant computes, and the stretch would be over before the link is back
        "partition_heal": RosScenario(partition=True, real_time_factor=PARTITION_PACE),
        "cpu_starvation": RosScenario(busy=True),
    }


class ScenarioRun:
    """One scenario's bringup, the events done to it, and its measures."""

    def __init__(self, cfg: SystemConfig, name: str, sc: RosScenario, periods: int, seed: int, work: Path,
                 controller_netns: str = "", link: str = "") -> None:
        self.cfg, self.name, self.sc, self.periods, self.seed = cfg, name, sc, periods, seed
        self.bag = work / name
        self.at = max(int(periods * (sc.kill or sc.deactivate or ("", 1 / 3))[1]), 1)
        self.controller_netns, self.link = controller_netns, link
        self.events: dict[str, float] = {}
        self.rejoined_at: int | None = None  # summaries received when the restarted/re-activated node was back
        self.injector: Injector | None = None
        if sc.inject in ("future", "absurd", "hold"):
            self.injector = forged_packets(sc.inject)
        elif sc.inject:
            self.injector = stranger_packets(cfg, sc.inject)
        self._pubs: dict[str, object] = {}

    # --- the launch ---------------------------------------------------------------------------------
    def launch(self) -> Launch:
        sc = self.sc
        L = Launch(tolerated_exits=set(sc.tolerated), on_period=self.on_period, done=self.done)
        L.params["controllers"] = {"plant_timeout_s": PLANT_TIMEOUT_S}
        L.params[topics.PLANT_NODE] = {"resend_after_s": RESEND_AFTER_S}
        if sc.relay is not None:  # every sender's round topics go to the relay (the feeder runs in no namespace)
            L.first.append((RELAY_MODULE, topics.FAULT_RELAY_NODE,
                            {**sc.relay, "seed": self.seed, "report_file": str(self._relay_report())}))
            nodes = self.cfg.bess.nodes
            L.remaps[topics.PLANT_NODE] = [f"{t}:={topics.relayed('/' + t)}"
                                           for t in map(topics.zone_measurement, nodes)]
            for b in nodes:
                L.remaps[topics.zone_node(b)] = [f"{t}:={topics.relayed('/' + t)}"
                                                 for t in (topics.setpoint(b), topics.multipliers(b))]
        if sc.partition:
            L.prefix["controllers"] = ["ip", "netns", "exec", self.controller_netns]
            subnet = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}
            for who in ("controllers", topics.PLANT_NODE, topics.RECORDER_NODE):
                L.env[who] = subnet
        return L

    def args(self) -> argparse.Namespace:
        argv = ["--mode", "distributed", "--case", "day", "--bag", str(self.bag), "--config", str(self.cfg.source),
                "--first-period",
                str(START_PERIOD), "--periods", str(self.periods), "--timeout", str(CAMPAIGN_TIMEOUT_S)]
        if not self.sc.authentication:
            argv.append("--no-authentication")
        if self.sc.real_time_factor:
            argv += ["--real-time-factor", str(self.sc.real_time_factor)]
        return parse_args(argv)

    # --- events, from bringup's spin loop -----------------------------------------------------------
    def done(self, b: Bringup) -> bool:
        return len(b.summary_log) >= self.periods

    def on_period(self, b: Bringup, node: Node, summary: PeriodSummary) -> None:
        n = len(b.summary_log)  # periods of the stretch closed so far (across a plant restart)
        sc = self.sc
        if self.injector is not None:
            self._inject(node, summary.period + 1)
        if sc.kill and n == self.at:
            self._kill_and_restart(b, node, sc.kill[0], n)
        if sc.deactivate and n == self.at:
            b.change_state(node, sc.deactivate[0], 4)  # TRANSITION_DEACTIVATE
            self.events["deactivated"] = time.monotonic()
        if sc.deactivate and n == self.at + sc.deactivate[2]:
            b.change_state(node, sc.deactivate[0], 3)  # TRANSITION_ACTIVATE
            self.rejoined_at = len(b.summary_log)
        if sc.partition and n == self.at:
            self._partition(b, node)
        if self.rejoined_at is None and "restarted" in self.events:
            self.rejoined_at = len(b.summary_log)

    def _kill_and_restart(self, b: Bringup, node: Node, who: str, n: int) -> None:
        self.events["killed"] = time.time()
        b.kill(who)
        if who == topics.RECORDER_NODE:
            return  # the run goes on unrecorded; the bag is recovered afterwards
        if who == topics.PLANT_NODE:  # the controllers notice (their watchdog), then a fresh plant resumes the day
            b.spin_for(node, PLANT_TIMEOUT_S + 1.0)
            b.respawn(who, first_period=START_PERIOD + n, periods=self.periods - n)
        else:
            b.spin_for(node, RESTART_SETTLE_S)
            b.respawn(who)
        b.spin_for(node, RESTART_SETTLE_S)
        b.wait_fresh(node, who, timing.SERVICE_TIMEOUT_S)  # the new process, not the dead one's lingering service
        b.change_state(node, who, 1)  # TRANSITION_CONFIGURE
        b.change_state(node, who, 3)  # TRANSITION_ACTIVATE
        self.events["restarted"] = time.monotonic()

    def _partition(self, b: Bringup, node: Node) -> None:
        self.events["link_down"] = time.monotonic()
        print(f"campaign: link {self.link} down at {time.time():.3f}, after period {len(b.summary_log) - 1}",
              file=sys.stderr, flush=True)
        subprocess.run(["ip", "link", "set", self.link, "down"], check=True)
        b.spin_for(node, PARTITION_S)
        subprocess.run(["ip", "link", "set", self.link, "up"], check=True)
        self.events["link_up"] = time.monotonic()
        self.rejoined_at = len(b.summary_log)
        print(f"campaign: link {self.link} up at {time.time():.3f}, after period {len(b.summary_log) - 1}",
              file=sys.stderr, flush=True)

    def _inject(self, node: Node, period: int) -> None:
        for topic, message in self.injector(period, 2):
            if topic not in self._pubs:
                self._pubs[topic] = node.create_publisher(Float64MultiArray, topic, ROUND_QOS)
            self._pubs[topic].publish(message if isinstance(message, bytes) else message.to_cdr())

    # --- the run and its measures -------------------------------------------------------------------
    def run(self) -> dict[str, object]:
        busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 2)] \
            if self.sc.busy else []
        b = Bringup(self.args(), self.launch())
        error = ""
        try:
            b.run()
        except BessError as err:
            error = str(err)
        finally:
            for p in busy:
                p.kill()
                p.wait()
        return self.measures(b, error)

    def measures(self, b: Bringup, error: str) -> dict[str, object]:
        cfg = self.cfg
        summaries = [s for _, s in b.summary_log]
        per = cfg.control.period_s / 60.0
        v_max = np.array([s.v_max_pu for s in summaries])
        v_min = np.array([s.v_min_pu for s in summaries])
        modes = [tuple(int(m) for m in s.bess_mode) for s in summaries]
        beyond = sum(not self._within(s, z) for s in summaries for z in range(len(cfg.bess.nodes)))
        bag = self._read_bag()
        lost, lost_s = self._bag_loss(b, bag[0]) if bag is not None else (-1, None)
        print(f"campaign: {self.name}: modes per period {[''.join(map(str, m)) for m in modes]}, "
              f"back at {self.rejoined_at}", file=sys.stderr)
        row: dict[str, object] = {
            "name": self.name, "transport": "ros", "periods": len(summaries),
            "stalled": len(summaries) < self.periods, "setpoints_beyond_ratings": beyond,
            "overvoltage_minutes": float(over_voltage(v_max, cfg.v_upper_pu).sum() * per),
            "undervoltage_minutes": float(under_voltage(v_min, cfg.v_lower_pu).sum() * per),
            "rejoin_periods": self._rejoin(modes), "rejected": bag[1] if bag is not None else -1,
            "messages_lost_in_bag": lost, "fallback_bess_periods": int(sum(m != OPTIMISED for ms in modes for m in ms)),
            "authentication": self.sc.authentication}
        if lost_s is not None:
            row["bag_lost_s"] = round(lost_s, 3)
        if self._relay_report().exists():
            row["relay"] = json.loads(self._relay_report().read_text())
        if error:
            row["error"] = error
        return row

    def _within(self, s: PeriodSummary, z: int) -> bool:
        b = self.cfg.bess
        p, q = float(s.p_applied_pu[z]), float(s.q_applied_pu[z])
        return abs(p) <= b.p_max_pu[z] + 1e-9 and np.hypot(p, q) <= b.s_max_pu[z] + 1e-9

    def _rejoin(self, modes: list[tuple[int, ...]]) -> int | None:
        """Periods from the controller's return (restart, re-activation; for a partition the link's) to its
        first optimised period (for a partition: the first with every BESS optimised)."""
        who = (self.sc.kill or self.sc.deactivate or ("",))[0]
        if self.rejoined_at is None or not (who.startswith("bess_ctrl_") or self.sc.partition):
            return None
        units = ([self.cfg.bess.nodes.index(int(who.rsplit("_", 1)[1]))] if who else range(len(self.cfg.bess.nodes)))
        back = self.rejoined_at
        for t in range(back, len(modes)):
            if all(modes[t][z] == OPTIMISED for z in units):
                return t - back
        return len(modes) - back

    def _relay_report(self) -> Path:
        return self.bag.with_name(self.bag.name + "_relay.json")

    def _recovered(self) -> Path:
        return self.bag.with_name(self.bag.name + "_recovered")

    def _read_bag(self) -> tuple[dict[str, list[int]], int] | None:
        """One pass over the bag (recovered first if the recorder was killed): the wall stamps (ns) of each
        once-a-period topic's messages, and the messages the nodes rejected (the largest ``rejected_messages``
        of each node's diagnostics, summed); None if the bag cannot be read."""
        wanted = {"/" + topics.PERIOD_SUMMARY, *("/" + topics.battery_state(b) for b in self.cfg.bess.nodes)}
        stamps: dict[str, list[int]] = {t: [] for t in wanted}
        rejected: dict[str, int] = {}
        try:
            path = self.bag if (self.bag / "metadata.yaml").exists() else recover(self.bag, self._recovered()).path
            with AnyReader([path], default_typestore=TYPESTORE) as reader:
                for conn, t, raw in reader.messages():
                    if conn.topic in wanted:
                        stamps[conn.topic].append(t)
                    elif conn.topic == "/" + topics.DIAGNOSTICS:
                        for st in reader.deserialize(raw, conn.msgtype).status:
                            node = st.name.split(":")[0]  # statuses are named "<node>: <concern>"
                            for kv in st.values:
                                if kv.key == "rejected_messages":
                                    rejected[node] = max(rejected.get(node, 0), int(kv.value))
        except (BessError, OSError, ValueError) as err:  # rosbags' errors are ValueError/OSError kinds
            print(f"campaign: {self.name}: bag unreadable: {err}", file=sys.stderr)
            return None
        return stamps, int(sum(rejected.values()))

    def _bag_loss(self, b: Bringup, stamps: dict[str, list[int]]) -> tuple[int, float | None]:
        """Once-a-period messages the plant published that the bag lacks (before the kill, for recorder_kill)
        and, for recorder_kill, the wall time before the kill the bag lacks."""
        killed = self.events.get("killed") if self.sc.kill and self.sc.kill[0] == topics.RECORDER_NODE else None
        if killed is None:
            expected = len(b.summary_log)
            return int(sum(max(0, expected - len(v)) for v in stamps.values())), None
        # published before the kill: the summaries bringup had by then (its clock and the bag's are the wall's)
        offset = time.time() - time.monotonic()
        expected = sum(1 for at, _ in b.summary_log if at + offset < killed)
        # what the bag lacks before the kill reaches back to its last message, or to the first period if it has
        # none (the recorder died before its first flush)
        first = b.summary_log[0][0] + offset if b.summary_log else killed
        last = max((max(v) * 1e-9 for v in stamps.values() if v), default=first)
        return int(sum(max(0, expected - len(v)) for v in stamps.values())), max(0.0, killed - last)


# --- network namespaces --------------------------------------------------------------------------------
class Namespaces:
    """Two network namespaces joined by a veth pair (root only); removed on exit."""

    def __init__(self) -> None:
        tag = f"bdc{os.getpid() % 100000}"
        self.plant_ns, self.ctrl_ns = f"{tag}p", f"{tag}c"
        self.plant_if, self.ctrl_if = f"{tag}pv", f"{tag}cv"

    def __enter__(self) -> Namespaces:
        if os.geteuid() != 0 or shutil.which("ip") is None:
            raise LaunchError("partition_heal needs root and iproute2 (ip netns) to build its two namespaces")
        steps = [["ip", "netns", "add", self.plant_ns], ["ip", "netns", "add", self.ctrl_ns],
                 ["ip", "link", "add", self.plant_if, "type", "veth", "peer", "name", self.ctrl_if],
                 ["ip", "link", "set", self.plant_if, "netns", self.plant_ns],
                 ["ip", "link", "set", self.ctrl_if, "netns", self.ctrl_ns]]
        for ns, dev, addr in ((self.plant_ns, self.plant_if, NETNS_ADDRESSES[0]),
                              (self.ctrl_ns, self.ctrl_if, NETNS_ADDRESSES[1])):
            steps += [["ip", "-n", ns, "addr", "add", addr, "dev", dev], ["ip", "-n", ns, "link", "set", dev, "up"],
                      ["ip", "-n", ns, "link", "set", "lo", "up"]]
        try:
            for step in steps:
                subprocess.run(step, check=True, capture_output=True, text=True)
        except subprocess.CalledProcessError as err:
            self.__exit__()
            raise LaunchError(f"could not build the namespaces: {' '.join(err.cmd)}: {err.stderr.strip()}") from err
        return self

    def __exit__(self, *_: object) -> None:
        for ns in (self.plant_ns, self.ctrl_ns):
            subprocess.run(["ip", "netns", "delete", ns], capture_output=True)


def campaign(names: list[str], periods: int, seed: int, config: str | None = None) -> list[dict[str, object]]:
    """Run each named scenario in a child process on a domain of its own; their JSON rows."""
    table = scenarios()
    unknown = [n for n in names if n not in table]
    if unknown:
        raise BessError(f"unknown scenario(s) {unknown}; expected some of {sorted(table)}")
    rows = []
    domains = random.SystemRandom().sample(range(1, 102), len(names))  # no two runs of the campaign share one
    with tempfile.TemporaryDirectory(prefix="bess_campaign_") as work:
        for name, domain in zip(names, domains, strict=True):
            env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
            cmd = [sys.executable, "-m", "bess_dist_ctrl.ros.campaign", name, "--periods", str(periods),
                   "--seed", str(seed), "--work", work, "--config", config or str(DEFAULT_SYSTEM_FILE)]
            if table[name].partition:
                with Namespaces() as ns:
                    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
                    cmd = ["ip", "netns", "exec", ns.plant_ns, *cmd, "--controller-netns", ns.ctrl_ns,
                           "--link", ns.plant_if]
                    rows.append(_child(cmd, env, name))
            else:
                rows.append(_child(cmd, env, name))
    return rows


def _child(cmd: list[str], env: dict[str, str], name: str) -> dict[str, object]:
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=CAMPAIGN_TIMEOUT_S + 120)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if out.returncode != 0 or not lines:
        raise LaunchError(f"scenario {name} failed (exit {out.returncode}): {out.stderr[-3000:]}")
    return json.loads(lines[-1])


def main(argv: list[str] | None = None) -> int:
    """One scenario, in this process: ``python -m bess_dist_ctrl.ros.campaign NAME`` (the campaign's child)."""
    ap = argparse.ArgumentParser(prog="python -m bess_dist_ctrl.ros.campaign", description=__doc__.splitlines()[0])
    ap.add_argument("scenario", choices=sorted(scenarios()), help="the scenario to run")
    ap.add_argument("--periods", type=int, default=20, help="periods of the stretch from 11:30 (default 20)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the fault schedule (default 1)")
    ap.add_argument("--work", required=True, help="directory for the bag")
    ap.add_argument("--config", default=str(DEFAULT_SYSTEM_FILE), help="the system file (default config/system.yaml)")
    ap.add_argument("--controller-netns", default="", help="network namespace the controllers run in (partition)")
    ap.add_argument("--link", default="", help="the interface partition_heal takes down and up")
    args = ap.parse_args(argv)
    cfg = load_system(args.config)
    run = ScenarioRun(cfg, args.scenario, scenarios()[args.scenario], args.periods, args.seed, Path(args.work),
                      args.controller_netns, args.link)
    rclpy.init(args=["--ros-args"], signal_handler_options=SignalHandlerOptions.NO)
    install_stop_signals()  # SIGINT or SIGTERM: the run's processes taken down as bringup does
    try:
        row = run.run()
    except StopSignal as err:
        print(f"scenario {args.scenario}: interrupted by {err.args[0]}; processes stopped", file=sys.stderr)
        return err.exit_code
    finally:
        rclpy.try_shutdown()
    print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
