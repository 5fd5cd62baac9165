"""What every ROS adapter of this project shares: QoS, parameters, diagnostics, lifecycle, process entry.

This is the one module both packages' nodes import rclpy helpers from (the plant's in
:mod:`grid_sim_node.ros`, the controllers' in :mod:`bess_dist_ctrl.ros`); the ROS-free layers below
(:mod:`bess_msgs_py`, the model, the round machines) never import it.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections.abc import Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

try:  # rclpy >= 7.1 (Jazzy) ships the events executor; it wakes per event instead of rebuilding a wait set
    from rclpy.experimental import EventsExecutor as _FastExecutor
except ImportError:  # pragma: no cover - older system rclpy
    _FastExecutor = SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from bess_msgs_py import topics
from bess_msgs_py.auth import Authenticator
from bess_msgs_py.errors import ConfigError, MessageRejected, ProtocolError
from grid_sim_node.config import DEFAULT_SYSTEM_FILE, LIVE_PARAMETERS, SystemConfig, load_system, retuned
from grid_sim_node.ros import timing

# Synchronous rounds: nothing may be lost (reliable; the depth covers many rounds of backlog for the
# recorder). Volatile, not transient local: keeping a history for late joiners costs ~15 % of every
# message's CPU, and the plant starts period 0 only when every round topic has all its subscribers.
ROUND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
# Recorder subscriptions: reliable and deep (it is never part of a round).
RECORD_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)


class ManagedNode(LifecycleNode):
    """A managed node of this project, as in the ros2 lifecycle demos: configure creates its round machine
    and every publisher, subscription and timer (in ``self.entities``); cleanup destroys exactly those,
    so configure can run again; shutdown does the same from any state, after ``last_words()``."""

    def __init__(self, name: str, **node_options: object) -> None:
        """``node_options``: rclpy Node options such as ``parameter_overrides`` (a node of a container)."""
        super().__init__(name, **node_options)
        declare_common(self)
        self.entities = Entities(self)
        self.round: object | None = None
        self.finalized = False  # shut down through the lifecycle: nothing left to do, the process ends

    def on_cleanup(self, state: object) -> TransitionCallbackReturn:
        """Destroy what configure created, once its subscribers have what it published last (a hold sent at
        deactivate right before cleanup would otherwise die with its publisher; bounded by FLUSH_TIMEOUT_S)."""
        flush_publishers(self)
        self.entities.destroy()
        self.round = None
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: object) -> TransitionCallbackReturn:
        """Cleanup from any state, after the node's last report; the process then exits (run_node)."""
        if self.round is not None:
            self.last_words()
        self.finalized = True
        return self.on_cleanup(state)

    def last_words(self) -> None:
        """What the node reports before it goes (nothing by default)."""

    def receive(self, topic: str, raw: bytes, kind: type, *known: object) -> object | None:
        """An inbound packet checked on the wire (``self.wire``) and decoded as ``kind`` (its ``from_msg`` with
        the ``known`` node sets); None if there is no round machine, or if it was rejected: then
        :meth:`rejected` counts and logs it."""
        if self.round is None:
            return None
        try:
            return kind.from_msg(self.wire.check(topic, raw), topic, *known)  # type: ignore[attr-defined]
        except MessageRejected as err:
            self.rejected(err)
            return None

    def rejected(self, err: MessageRejected) -> None:
        """Count a rejected packet in the round machine and log it once per topic (``self.rejections``)."""
        self.round.rejected += 1  # type: ignore[attr-defined]
        self.rejections(err.topic, err.reason)  # type: ignore[attr-defined]

    def report_authentication(self, wire: Wire, exposure: str) -> None:
        """A WARN, once at configure, when this node runs without message authentication."""
        if not wire.authenticated:
            self.diagnostics.publish(WARN, "authentication",  # type: ignore[attr-defined]
                                     f"authentication off: any node on the domain can {exposure}",
                                     {"authentication": False}, force=True)


def offered_qos(topic: str) -> QoSProfile:
    """The QoS this project's publishers offer on a relative topic of a feeder."""
    return {topics.DIAGNOSTICS: DIAGNOSTICS_QOS, topics.CLOCK: CLOCK_QOS}.get(topic, ROUND_QOS)


