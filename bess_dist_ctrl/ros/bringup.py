"""Start a whole feeder as separate OS processes, run one case to its end, record it, stop cleanly.

    python -m bess_dist_ctrl.bringup --mode distributed|centralized|none --case static|day \
        --bag bags/NAME [--namespace /feeder_a] [--plant lindistflow|distflow] [--periods N]

Processes: recorder, plant (``grid_sim``), and for ``distributed`` one ``bess_ctrl_<N>`` per BESS, for
``centralized`` one ``central_ctrl``. With ``--reference`` (the default with ``--real-time-factor``) a
distributed run also has a ``central_ctrl`` in its reference role: it commands nothing and gives every
period summary its gap to the centralised optimum. Bringup itself is a small ROS node: it waits until the
recorder's subscriptions are in the graph, drives configure/activate through each managed node's
``change_state`` service (controllers first, the plant last: activating the plant starts the
case), waits for the last ``grid/period_summary``, then takes the managed nodes down through their
lifecycle (deactivate, cleanup, shutdown, in reverse order of activation, as a lifecycle manager
does; a shut-down node's process exits by itself), SIGINTs what is left (the recorder last, so the
bag closes after the final messages; signals are the last resort for a managed node) and prints a
one-line JSON summary on stdout.
Ctrl-C (SIGINT) or a supervisor's SIGTERM does the same clean stop (exit 130 or 143), even when the
shell started bringup with SIGINT ignored (a script's ``&``); a second signal during the stop is
reported and ignored (the stop is bounded: STOP_TIMEOUT_S per process group, then SIGKILL).
The ROS environment (ROS_DOMAIN_ID, discovery range) is inherited;
the clock is remapped into the namespace (``/clock:=<ns>/clock``) so two feeders do not cross-talk.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import rclpy
import yaml
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy._rclpy_pybind11 import NodeNameNonExistentError
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray

from bess_dist_ctrl.analysis.progress import PERIOD_PROGRESS, Progress
from bess_dist_ctrl.ros.keys import create as create_keys
from bess_msgs_py import topics
from bess_msgs_py.errors import BessError, LaunchError, LaunchTimeout
from bess_msgs_py.messages import PeriodSummary
from grid_sim_node.choices import AS_CONFIGURED, CASES, CENTRALIZED, DISTRIBUTED, PLANT_MODELS, PLANT_MODES, VARIANTS
from grid_sim_node.config import CONFIG_DIR, DEFAULT_SYSTEM_FILE, load_system
from grid_sim_node.ros import timing
from grid_sim_node.ros.common import ROUND_QOS

ROOT = Path(__file__).resolve().parents[2]  # holds the Python packages: the checkout or an install's site-packages
PARAMS_DIR = CONFIG_DIR / "ros"
FASTDDS_PROFILES = PARAMS_DIR / "fastdds_profile.xml"  # Fast DDS defaults of every node bringup starts
FASTDDS_PROFILES_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"  # the variable Fast DDS 2.x (Jazzy) reads
RECORDER_NICE = 10
ZONE_MODULE = "bess_dist_ctrl"  # the documented entry points (python -m ...)
CENTRAL_MODULE = "bess_dist_ctrl.centralized"
CONTAINER_MODULE = "bess_dist_ctrl.container"
CONTAINER_PROCESS = "bess_ctrl_container"  # the process of every zone controller with --container
RECORDER_MODULE = "bess_dist_ctrl.recorder"
PLANT_MODULE = "grid_sim_node"


def renice(pid: int, nice: int) -> None:
    """Set the nice value of every thread of process ``pid`` (Linux ``/proc``); best effort."""
    try:
        threads = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return
    for tid in threads:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        except OSError:
            continue


def cpu_seconds(pid: int) -> float | None:
    """User plus system CPU seconds process ``pid`` has used so far (Linux ``/proc``); None elsewhere."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (fields 14, 15)


def node_command(module: str, name: str, namespace: str, params: dict[str, object], params_file: str) -> list[str]:
    """The command line of one node process (of a container of nodes, ``name`` being the process's: its nodes
    keep their own names)."""
    cmd = [sys.executable, "-m", module, "--ros-args"]
    if module != CONTAINER_MODULE:
        cmd += ["-r", f"__node:={name}"]
    if params_file:
        cmd += ["--params-file", str(PARAMS_DIR / params_file)]
    if namespace:
        cmd += ["-r", f"__ns:={namespace}", "-r", f"/clock:={namespace}/clock"]
    for key, value in params.items():
        cmd += ["-p", f"{key}:={param_text(value)}"]
    return cmd


