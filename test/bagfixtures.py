"""Write rosbag2 bags with the project's topics and layouts from an in-process run (no ROS processes).

The bags follow ``bess_msgs_py.layouts``: labelled ``std_msgs/Float64MultiArray`` messages whose
``data`` starts with ``[period, iteration, stamp_s]``. Tests use them so the analysis tools can be
checked against the in-process study (``bess_dist_ctrl.control.inprocess``) without running the ROS graph.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from bess_dist_ctrl.control import inprocess as runs
from bess_dist_ctrl.control.problem import period_problem, regulation_cost
from bess_msgs_py.layouts import META_LABEL, META_SIZE
from grid_sim_node.choices import ZONE_MODES
from grid_sim_node.config import SystemConfig
from grid_sim_node.feeder import Feeder
from grid_sim_node.scenario import period_injections, static_injections

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
F64 = "std_msgs/msg/Float64MultiArray"
T0_NS = 1_700_000_000_000_000_000
ITERATION_NS = 2_000_000  # 2 ms of recorded (wall) time between iterations
PERIOD_NS = 20_000_000  # 20 ms of recorded time between periods


def _qos(reliable: bool = True, transient: bool = False, depth: int = 100) -> Qos:
    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, depth, QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               QosDurability.TRANSIENT_LOCAL if transient else QosDurability.VOLATILE, zero, zero,
               QosLiveliness.AUTOMATIC, zero, False)


def labelled(period: int, iteration: int, stamp_s: float, blocks: Sequence[tuple[str, str, np.ndarray]]) -> object:
    """A labelled Float64MultiArray: meta then ``<field>:<unit>`` blocks in the given order."""
    types = TYPESTORE.types
    dims = [types["std_msgs/msg/MultiArrayDimension"](label=META_LABEL, size=META_SIZE, stride=0)]
    data = [float(period), float(iteration), float(stamp_s)]
    for name, unit, values in blocks:
        arr = np.atleast_1d(np.asarray(values, dtype=float))
        dims.append(types["std_msgs/msg/MultiArrayDimension"](label=f"{name}:{unit}", size=arr.size, stride=0))
        data.extend(arr.tolist())
    layout = types["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0)
    return types[F64](layout=layout, data=np.asarray(data, dtype=np.float64))


@dataclass
class FixtureOptions:
    """How a fixture bag departs from a faithful recording (for tests of the analysis)."""

    namespace: str = ""
    drop_topics: tuple[str, ...] = ()  # topic suffixes not written
    loss_scale: float = 1.0  # multiplies loss_eq13_pu in grid/period_summary
    loss_per_iteration: bool = True  # grid/bus_voltage carries the loss blocks, as the plant node writes them
    storage: StoragePlugin = StoragePlugin.MCAP
    reverse_blocks: bool = False  # write the labelled blocks in reverse order


@dataclass
class _BagWriter:
    path: Path
    opts: FixtureOptions
    writer: Writer = field(init=False)
    conns: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.writer = Writer(self.path, version=9, storage_plugin=self.opts.storage)
        self.writer.open()

    def write(self, topic: str, msgtype: str, msg: object, t_ns: int, transient: bool = False) -> None:
        if any(topic.endswith(s) for s in self.opts.drop_topics):
            return
        name = f"/{self.opts.namespace}/{topic}" if self.opts.namespace else f"/{topic}"
        if topic == "clock":
            name = "/clock"
        if name not in self.conns:
            self.conns[name] = self.writer.add_connection(name, msgtype, typestore=TYPESTORE,
                                                          offered_qos_profiles=[_qos(transient=transient)])
        self.writer.write(self.conns[name], t_ns, TYPESTORE.serialize_cdr(msg, msgtype))

    def f64(self, topic: str, t_ns: int, period: int, iteration: int, stamp_s: float,
            blocks: list[tuple[str, str, np.ndarray]], transient: bool = False) -> None:
        if self.opts.reverse_blocks:
            blocks = blocks[::-1]
        self.write(topic, F64, labelled(period, iteration, stamp_s, blocks), t_ns, transient)

    def clock(self, t_ns: int, stamp_s: float) -> None:
        time = TYPESTORE.types["builtin_interfaces/msg/Time"](sec=int(stamp_s), nanosec=round(stamp_s % 1 * 1e9))
        self.write("clock", "rosgraph_msgs/msg/Clock", TYPESTORE.types["rosgraph_msgs/msg/Clock"](clock=time), t_ns)

    def battery(self, t_ns: int, stamp_s: float, node: int, soc: float, energy_puh: float) -> None:
        types = TYPESTORE.types
        header = types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=int(stamp_s), nanosec=0), frame_id=f"bess_{node}")
        nan = float("nan")
        msg = types["sensor_msgs/msg/BatteryState"](
            header=header, voltage=nan, temperature=nan, current=nan, charge=energy_puh, capacity=nan,
            design_capacity=nan, percentage=soc, power_supply_status=0, power_supply_health=0,
            power_supply_technology=0, present=True, cell_voltage=np.zeros(0, dtype=np.float32),
            cell_temperature=np.zeros(0, dtype=np.float32), location=f"node_{node}", serial_number="")
        self.write(f"bess/node_{node}/battery_state", "sensor_msgs/msg/BatteryState", msg, t_ns)

    def close(self) -> None:
        self.writer.close()


def _recording_runner(cfg: SystemConfig, mode: str, soc_initial: float) -> tuple[runs.ModeRunner, list]:
    """A ModeRunner whose plant remembers the voltage and loss of every measurement."""
    runner = runs.ModeRunner(cfg, Feeder(cfg.buses), mode, "lindistflow", soc_initial)
    seen: list = []
    measure: Callable = runner.plant.measure

    def recording(p: np.ndarray, q: np.ndarray):
        m = measure(p, q)
        seen.append((m.voltage_pu.copy(), m.flow.loss_eq13_pu, m.flow.loss_physical_pu, m.applied.p_pu.copy()))
        return m

    runner.plant.measure = recording  # type: ignore[method-assign]
    return runner, seen


def _write_period(bag: _BagWriter, cfg: SystemConfig, period: int, t_ns: int, outcome: runs.PeriodOutcome,
                  seen: list, p_base: np.ndarray, q_base: np.ndarray, energy_before: np.ndarray,
                  soc_after: np.ndarray, per_iteration: bool) -> int:
    """Write one period's messages; return the recorded time after it."""
    nodes = np.arange(1, cfg.buses.n_nodes + 1)
    bess_nodes = np.asarray(cfg.bess.nodes)
    stamp = period * cfg.control.period_s
    bag.clock(t_ns, stamp)
    bag.f64("grid/state", t_ns, period, 0, stamp,
            [("state_nodes", "node", nodes[1:]), ("p_base_pu", "pu", p_base), ("q_base_pu", "pu", q_base),
             ("bess_nodes", "node", bess_nodes), ("energy_puh", "puh", energy_before)])
    records = outcome.history
    p_full, q_full = np.r_[0.0, p_base], np.r_[0.0, q_base]  # node 1 (the slack) has no injection
    iterations = list(range(1, len(seen) + 1)) if per_iteration else [max(outcome.iterations, 1)]
    voltages = seen if per_iteration else [seen[-1]]
    problem = period_problem(cfg, p_base, q_base, energy_before)
    idx = bess_nodes - 2
    r_bb = Feeder(cfg.buses).r_block(idx)
    for i, (it, (v, loss, loss_physical, p_applied)) in enumerate(zip(iterations, voltages, strict=True)):
        t_ns += ITERATION_NS
        blocks = [("bus_voltage_nodes", "node", nodes), ("bus_voltage_pu", "pu", v)]
        if bag.opts.loss_per_iteration:
            blocks += [("loss_eq13_pu", "pu", np.array([loss])), ("loss_physical_pu", "pu", np.array([loss_physical])),
                       ("regulation_cost_pu", "pu", regulation_cost(problem, r_bb, p_applied))]
        bag.f64("grid/bus_voltage", t_ns, period, it, stamp, blocks)
        for z, node in enumerate(cfg.bess.nodes):
            zone = np.asarray(cfg.zones[node])
            bag.f64(f"grid/zone_{node}/measurement", t_ns, period, it, stamp,
                    [("zone_nodes", "node", zone), ("bus_voltage_pu", "pu", v[zone - 1]),
                     ("p_base_pu", "pu", p_full[zone - 1]), ("q_base_pu", "pu", q_full[zone - 1]),
                     ("energy_puh", "puh", energy_before[z:z + 1])])
            if per_iteration and records:
                rec = records[i]
                bag.f64(f"bess/node_{node}/setpoint", t_ns, period, it, stamp,
                        [("p_setpoint_pu", "pu", rec.p_setpoint_pu[z]), ("q_setpoint_pu", "pu", rec.q_setpoint_pu[z]),
                         ("max_voltage_change_pu", "pu", rec.max_voltage_change_pu),
                         ("primal_residual_pu", "pu", rec.primal_residual_pu)])
    t_ns += ITERATION_NS
    v = outcome.measurement.voltage_pu
    bag.f64("grid/period_summary", t_ns, period, 0, stamp,
            [("iterations", "count", outcome.iterations),
             ("loss_eq13_pu", "pu", outcome.loss_eq13_pu * bag.opts.loss_scale),
             ("loss_physical_pu", "pu", outcome.measurement.flow.loss_physical_pu),
             ("regulation_cost_pu", "pu", outcome.regulation_cost_pu),
             ("v_max_pu", "pu", v.max()), ("v_min_pu", "pu", v.min()), ("bess_nodes", "node", bess_nodes),
             ("p_applied_pu", "pu", outcome.p_pu), ("q_applied_pu", "pu", outcome.q_pu),
             ("soc", "fraction", soc_after)],
            transient=True)
    energy_after = soc_after * cfg.bess.energy_capacity_puh
    for z, node in enumerate(cfg.bess.nodes):
        bag.battery(t_ns, stamp, node, float(soc_after[z]), float(energy_after[z]))
    return t_ns + PERIOD_NS