def declare_number(node: Node, name: str, default: float | int, description: str) -> None:
    """Declare a numeric parameter that takes an integer or a float on the command line (``:=5`` or
    ``:=5.0``): its type and range are checked at configure with a clear error, never at start-up."""
    node.declare_parameter(name, default, ParameterDescriptor(description=description, dynamic_typing=True))


def param_arguments(argv: list[str], name: str) -> list[str]:
    """The values of every ``-p <name>:=<value>`` (or ``--param``) among a command line's ROS arguments, in order
    (what a process reads before rclpy has parsed them: its node name, its system file)."""
    return [argv[i + 1].split(":=", 1)[1] for i, arg in enumerate(argv[:-1])
            if arg in ("-p", "--param") and argv[i + 1].startswith(f"{name}:=")]


def declare_common(node: Node) -> None:
    """Declare the parameters every node of this project has."""
    node.declare_parameter("config_file", str(DEFAULT_SYSTEM_FILE))
    node.declare_parameter("authentication", True)  # keyed tags on every packet that moves a battery
    node.declare_parameter("keystore", "")  # directory of the per-node key files (bess_dist_ctrl.keys)
    node.declare_parameter("run_id", "")  # the run the tags are bound to ("" = the keystore's)
    declare_number(node, "diagnostics_period_s", timing.DIAGNOSTICS_PERIOD_S, "wall s between OK diagnostics")
    declare_number(node, "expected_recorders", 1, "recorders every round topic must reach")
    declare_number(node, "match_timeout_s", timing.MATCH_TIMEOUT_S, "s activation waits for the round's peers")


def seconds_parameter(node: Node, name: str, positive: bool = False) -> float:
    """A parameter holding seconds, checked: a finite number >= 0 (> 0 if ``positive``); ConfigError otherwise."""
    return checked_seconds(name, node.get_parameter(name).value, positive)


def checked_seconds(name: str, value: object, positive: bool = False) -> float:
    """``value`` of the seconds parameter ``name`` if it is a finite number >= 0 (> 0 if ``positive``)."""
    ok = not isinstance(value, bool) and isinstance(value, int | float) and 0 <= value < math.inf
    if not ok or (positive and value <= 0):
        bound = "> 0" if positive else ">= 0"
        raise ConfigError("parameter", name, f"expected a finite number of seconds {bound}, got {value!r}")
    return float(value)


def _given(values: dict[str, object]) -> dict[str, object]:
    """The live parameters set to a value (NaN, their default, means as in the system file)."""
    return {n: v for n, v in values.items() if not (isinstance(v, float) and math.isnan(v))}


class LiveParameters:
    """The parameters of a node an operator may change while it runs, through the standard parameter
    services (``ros2 param set``): the numbers of :data:`grid_sim_node.config.LIVE_PARAMETERS` (NaN, the
    default, means as in the system file) and the node's own ``seconds`` parameters (name -> must be > 0).

    A change is checked by the same rule as at configure; a bad one is refused with the reason and nothing
    changes. A good one goes to ``apply(cfg, seconds)``, which hands it to the node's round machine: it takes
    effect at the next period (the node reports it in diagnostics then, so it is in the bag)."""

    def __init__(self, node: Node, seconds: dict[str, bool],
                 apply: Callable[[SystemConfig, dict[str, float]], None]) -> None:
        for name, (path, _) in LIVE_PARAMETERS.items():
            declare_number(node, name, math.nan, f"live; NaN: as in the system file ({path})")
        self.node, self.seconds, self.apply = node, seconds, apply
        self.cfg: SystemConfig | None = None  # set by resolve() at configure; None: changes wait for configure
        node.add_on_set_parameters_callback(self._on_set)

    def resolve(self, cfg: SystemConfig) -> SystemConfig:
        """At configure: the system file's config with the parameters given on the command line; ConfigError."""
        self.cfg = retuned(cfg, _given({n: self.node.get_parameter(n).value for n in LIVE_PARAMETERS}))
        return self.cfg

    def current_seconds(self) -> dict[str, float]:
        return {n: checked_seconds(n, self.node.get_parameter(n).value, pos) for n, pos in self.seconds.items()}

    def _on_set(self, params: list) -> SetParametersResult:
        if self.cfg is None:  # not configured yet: configure checks everything
            return SetParametersResult(successful=True)
        live = {p.name: p.value for p in params if p.name in LIVE_PARAMETERS}
        secs = {p.name: p.value for p in params if p.name in self.seconds}
        if not live and not secs:
            return SetParametersResult(successful=True)
        try:
            cfg = retuned(self.cfg, _given(live))
            seconds = {**self.current_seconds(),
                       **{n: checked_seconds(n, v, self.seconds[n]) for n, v in secs.items()}}
            self.apply(cfg, seconds)
        except (ConfigError, ProtocolError) as err:
            self.node.get_logger().warning(f"parameter change refused: {err}")
            return SetParametersResult(successful=False, reason=str(err))
        self.cfg = cfg
        return SetParametersResult(successful=True)