def param_text(value: object) -> str:
    """``value`` as the text of ``-p name:=value``. The node's parser reads that text as YAML and types a plain
    scalar by its look, so a string that reads as a number (a run id of decimal digits, or digits around an
    ``e``) would reach the node as an integer or a float, which its string parameter refuses; such a string goes
    single-quoted, which the parser keeps a string. Everything else as ``str`` writes it."""
    text = str(value)
    if isinstance(value, str):
        try:
            float(text)
        except ValueError:
            return text
        return "'" + text.replace("'", "''") + "'"
    return text


def params_file_value(path: Path, name: str, default: float) -> float:
    """The value of parameter ``name`` in a ``/**: ros__parameters:`` file, or ``default`` if it has none."""
    tree = yaml.safe_load(path.read_text()) or {}
    value = tree.get("/**", {}).get("ros__parameters", {}).get(name, default)
    return float(value)


@dataclass
class Launch:
    """What a program driving bringup from Python (the fault campaign) may add to a run; the command
    line leaves it empty. Node names are the process names (``grid_sim``, ``bess_ctrl_9``, ``recorder``,
    ``fault_relay``); ``controllers`` in ``params``/``prefix``/``env`` means every controller."""

    params: dict[str, dict[str, object]] = field(default_factory=dict)  # name -> extra -p parameters
    remaps: dict[str, list[str]] = field(default_factory=dict)  # name -> extra -r FROM:=TO rules
    prefix: dict[str, list[str]] = field(default_factory=dict)  # name -> command prefix (ros2 launch's prefix)
    env: dict[str, dict[str, str]] = field(default_factory=dict)  # name -> environment overrides
    first: list[tuple[str, str, dict[str, object]]] = field(default_factory=list)  # (module, name, params) started
    # before everything else and stopped after it (the fault relay)
    tolerated_exits: set[str] = field(default_factory=set)  # names whose exit does not end the run
    on_period: Callable[[Bringup, Node, PeriodSummary], None] | None = None  # called from the spin loop
    done: Callable[[Bringup], bool] | None = None  # the run's end (default: the case's periods summarised)

    def for_node(self, table: dict, name: str) -> object:
        """The entry of ``table`` for ``name`` (a controller falls back to the ``controllers`` entry)."""
        if name in table:
            return table[name]
        return table.get("controllers") if name.startswith("bess_ctrl_") else None