def write_static_bag(path: Path, cfg: SystemConfig, mode: str, opts: FixtureOptions | None = None
                     ) -> runs.PeriodOutcome:
    """Run the static case of ``mode`` in-process, record it to a bag at ``path``; return the outcome."""
    opts = opts or FixtureOptions()
    runner, seen = _recording_runner(cfg, mode, cfg.static.soc_initial)
    p_base, q_base = static_injections(cfg)
    energy = runner.plant.energy_puh.copy()
    outcome = runner.run_period(p_base, q_base, record=True)
    if mode in ZONE_MODES:  # the plant's first measurement is iteration 0's, without BESS action
        seen = seen[1:]
    bag = _BagWriter(path, opts)
    _write_period(bag, cfg, cfg.static.minute, T0_NS, outcome, seen, p_base, q_base, energy,
                  runner.plant.soc.copy(), per_iteration=True)
    bag.close()
    return outcome


def write_day_bag(path: Path, cfg: SystemConfig, mode: str, periods: int, opts: FixtureOptions | None = None
                  ) -> runs.DayRun:
    """Run ``periods`` minutes of the 24-hour case in-process, record them; return the in-process DayRun."""
    opts = opts or FixtureOptions()
    runner, seen = _recording_runner(cfg, mode, cfg.day_soc_initial)
    bag = _BagWriter(path, opts)
    t_ns = T0_NS
    for t in range(periods):
        seen.clear()
        p_base, q_base = period_injections(cfg, t)
        energy = runner.plant.energy_puh.copy()
        outcome = runner.run_period(p_base, q_base)
        t_ns = _write_period(bag, cfg, t, t_ns, outcome, seen, p_base, q_base, energy, runner.plant.soc.copy(),
                             per_iteration=False)
    bag.close()
    return runs.run_day(cfg, mode, periods=periods)