def integer_parameter(node: Node, name: str, low: int = 0) -> int:
    """A parameter holding an integer >= ``low``; ConfigError otherwise."""
    value = node.get_parameter(name).value
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError("parameter", name, f"expected an integer >= {low}, got {value!r}")
    return value


def flag_parameter(node: Node, name: str) -> bool:
    """A parameter holding true or false; ConfigError otherwise."""
    value = node.get_parameter(name).value
    if not isinstance(value, bool):
        raise ConfigError("parameter", name, f"expected true or false, got {value!r}")
    return value


def choice_parameter(node: Node, name: str, choices: tuple[str, ...]) -> str:
    """A parameter holding one of ``choices``; ConfigError otherwise."""
    value = node.get_parameter(name).value
    if value not in choices:
        raise ConfigError("parameter", name, f"expected one of {choices}, got {value!r}")
    return value


def load_config(node: Node) -> SystemConfig:
    """Check the common parameters and load the system file named by ``config_file``; ConfigError if bad."""
    for name in ("diagnostics_period_s", "match_timeout_s"):
        seconds_parameter(node, name)
    integer_parameter(node, "expected_recorders")
    path = node.get_parameter("config_file").get_parameter_value().string_value
    return load_system(path)


class Wire:
    """A node's side of the wire: signs what it sends to its peers and verifies what it receives from
    them (:class:`bess_msgs_py.auth.Authenticator`), or, with ``authentication:=false``, neither."""

    def __init__(self, node: Node, receivers: dict[str, list[str] | tuple[str, ...]], senders: dict[str, str]) -> None:
        """``receivers``: relative topic -> the nodes its packets are for; ``senders``: relative topic ->
        the node whose packets it carries. Topics in neither travel untagged."""
        self.receivers = {topic: tuple(nodes) for topic, nodes in receivers.items()}
        self.senders = senders
        self.auth: Authenticator | None = None
        if not flag_parameter(node, "authentication"):
            return
        directory = node.get_parameter("keystore").value
        if not directory:
            raise ConfigError("parameter", "keystore", "expected the keystore directory (python -m "
                              "bess_dist_ctrl.keys create DIR), or authentication:=false to run without keys")
        self.auth = Authenticator.load(directory, node.get_name(), str(node.get_parameter("run_id").value))
        self.auth.require(sorted({r for rs in receivers.values() for r in rs} | set(senders.values())),
                          str(directory))

    @property
    def authenticated(self) -> bool:
        return self.auth is not None

    def encode(self, topic: str, message: object) -> bytes:
        """The bytes to publish: tagged for the topic's receivers, if any and if authenticating."""
        if self.auth is None or topic not in self.receivers:
            return message.to_cdr()  # type: ignore[attr-defined]
        return self.auth.sign(topic, *message.dims_and_data(), self.receivers[topic])  # type: ignore[attr-defined]

    def check(self, topic: str, raw: bytes) -> bytes | object:
        """MessageRejected unless the packet carries a valid tag from the topic's sender (when authenticating);
        what to hand the message's ``from_msg``: the bytes as decoded by the check, or the bytes themselves."""
        if self.auth is not None and topic in self.senders:
            return self.auth.verify(topic, raw, self.senders[topic])
        return raw


def to_ros_message(message: object) -> object:
    """An rclpy ``std_msgs/Float64MultiArray`` of a labelled :mod:`bess_msgs_py.messages` dataclass."""
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    dims, data = message.dims_and_data()  # type: ignore[attr-defined]
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride) for label, size, stride in dims]
    msg.layout.data_offset = 0
    msg.data = data.tolist()
    return msg


