"""The floor that DDS allows: the bare message pattern of one dual-ascent iteration, without the maths.

A plant and one process per BESS exchange exactly the messages of an iteration of the distributed mode
(the plant sends each zone its measurement; each zone then sends its multipliers to its neighbour zones
and, once it has theirs, its setpoint to the plant; the plant waits for every setpoint), as raw
``Float64MultiArray`` bytes of about 300 bytes keyed by the iteration, over the same QoS, Fast DDS
profile and executor as the nodes; no decoding, no maths, no authentication, no recorder. Used by
``bench_ros.py`` (``floor_iteration_ms``; ``--container``: the zones as nodes of one process, ``--recorder``:
one more process subscribed to every topic, as the run's recorder), or alone:

    PYTHONPATH=. .venv/bin/python bench/floor.py [--iterations 3000] [--container] [--recorder]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESEND_S = 2.0  # a warm-up iteration without progress for this long is sent again
sys.path.insert(0, str(ROOT))

from bess_msgs_py import cdr  # noqa: E402
from grid_sim_node.config import load_system  # noqa: E402
from grid_sim_node.feeder import Feeder  # noqa: E402
from grid_sim_node.zones import build_zone_models  # noqa: E402

PAYLOAD_VALUES = 33  # about 300 bytes with the header and one dimension


def packet(iteration: int) -> bytes:
    """A ~300-byte Float64MultiArray whose data[1] carries the iteration (as the real messages' key)."""
    data = np.zeros(PAYLOAD_VALUES)
    data[1] = iteration
    return cdr.encode((("floor", PAYLOAD_VALUES, PAYLOAD_VALUES),), data)


def key(raw: bytes) -> int:
    return int(cdr.decode(raw).data[1])


def zones_main(zones: list[tuple[int, list[int]]]) -> int:
    """Zone nodes of one process on one executor (one node per ``(bess, neighbours)``): on measurement k send
    multipliers k; with every neighbour's multipliers k send setpoint k."""
    import rclpy

    rclpy.init()
    return _spin([_zone_node(bess, neighbours) for bess, neighbours in zones])


def _spin(nodes: list[object]) -> int:
    """Spin ``nodes`` on one executor until the bench ends this process (SIGINT or SIGTERM)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.task import Future

    from grid_sim_node.ros.common import _FastExecutor

    executor = _FastExecutor()
    for node in nodes:
        executor.add_node(node)
    never = Future()
    try:
        while rclpy.ok():  # as run_node spins the nodes (inside rclpy, a bounded wait at a time)
            executor.spin_until_future_complete(never, timeout_sec=1.0)
    except (KeyboardInterrupt, ExternalShutdownException):  # SIGINT/SIGTERM from the bench: just end
        pass
    return 0


def recorder_main(topics: list[str]) -> int:
    """A recorder of the pattern: every topic subscribed as the run's recorder subscribes (raw bytes, its QoS, at
    its nice), each message kept in memory (no bag is written)."""
    import rclpy
    from std_msgs.msg import Float64MultiArray

    from bess_dist_ctrl.ros.bringup import RECORDER_NICE
    from grid_sim_node.ros.common import RECORD_QOS

    os.nice(RECORDER_NICE)  # before rclpy starts its threads, which inherit it
    rclpy.init()
    node = rclpy.create_node("floor_recorder")
    kept: list[bytes] = []
    for topic in topics:
        node.create_subscription(Float64MultiArray, topic, kept.append, RECORD_QOS, raw=True)
    return _spin([node])


def _zone_node(bess: int, neighbours: list[int]) -> object:
    """One zone's node: its publishers, subscriptions and the pattern's two rules."""
    import rclpy
    from std_msgs.msg import Float64MultiArray

    from grid_sim_node.ros.common import ROUND_QOS

    node = rclpy.create_node(f"floor_zone_{bess}")
    mult = node.create_publisher(Float64MultiArray, f"floor/node_{bess}/multipliers", ROUND_QOS)
    setpoint = node.create_publisher(Float64MultiArray, f"floor/node_{bess}/setpoint", ROUND_QOS)
    heard: dict[int, set[int]] = {}
    measured: set[int] = set()

    def try_setpoint(k: int) -> None:
        if k in measured and heard.get(k, set()) >= set(neighbours):
            setpoint.publish(packet(k))
            measured.discard(k)
            heard.pop(k, None)

    def on_measurement(raw: bytes) -> None:
        k = key(raw)
        measured.add(k)
        mult.publish(packet(k))
        try_setpoint(k)

    def on_multipliers(raw: bytes, m: int) -> None:
        k = key(raw)
        heard.setdefault(k, set()).add(m)
        try_setpoint(k)

    node.create_subscription(Float64MultiArray, f"floor/zone_{bess}/measurement", on_measurement, ROUND_QOS,
                             raw=True)
    for m in neighbours:
        node.create_subscription(Float64MultiArray, f"floor/node_{m}/multipliers",
                                 lambda raw, m=m: on_multipliers(raw, m), ROUND_QOS, raw=True)
    return node


def floor_iteration_ms(iterations: int = 3000, env: dict[str, str] | None = None, timeout_s: float = 60.0,
                       container: bool = False, recorder: bool = False) -> float:
    """Mean wall ms per iteration of the bare pattern, after 200 warm-up iterations (this process the plant; the
    zones each in its own process, or with ``container`` all in one process on one executor, as
    ``bringup --container`` runs the controllers; with ``recorder`` one more process subscribed to every topic of
    the pattern, as the run's recorder is)."""
    import rclpy
    from rclpy.task import Future
    from std_msgs.msg import Float64MultiArray

    from bess_dist_ctrl.ros.bringup import FASTDDS_PROFILES, FASTDDS_PROFILES_ENV
    from grid_sim_node.ros.common import ROUND_QOS, _FastExecutor

    cfg = load_system()
    models = build_zone_models(cfg, Feeder(cfg.buses))
    env = dict(env or os.environ)
    env.setdefault(FASTDDS_PROFILES_ENV, str(FASTDDS_PROFILES))
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", FASTDDS_PROFILES_ENV)
                       if k in env})
    neighbours = {m.bess_node: [cfg.bess.nodes[z] for z in m.neighbour_zones] for m in models}
    layouts = [list(neighbours.items())] if container else [[zone] for zone in neighbours.items()]
    procs = [subprocess.Popen([sys.executable, __file__, "zones", json.dumps(zones)], env=env) for zones in layouts]
    recorded = 1 if recorder else 0  # readers of every topic besides the pattern's own
    if recorder:
        topics = [f"floor/{kind}" for b in neighbours
                  for kind in (f"zone_{b}/measurement", f"node_{b}/multipliers", f"node_{b}/setpoint")]
        procs.append(subprocess.Popen([sys.executable, __file__, "recorder", *topics], env=env))
    rclpy.init()
    node = rclpy.create_node("floor_plant")
    try:
        pubs = {m.bess_node: node.create_publisher(Float64MultiArray, f"floor/zone_{m.bess_node}/measurement",
                                                   ROUND_QOS) for m in models}
        warm = 200
        got: dict[int, set[int]] = {}
        state = {"k": 0, "t0": 0.0, "t_end": 0.0}
        finished = Future()

        def send(k: int) -> None:
            if k == warm:
                state["t0"] = time.perf_counter()
            for p in pubs.values():
                p.publish(packet(k))

        def on_setpoint(raw: bytes, b: int) -> None:  # as the plant: the last setpoint of k opens k + 1
            k = key(raw)
            got.setdefault(k, set()).add(b)
            if k == state["k"] and len(got[k]) == len(models):
                got.pop(k)
                state["k"] = k + 1
                if k + 1 == warm + iterations:
                    state["t_end"] = time.perf_counter()
                    finished.set_result(True)
                else:
                    send(k + 1)

        for m in models:
            node.create_subscription(Float64MultiArray, f"floor/node_{m.bess_node}/setpoint",
                                     lambda raw, b=m.bess_node: on_setpoint(raw, b), ROUND_QOS, raw=True)
        executor = _FastExecutor()
        executor.add_node(node)

        def matched() -> bool:  # every zone's publishers and subscriptions and a recorder's
            return (all(p.get_subscription_count() >= 1 + recorded for p in pubs.values())
                    and all(node.count_publishers(f"/floor/node_{m.bess_node}/setpoint") >= 1 for m in models)
                    and all(node.count_subscribers(f"/floor/node_{m.bess_node}/setpoint") >= 1 + recorded
                            for m in models)
                    and all(node.count_subscribers(f"/floor/node_{b}/multipliers") >= len(nbs) + recorded
                            for b, nbs in neighbours.items()))

        end = time.monotonic() + timeout_s
        while not matched():
            if time.monotonic() > end:
                raise RuntimeError(f"floor: publishers and subscriptions of the pattern not matched in {timeout_s} s")
            time.sleep(0.05)
        time.sleep(1.0)  # discovery settles
        send(0)
        # the first packets can still be lost while the last matches complete (graph counts can run ahead of the
        # reliable writers' acknowledged matches); an iteration of the untimed warm-up that makes no progress in
        # RESEND_S is sent again, a timed one never is (it would distort the figure)
        end = time.monotonic() + timeout_s
        while not finished.done() and time.monotonic() < end:
            before = state["k"]
            executor.spin_until_future_complete(finished, timeout_sec=RESEND_S)
            if not finished.done() and state["k"] == before and before < warm:
                send(before)
        if not finished.done():
            raise RuntimeError(f"floor: stuck at iteration {state['k']} after {timeout_s} s")
        return 1e3 * (state["t_end"] - state["t0"]) / iterations
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def floor_key(container: bool, recorder: bool) -> str:
    """The JSON key of a floor (``floor_iteration_ms``, ``floor_container_recorded_iteration_ms``, ...)."""
    return "floor" + ("_container" if container else "") + ("_recorded" if recorder else "") + "_iteration_ms"


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "zones":  # a zone process: [[bess, [neighbours]], ...] as JSON
        return zones_main([(int(b), [int(n) for n in nbs]) for b, nbs in json.loads(sys.argv[2])])
    if len(sys.argv) > 1 and sys.argv[1] == "recorder":  # the recorder process: the topics to subscribe
        return recorder_main(sys.argv[2:])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=3000, help="timed iterations (after 200 warm-up ones)")
    ap.add_argument("--container", action="store_true", help="every zone a node of one process (bringup --container)")
    ap.add_argument("--recorder", action="store_true", help="one more process subscribed to every topic (a recorder)")
    args = ap.parse_args()
    ms = floor_iteration_ms(args.iterations, container=args.container, recorder=args.recorder)
    print(json.dumps({floor_key(args.container, args.recorder): round(ms, 3)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