class Bringup:
    """Owns the child processes and the small ROS node that drives them."""

    def __init__(self, args: argparse.Namespace, launch: Launch | None = None) -> None:
        self.args = args
        self.launch = launch or Launch()
        self.ns = args.namespace.rstrip("/")
        if self.ns and not self.ns.startswith("/"):
            self.ns = "/" + self.ns
        self.cfg = load_system(args.config)
        self.procs: list[tuple[str, subprocess.Popen]] = []
        # a fresh keystore per run (deleted at the end), so make demo needs no set-up and a bag of this
        # run cannot be replayed into another
        self.keystore: str | None = None  # the per-run keystore bringup made (and removes)
        if not args.authentication:
            self.auth_params: dict[str, object] = {"authentication": "false"}
        elif args.keystore:  # the operator's keystore (python -m bess_dist_ctrl.keys create DIR)
            self.auth_params = {"keystore": str(Path(args.keystore).resolve())}
        else:
            self.keystore = tempfile.mkdtemp(prefix="bess_keys_")
            self.auth_params = {"keystore": self.keystore, "run_id": create_keys(self.keystore, self.cfg)}
        self.running = False  # every node is active and the case is under way
        self.cpu_s: dict[str, float | None] = {}  # CPU seconds per child process at the end of the case
        self.stopping = False  # the run is over: children exit as they are taken down
        self.reported_exits: set[str] = set()
        self.summaries: dict[int, PeriodSummary] = {}
        self.summary_log: list[tuple[float, PeriodSummary]] = []  # (steady s, summary) in arrival order
        self._reported_periods = 0  # summaries handed to launch.on_period
        self._in_hook = False
        self.spawned: dict[str, tuple[str, dict[str, object], str]] = {}  # name -> (module, params, params file)
        self.n_periods = args.periods or self.cfg.case_periods(args.case) - args.first_period
        self.progress = Progress(self.n_periods, PERIOD_PROGRESS)
        # activation may itself wait match_timeout_s (as the nodes' parameter files set it) for its peers
        self.transition_timeout_s = timing.transition_timeout_s(max(
            params_file_value(PARAMS_DIR / f, "match_timeout_s", timing.MATCH_TIMEOUT_S)
            for f in ("controller.yaml", "centralized.yaml")))

    def _spawn(self, module: str, name: str, params: dict[str, object], params_file: str) -> None:
        self.spawned[name] = (module, params, params_file)
        L = self.launch
        base: dict[str, object] = {"config_file": self.args.config}
        if name not in (topics.RECORDER_NODE, topics.FAULT_RELAY_NODE):
            base.update(self.auth_params)
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        env.setdefault(FASTDDS_PROFILES_ENV, str(FASTDDS_PROFILES))  # RTPS heartbeats: see the file
        env.update(L.for_node(L.env, name) or {})
        cmd = node_command(module, name, self.ns, {**base, **params, **(L.for_node(L.params, name) or {})},
                           params_file)
        for rule in L.for_node(L.remaps, name) or []:
            cmd += ["-r", rule]
        cmd = [*(L.for_node(L.prefix, name) or []), *cmd]
        proc = subprocess.Popen(cmd, env=env, stdout=sys.stderr, stderr=sys.stderr, start_new_session=True)
        self.procs = [(n, p) for n, p in self.procs if n != name] + [(name, proc)]
        self.reported_exits.discard(name)

    def respawn(self, name: str, **params: object) -> None:
        """Start node ``name`` again as a fresh process (its supervisor's restart), with ``params`` changed."""
        module, old, params_file = self.spawned[name]
        self._spawn(module, name, {**old, **params}, params_file)

    def kill(self, name: str) -> None:
        """SIGKILL the process of node ``name`` (a crash: no hold, no last words)."""
        proc = dict(self.procs)[name]
        proc.kill()
        proc.wait()

    def start(self) -> list[str]:
        """Spawn all processes; return the managed node names in activation order."""
        a = self.args
        for module, name, params in self.launch.first:
            self._spawn(module, name, params, "")
        self._spawn(RECORDER_MODULE, "recorder", {"bag": str(Path(a.bag).resolve())}, "recorder.yaml")
        managed: list[str] = []
        if a.mode == DISTRIBUTED and a.container:
            self._spawn(CONTAINER_MODULE, CONTAINER_PROCESS, {}, "controller.yaml")
            managed += [topics.zone_node(b) for b in self.cfg.bess.nodes]
        elif a.mode == DISTRIBUTED:
            for b in self.cfg.bess.nodes:
                self._spawn(ZONE_MODULE, f"bess_ctrl_{b}", {"bess_node": b}, "controller.yaml")
                managed.append(f"bess_ctrl_{b}")
        reference = with_reference(a)
        if a.mode == CENTRALIZED or reference:
            self._spawn(CENTRAL_MODULE, "central_ctrl", {"role": "reference"} if reference else {},
                        "centralized.yaml")
            managed.append("central_ctrl")
        self._spawn(PLANT_MODULE, "grid_sim", {"case": a.case, "mode": a.mode, "plant_model": a.plant,
                                                  "periods": a.periods, "first_period": a.first_period,
                                                  "real_time_factor": a.real_time_factor,
                                                  "publish_grid_state": str(reference).lower(),
                                                  "variant": a.variant},
                    "grid_sim.yaml")
        managed.append("grid_sim")
        return managed

    def _lower_priority_of_non_round_processes(self) -> None:
        """Once every node is active (discovery is done), the recorder and bringup itself step back:
        neither is part of a round, and on 2 cores the recorder would otherwise take CPU from the plant
        and the controllers in the middle of one; it catches up between rounds (1000 messages of
        history per topic). Not earlier: starved during start-up, their discovery lags and service
        calls time out. Linux: every thread of the recorder; elsewhere nothing changes."""
        for name, proc in self.procs:
            if name == "recorder":
                renice(proc.pid, RECORDER_NICE)
        renice(os.getpid(), RECORDER_NICE)

    def _check_children(self) -> None:
        """The plant or the recorder exiting ends the run; a controller exiting once the case runs does not:
        its BESS goes to local fallback at the next round deadline and the feeder carries on (a controller
        restarted by its supervisor rejoins by itself)."""
        for name, proc in self.procs:
            if proc.poll() is None or name in self.reported_exits or self.stopping:
                continue
            if name in self.launch.tolerated_exits:
                self.reported_exits.add(name)
                print(f"bringup: {name} exited with code {proc.returncode}; the run goes on", file=sys.stderr)
                continue
            if self.running and name not in ("grid_sim", "recorder"):
                self.reported_exits.add(name)
                print(f"bringup: {name} exited with code {proc.returncode} during the case; its BESS falls back "
                      f"to local volt-var and the run goes on", file=sys.stderr)
                continue
            raise LaunchError(f"process {name} exited early with code {proc.returncode}")

    def _spin_until(self, node: Node, done, timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > end:
                raise LaunchTimeout(f"timed out after {timeout_s:.0f} s waiting for {what}")
            self._check_children()
            rclpy.spin_once(node, timeout_sec=0.05)
            self._report_periods(node)

    def _report_periods(self, node: Node) -> None:
        """Hand each new period summary to ``launch.on_period`` (not re-entered: what it does spins too)."""
        if self.launch.on_period is None or self._in_hook:
            return
        self._in_hook = True
        try:
            while self._reported_periods < len(self.summary_log):
                self._reported_periods += 1
                self.launch.on_period(self, node, self.summary_log[self._reported_periods - 1][1])
        finally:
            self._in_hook = False

    def spin_for(self, node: Node, seconds: float) -> None:
        """Spin ``node`` (and watch the children) for ``seconds`` of wall time."""
        end = time.monotonic() + seconds
        self._spin_until(node, lambda: time.monotonic() >= end, seconds + 1.0, "nothing")

    def change_state(self, node: Node, target: str, transition: int, timeout_s: float | None = None) -> None:
        """Drive ``target`` through one lifecycle transition; LaunchError if it fails or times out."""
        client = node.create_client(ChangeState, f"{self.ns}/{target}/change_state")
        try:
            self._spin_until(node, lambda: client.service_is_ready(), timeout_s or timing.SERVICE_TIMEOUT_S,
                             f"{target}/change_state")
            future = client.call_async(ChangeState.Request(transition=Transition(id=transition)))
            self._spin_until(node, future.done, timeout_s or self.transition_timeout_s,
                             f"{target} transition {transition}")
            if not future.result().success:
                raise LaunchError(f"{target}: transition {transition} failed (see its log for the reason)")
        finally:
            node.destroy_client(client)

    def get_state(self, node: Node, target: str, timeout_s: float) -> int:
        """The primary lifecycle state id of ``target``; LaunchError if it does not answer in ``timeout_s``."""
        client = node.create_client(GetState, f"{self.ns}/{target}/get_state")
        try:
            self._spin_until(node, lambda: client.service_is_ready(), timeout_s, f"{target}/get_state")
            future = client.call_async(GetState.Request())
            self._spin_until(node, future.done, timeout_s, f"{target}'s lifecycle state")
            return int(future.result().current_state.id)
        finally:
            node.destroy_client(client)

    def wait_fresh(self, node: Node, target: str, timeout_s: float) -> None:
        """Until ``target``, started again, answers its get_state as unconfigured: a killed node's services linger
        in the graph until its DDS lease runs out, and a transition asked before the new server is matched reaches
        nobody. A question not answered in ``timing.GET_STATE_ANSWER_S`` is asked again (``get_state``);
        LaunchTimeout after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            try:
                state = self.get_state(node, target, min(timing.GET_STATE_ANSWER_S, left))
            except LaunchTimeout:
                continue  # no answer in time (the dead process's service, or the new one not matched yet): ask again
            if state == State.PRIMARY_STATE_UNCONFIGURED:
                return
        raise LaunchTimeout(f"timed out after {timeout_s:.0f} s waiting for {target}, started again, to answer its "
                            "get_state as unconfigured")

    def process_of(self, node_name: str) -> str:
        """The name of the process that runs node ``node_name`` (the container's, for its zone controllers)."""
        in_container = self.args.container and node_name.startswith("bess_ctrl_")
        return CONTAINER_PROCESS if in_container else node_name

    def lifecycle_down(self, node: Node, managed: list[str]) -> list[str]:
        """Deactivate, clean up and shut down every managed node, in reverse order of activation, as a
        lifecycle manager does (a shut-down node's process then exits by itself); the names of those
        that did not go down this way (the caller signals them)."""
        alive = {name for name, proc in self.procs if proc.poll() is None}
        down = {State.PRIMARY_STATE_ACTIVE: (Transition.TRANSITION_DEACTIVATE, Transition.TRANSITION_CLEANUP,
                                             Transition.TRANSITION_UNCONFIGURED_SHUTDOWN),
                State.PRIMARY_STATE_INACTIVE: (Transition.TRANSITION_CLEANUP,
                                               Transition.TRANSITION_UNCONFIGURED_SHUTDOWN),
                State.PRIMARY_STATE_UNCONFIGURED: (Transition.TRANSITION_UNCONFIGURED_SHUTDOWN,)}
        failed = []
        for name in reversed(managed):
            if self.process_of(name) not in alive:
                continue
            try:
                # from the state it is in (an operator may have deactivated it): a transition that is not
                # registered for that state makes rclpy's lifecycle service raise inside the node
                for transition in down.get(self.get_state(node, name, timing.STOP_TIMEOUT_S), ()):
                    self.change_state(node, name, transition, timeout_s=timing.STOP_TIMEOUT_S)
            except LaunchError as err:
                print(f"bringup: {name} did not go down through its lifecycle ({err}); signalling it",
                      file=sys.stderr)
                failed.append(name)
        return failed

    def _recorder_ready(self, node: Node) -> bool:
        try:
            subs = node.get_subscriber_names_and_types_by_node("recorder", self.ns or "/")
        except NodeNameNonExistentError:  # not yet discovered
            return False
        names = {n for n, _ in subs}
        return node.resolve_topic_name(topics.PERIOD_SUMMARY) in names and len(names) >= 4

    def run(self) -> dict[str, object]:
        node = rclpy.create_node("bringup", namespace=self.ns or None)
        node.create_subscription(Float64MultiArray, topics.PERIOD_SUMMARY, self._on_summary, ROUND_QOS,
                                 raw=True)
        t0 = time.monotonic()
        try:
            managed = self.start()
            self._spin_until(node, lambda: self._recorder_ready(node), timing.RECORDER_READY_TIMEOUT_S,
                             "the recorder's subscriptions")
            for name in managed:
                self.change_state(node, name, Transition.TRANSITION_CONFIGURE)
            for name in managed:
                self.change_state(node, name, Transition.TRANSITION_ACTIVATE)
            t_active = time.monotonic()
            self.progress.t0 = t_active
            self.running = True
            self._lower_priority_of_non_round_processes()
            self._spin_until(node, self._case_done, self.args.timeout, "the last period summary")
            t_done = time.monotonic()
            self.cpu_s = {name: cpu_seconds(proc.pid) for name, proc in self.procs if proc.poll() is None}
            end = time.monotonic() + timing.DRAIN_S  # the recorder matches late publishers, drains the last messages
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.05)
        finally:
            going = []  # managed nodes shut down through their lifecycle: their processes exit by themselves
            self.stopping = True
            if self.running:  # every node came up: take them down through their lifecycle first
                failed = self.lifecycle_down(node, managed)
                # a process exits by itself once every node it runs went down (a container: all seven)
                going = sorted({self.process_of(n) for n in managed} - {self.process_of(n) for n in failed})
            codes = self.stop(going)
            node.destroy_node()
            if self.keystore is not None:
                shutil.rmtree(self.keystore, ignore_errors=True)
        iterations = [self.summaries[t].iterations for t in sorted(self.summaries)]
        gap = gap_report(list(self.summaries.values())) if with_reference(self.args) else {}
        return {"mode": self.args.mode, "case": self.args.case, "namespace": self.ns, "bag": str(self.args.bag),
                "authentication": self.args.authentication,
                "periods": len(self.summaries), "iterations_total": int(sum(iterations)),
                "iterations_max": int(max(iterations, default=0)),
                "converged_periods": sum(s.converged for s in self.summaries.values()), **gap,
                "startup_s": round(t_active - t0, 3), "run_s": round(t_done - t_active, 3),
                # when each period's summary reached bringup (steady clock, the machine's CLOCK_MONOTONIC, so runs
                # started side by side can be compared period by period: bench/bench_auth.py)
                "activated_at_s": round(t_active, 4),
                "period_done_s": [[s.period, round(t - t_active, 4)] for t, s in self.summary_log],
                "cpu_s": {n: round(c, 2) for n, c in self.cpu_s.items() if c is not None}, "exit_codes": codes}

    def _case_done(self) -> bool:
        return self.launch.done(self) if self.launch.done else len(self.summaries) >= self.n_periods

    def _on_summary(self, msg: bytes) -> None:
        s = PeriodSummary.from_msg(msg, topics.PERIOD_SUMMARY)
        self.summaries[s.period] = s
        self.summary_log.append((time.monotonic(), s))
        if not getattr(self.args, "quiet", False):
            self.progress.update(len(self.summary_log))

    def stop(self, exiting: list[str] | tuple[str, ...] = ()) -> dict[str, int | None]:
        """Wait (at most STOP_TIMEOUT_S) for the processes in ``exiting`` to end by themselves (managed nodes
        shut down through their lifecycle); SIGINT what still runs (the recorder last, so the bag closes after
        the final messages); kill only what does not stop within STOP_TIMEOUT_S after that."""
        codes: dict[str, int | None] = {}
        ordered = [p for p in self.procs if p[0] != "recorder"] + [p for p in self.procs if p[0] == "recorder"]
        end = time.monotonic() + timing.STOP_TIMEOUT_S
        while time.monotonic() < end and any(p.poll() is None for n, p in ordered if n in exiting):
            time.sleep(timing.STOP_POLL_S)
        for group in (ordered[:-1], ordered[-1:]):
            for _, proc in group:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGINT)
            for name, proc in group:
                try:
                    codes[name] = proc.wait(timeout=timing.STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    codes[name] = proc.wait()
        return codes


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignal(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived: bringup stops its run cleanly (a KeyboardInterrupt, so every ``finally``
    on the way takes its processes down as Ctrl-C always did)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        """The shell's code for a process ended by this signal: 128 + its number."""
        return 128 + self.signum


def _on_stop_signal(signum: int, _frame: object) -> None:
    """The first stop signal interrupts the run; those that come while it stops are reported, not obeyed."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, _on_signal_while_stopping)
    raise StopSignal(signum)


def _on_signal_while_stopping(signum: int, _frame: object) -> None:
    print(f"bringup: {signal.Signals(signum).name} while stopping; the clean stop goes on (bounded by "
          f"{timing.STOP_TIMEOUT_S:.0f} s per process group, then SIGKILL)", file=sys.stderr)


def install_stop_signals() -> None:
    """SIGINT and SIGTERM both stop the run cleanly, whatever the parent left them at (a non-interactive
    shell starts ``&`` jobs with SIGINT ignored, and Python then installs no Ctrl-C handler)."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, _on_stop_signal)


def gap_report(summaries: list[PeriodSummary]) -> dict[str, object]:
    """The periods whose summary has the gap to the centralised optimum, and the gap's mean, largest (p.u.) and
    sum over the summed optimum objective."""
    scored = [s for s in summaries if s.objective_gap_pu is not None and s.optimum_objective_pu is not None]
    report: dict[str, object] = {"reference_periods": len(scored)}
    if scored:
        gaps = [s.objective_gap_pu for s in scored]
        report.update(objective_gap_pu_mean=sum(gaps) / len(gaps), objective_gap_pu_max=max(gaps),
                      objective_gap_relative=sum(gaps) / sum(s.optimum_objective_pu for s in scored))
    return report


def with_reference(args: argparse.Namespace) -> bool:
    """Whether the run has a reference central_ctrl: as asked, else in a real-time distributed run."""
    if args.mode != DISTRIBUTED:
        return False
    return args.real_time_factor > 0 if args.reference is None else bool(args.reference)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """bringup's command line, parsed."""
    return build_parser().parse_args(argv)


def build_parser() -> argparse.ArgumentParser:
    """bringup's argument parser (every option with its help text)."""
    ap = argparse.ArgumentParser(prog="python -m bess_dist_ctrl.bringup", description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=PLANT_MODES, required=True,
                    help="which controllers answer: distributed (one process per BESS), centralized, none")
    ap.add_argument("--case", choices=CASES, required=True, help="static (one period) or day (24 h)")
    ap.add_argument("--bag", required=True, help="output bag directory (must not exist, unless --overwrite)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing bag directory at --bag")
    ap.add_argument("--namespace", default="", help="ROS namespace of the whole feeder, e.g. /feeder_a")
    ap.add_argument("--plant", choices=PLANT_MODELS, default="lindistflow",
                    help="the plant's power flow (default lindistflow)")
    ap.add_argument("--variant", choices=VARIANTS, default=AS_CONFIGURED,
                    help="stressed: every PV at cases.stressed.pv_scale times its rating (the upper voltage limit "
                         "binds around noon); default: the system file as it is")
    ap.add_argument("--periods", type=int, default=0, help="run only N periods (0 = the rest of the case)")
    ap.add_argument("--first-period", type=int, default=0, help="start at this period of the case (default 0)")
    ap.add_argument("--real-time-factor", type=float, default=0.0, help="0: lock-step, as fast as the rounds go "
                    "(default); F > 0: a period lasts period_s / F wall seconds and closes on time")
    ap.add_argument("--container", action="store_true",
                    help="distributed mode: every zone controller as a node of one process on one executor (python "
                         "-m bess_dist_ctrl.container), as a component container holds them; default: one process "
                         "per BESS")
    ap.add_argument("--reference", action=argparse.BooleanOptionalAction, default=None,
                    help="distributed mode: also run central_ctrl in its reference role, so every period summary has "
                         "its gap to the centralised optimum (default: on with --real-time-factor, off in lock-step)")
    ap.add_argument("--config", default=str(DEFAULT_SYSTEM_FILE), help="the system file (default config/system.yaml)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds to wait for the case to finish")
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    ap.add_argument("--keystore", default="", help="use this keystore (python -m bess_dist_ctrl.keys create DIR) "
                    "instead of a fresh per-run one")
    ap.add_argument("--no-authentication", dest="authentication", action="store_false",
                    help="run without message authentication (reported as WARN by every node); default: a fresh "
                         "per-run keystore")
    return ap


def check_args(args: argparse.Namespace) -> str | None:
    """What is wrong with the command line, before any process starts or any bag is touched; None if fine."""
    if args.periods < 0:
        return f"--periods must be 0 (the rest of the case) or more, got {args.periods}"
    if args.first_period < 0:
        return f"--first-period must be 0 or more, got {args.first_period}"
    if not (0.0 <= args.real_time_factor < float("inf")):
        return f"--real-time-factor must be a finite number >= 0, got {args.real_time_factor}"
    if args.container and args.mode != DISTRIBUTED:
        return f"--container is for --mode {DISTRIBUTED} (its zone controllers are what it holds)"
    if args.reference and args.mode != DISTRIBUTED:
        return f"--reference is for --mode {DISTRIBUTED} (the {args.mode} mode has no gap to measure)"
    if not args.timeout > 0:
        return f"--timeout must be positive, got {args.timeout}"
    try:
        cfg = load_system(args.config)
    except BessError as err:
        return str(err)
    full = cfg.case_periods(args.case)
    left = full - args.first_period
    if left < 1:
        return f"--first-period {args.first_period} is beyond the {args.case} case's {full} periods"
    if args.periods > left:
        return f"--periods {args.periods}: the {args.case} case has {left} periods from period {args.first_period}"
    return None


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m bess_dist_ctrl.bringup``."""
    args = parse_args(argv)
    problem = check_args(args)
    if problem:
        print(f"bringup: {problem}", file=sys.stderr)
        return 2
    bag = Path(args.bag)
    if bag.exists() and not args.overwrite:
        print(f"bringup: bag {args.bag} exists already (pass --overwrite to replace it)", file=sys.stderr)
        return 2
    if bag.exists():
        if not (bag / "metadata.yaml").exists():
            print(f"bringup: {args.bag} is not a bag directory; not replacing it", file=sys.stderr)
            return 2
        shutil.rmtree(bag)
    Path(args.bag).parent.mkdir(parents=True, exist_ok=True)
    rclpy.init(args=["--ros-args"], signal_handler_options=SignalHandlerOptions.NO)
    install_stop_signals()
    bringup = Bringup(args)
    try:
        summary = bringup.run()
    except StopSignal as err:
        print(f"bringup: interrupted by {err.args[0]}; processes stopped, bag closed", file=sys.stderr)
        return err.exit_code
    except BessError as err:
        print(f"bringup: {err}", file=sys.stderr)
        return 1
    finally:
        rclpy.try_shutdown()
    print(json.dumps(summary), flush=True)
    ok = all(c == 0 for c in summary["exit_codes"].values())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