class Entities:
    """The publishers, subscriptions and timers a managed node creates at configure, so that cleanup
    and shutdown destroy exactly those (in reverse order) and a later configure starts from none."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self._made: list[tuple[Callable[[object], object], object]] = []

    def publisher(self, *args: object, **kwargs: object) -> Publisher:
        pub = self.node.create_publisher(*args, **kwargs)
        self._made.append((self.node.destroy_publisher, pub))
        return pub

    def subscription(self, *args: object, **kwargs: object) -> object:
        sub = self.node.create_subscription(*args, **kwargs)
        self._made.append((self.node.destroy_subscription, sub))
        return sub

    def timer(self, period_s: float, callback: Callable[[], None]) -> object:
        """A steady-clock timer (wall time, not sim time)."""
        timer = self.node.create_timer(period_s, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._made.append((self.node.destroy_timer, timer))
        return timer

    def destroy(self) -> None:
        """Destroy everything made, newest first."""
        while self._made:
            destroy, entity = self._made.pop()
            destroy(entity)

    def __len__(self) -> int:
        return len(self._made)


class RejectionLog:
    """Log the first rejected message on each topic (WARN) and count every one; the counts go into
    diagnostics, so a stream of bad messages is reported once, not once per message or period."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.counts: dict[str, int] = {}

    def __call__(self, topic: str, reason: str) -> None:
        n = self.counts.get(topic, 0)
        self.counts[topic] = n + 1
        if n == 0:
            self.node.get_logger().warn(f"rejected: {topic}: {reason} (further rejections on this topic are "
                                        f"counted in diagnostics)")


def diagnostic(node: Node, level: int, concern: str, message: str, values: dict[str, object],
               hardware_id: str = "") -> DiagnosticArray:
    """One DiagnosticArray holding one status named ``"<node>: <concern>"`` (as diagnostic_updater names its
    tasks, so the diagnostic aggregator groups them by node and concern); ``hardware_id`` the equipment it
    is about (the BESS of a zone controller), the node's name by default."""
    arr = DiagnosticArray()
    arr.header.stamp = node.get_clock().now().to_msg()
    status = DiagnosticStatus(level=bytes([level]), name=f"{node.get_name()}: {concern}", message=message,
                              hardware_id=hardware_id or node.get_name())
    status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
    arr.status = [status]
    return arr


OK = 0
WARN = 1
ERROR = 2


class DiagnosticsPublisher:
    """``diagnostics`` of one node, one status per concern (``"<node>: rounds"``, ``"<node>: plant watchdog"``,
    ...): an OK report of a concern at most every ``diagnostics_period_s`` of wall time (diagnostic_updater's
    1 Hz convention; a sim-time minute lasts a few milliseconds here), anything not OK at once. Levels mean
    what ROS means: OK, WARN (degraded, the node carries on: a fallback, a missing neighbour, a rejected
    packet), ERROR (it cannot do its job: the plant is lost). Each report counts the OK reports of its concern
    folded into it (``ok_reports_skipped``)."""

    def __init__(self, node: Node, entities: Entities, hardware_id: str = "") -> None:
        self.node, self.hardware_id = node, hardware_id
        self.period_s = float(node.get_parameter("diagnostics_period_s").value)  # checked by load_config
        self.pub = entities.publisher(DiagnosticArray, topics.DIAGNOSTICS, DIAGNOSTICS_QOS)
        self._last: dict[str, float] = {}
        self._skipped: dict[str, int] = {}

    def publish(self, level: int, concern: str, message: str, values: dict[str, object],
                force: bool = False) -> bool:
        """Publish now unless this is an OK report of ``concern`` within the period of its last one; True if
        sent."""
        now = time.monotonic()
        if level == OK and not force and now - self._last.get(concern, -math.inf) < self.period_s:
            self._skipped[concern] = self._skipped.get(concern, 0) + 1
            return False
        self.pub.publish(diagnostic(self.node, level, concern, message,
                                    {**values, "ok_reports_skipped": self._skipped.get(concern, 0)},
                                    self.hardware_id))
        self._last[concern] = now
        self._skipped[concern] = 0
        return True


def unmatched(needs: dict[Publisher, int], timeout_s: float) -> list[tuple[str, int, int]]:
    """Wait until every publisher has at least its number of *matched* subscribers (DDS level, not
    just present in the graph), at most ``timeout_s``; return (topic, matched, needed) of those short."""
    end = time.monotonic() + timeout_s
    while True:
        short = [(pub.topic_name, got, n) for pub, n in needs.items() if (got := pub.get_subscription_count()) < n]
        if not short or time.monotonic() > end:
            return short
        time.sleep(timing.MATCH_POLL_S)


def activate_when_matched(node: LifecycleNode, peers: dict[Publisher, int]) -> TransitionCallbackReturn:
    """``on_activate`` of a node that takes part in rounds: succeed once every
    publisher is matched by its ``peers`` (the plant, the neighbours) plus ``expected_recorders``
    recorders (or the fault relay alone, on a relayed topic), within ``match_timeout_s``; otherwise fail,
    naming the topic.

    The round topics are volatile, so a round message sent before a subscriber matched is lost to it.
    The peers and the recorder have created their subscriptions at configure, so only discovery can
    still be under way.
    """
    rec = int(node.get_parameter("expected_recorders").value)
    timeout_s = float(node.get_parameter("match_timeout_s").value)
    # a publisher remapped to a fault relay's input has the relay as its one subscriber
    short = unmatched({pub: 1 if topics.is_relayed(pub.topic_name) else n + rec for pub, n in peers.items()},
                      timeout_s)
    if short:
        topic, got, n = short[0]
        node.get_logger().error(f"not activating: {topic}: {got} matched subscribers after {timeout_s:g} s, "
                                f"expected {n} (plant or neighbours, plus expected_recorders)")
        return TransitionCallbackReturn.FAILURE
    return TransitionCallbackReturn.SUCCESS


def flush_publishers(node: Node, timeout_s: float = timing.FLUSH_TIMEOUT_S) -> bool:
    """Wait (at most ``timeout_s`` in all) until every reliable publisher's messages are acknowledged by
    all its subscribers, so a lagging recorder still gets the last rounds before this process exits."""
    end = time.monotonic() + timeout_s
    acked = True
    for pub in list(node.publishers):
        left = max(0.0, end - time.monotonic())
        acked &= pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))
    return acked


def run_node(factory: Callable[[], Node]) -> int:
    """Spin a node until SIGINT/SIGTERM (or, for a managed node, its lifecycle shutdown); destroy it
    cleanly; return a process exit code (:func:`run_nodes` of one node)."""
    return run_nodes([factory])


def run_nodes(factories: list[Callable[[], Node]]) -> int:
    """Spin the nodes the factories make on one executor until SIGINT/SIGTERM (or, for managed nodes, until
    every one of them has been shut down through its lifecycle); destroy them cleanly, last made first;
    return a process exit code.

    The executor spins inside rclpy (``spin_until_future_complete``), not in a Python loop of
    ``spin_once`` calls: with the events executor that halves the CPU of every message received
    (ping-pong: about 145 -> 70 us per round trip). The signal only sets a flag (no
    KeyboardInterrupt raised inside a callback); a steady-clock timer polls it every
    ``timing.STOP_POLL_S`` and completes the future the executor waits on; then ``close()`` may
    still publish before the context shuts down.
    """
    rclpy.init(args=sys.argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    nodes: list[Node] = []
    try:
        executor = _FastExecutor()
        for factory in factories:
            nodes.append(factory())
            executor.add_node(nodes[-1])
        stopped = Future()

        def _poll_stop() -> None:
            done = stop.is_set() or all(getattr(n, "finalized", False) for n in nodes) or not rclpy.ok()
            if done and not stopped.done():
                stopped.set_result(True)

        nodes[0].create_timer(timing.STOP_POLL_S, _poll_stop, clock=Clock(clock_type=ClockType.STEADY_TIME))
        while rclpy.ok() and not stopped.done():
            executor.spin_until_future_complete(stopped, timeout_sec=1.0)
    except ExternalShutdownException:
        pass
    except ConfigError as err:
        print(f"configuration error: {err}", file=sys.stderr)
        return 2
    finally:
        for node in reversed(nodes):
            closer = getattr(node, "close", None)
            if closer is not None:
                closer()
            flush_publishers(node)
            node.destroy_node()
        if rclpy.ok():
            rclpy.try_shutdown()
    return 0
