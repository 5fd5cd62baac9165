"""The nonlinear DistFlow plant against an independent Newton-Raphson power flow (issue 11, item 4).

The Newton-Raphson here is the textbook bus-injection form (MATPOWER's ``dSbus_dV``): complex
voltages, the bus admittance matrix ``Y = M^T diag(1/z) M`` from the test's own branch-node incidence
matrix (:func:`nodal_qp.incidence`, the bus table's parents) and the branch impedances ``r + jx``, the
root held at ``V0`` with angle 0, every other bus a PQ bus with the net injections. Nothing of
:mod:`grid_sim_node.powerflow` or the feeder's operators is used. The DistFlow sweep must agree with it
to ``AGREEMENT_PU`` in every voltage magnitude, sending-end branch flow and the physical loss, at
operating points of the config: the static case without and with the centralised optimum applied,
the day's peak-load minute at a source voltage lowered towards the lower limit, the stressed (high-PV)
static case, and a random synthetic feeder.
"""

from __future__ import annotations

import dataclasses

import nodal_qp as nq
import numpy as np
import pytest
import scipy.sparse as sp

from bess_dist_ctrl.control.inprocess import run_static
from grid_sim_node.config import BusTable, SystemConfig, stressed_variant
from grid_sim_node.feeder import Feeder, synthetic_buses
from grid_sim_node.numbering import reduced_index
from grid_sim_node.powerflow import distflow
from grid_sim_node.scenario import period_injections, static_injections

AGREEMENT_PU = 1e-8
NEWTON_TOL_PU = 1e-11  # power mismatch at which the Newton iteration stops (round-off floor here ~4e-13)
MAX_NEWTON = 30


@dataclasses.dataclass(frozen=True)
class NewtonResult:
    voltage: np.ndarray  # (n,) complex bus voltages
    iterations: int
    mismatch: float


def _admittance(buses: BusTable) -> sp.csr_matrix:
    cfg_like = type("Buses", (), {"buses": buses})  # nq.incidence reads only cfg.buses.parent
    inc = nq.incidence(cfg_like).astype(complex)
    y_branch = 1.0 / (buses.r_pu[1:] + 1j * buses.x_pu[1:])
    return (inc.T @ sp.diags(y_branch) @ inc).tocsr()


def newton_raphson(buses: BusTable, p_inj: np.ndarray, q_inj: np.ndarray, v0: float) -> NewtonResult:
    """Polar Newton-Raphson: root is the slack at ``v0``, every other bus PQ with net injection ``p + jq``."""
    y = _admittance(buses).toarray()
    n = buses.n_nodes
    v = np.full(n, complex(v0))
    s_spec = np.r_[0.0, p_inj] + 1j * np.r_[0.0, q_inj]
    pq = np.arange(1, n)
    for it in range(1, MAX_NEWTON + 1):
        current = y @ v
        mismatch = (v * np.conj(current) - s_spec)[pq]
        worst = float(np.max(np.abs(mismatch)))
        if worst < NEWTON_TOL_PU:
            return NewtonResult(v, it - 1, worst)
        vnorm = v / np.abs(v)
        ds_dtheta = 1j * np.diag(v) @ np.conj(np.diag(current) - y @ np.diag(v))
        ds_dvm = np.diag(v) @ np.conj(y @ np.diag(vnorm)) + np.conj(np.diag(current)) @ np.diag(vnorm)
        jac = np.block([[ds_dtheta[np.ix_(pq, pq)].real, ds_dvm[np.ix_(pq, pq)].real],
                        [ds_dtheta[np.ix_(pq, pq)].imag, ds_dvm[np.ix_(pq, pq)].imag]])
        step = np.linalg.solve(jac, -np.r_[mismatch.real, mismatch.imag])
        theta = np.angle(v)
        vm = np.abs(v)
        theta[pq] += step[:len(pq)]
        vm[pq] += step[len(pq):]
        v = vm * np.exp(1j * theta)
    raise AssertionError(f"Newton-Raphson did not converge in {MAX_NEWTON} iterations (mismatch {worst:g})")


def _with_setpoints(cfg: SystemConfig, p: np.ndarray, q: np.ndarray, p_bess: np.ndarray, q_bess: np.ndarray):
    p, q = p.copy(), q.copy()
    idx = reduced_index(cfg.bess.nodes)
    p[idx] += p_bess
    q[idx] += q_bess
    return p, q


def _static_optimum(cfg: SystemConfig):
    opt = run_static(cfg, "centralized", record=False)
    return _with_setpoints(cfg, *static_injections(cfg), opt.p_pu, opt.q_pu)


def _evening_low_source(cfg: SystemConfig):
    """Peak-load minute, every BESS injecting at its P rating, the source lowered until (on LinDistFlow) the
    lowest voltage meets the lower limit: a heavily loaded, low-voltage point."""
    minute = int(np.argmax(cfg.load_fraction))
    p, q = _with_setpoints(cfg, *period_injections(cfg, minute), cfg.bess.p_max_pu, 0.0 * cfg.bess.p_max_pu)
    f = Feeder(cfg.buses)
    drop = cfg.source_voltage_pu - (cfg.source_voltage_pu + f.apply_r(p) + f.apply_x(q)).min()
    return p, q, cfg.v_lower_pu + drop


# name -> (buses, p, q, v0) from the config
def _points(cfg: SystemConfig) -> dict[str, tuple]:
    stressed = stressed_variant(cfg)
    synthetic = synthetic_buses(60, seed=4)
    rng = np.random.default_rng(4)
    p_syn = -0.5 * synthetic.p_load_peak_pu[1:] + rng.uniform(0.0, 0.05, 59)
    return {
        "static_no_control": (cfg.buses, *static_injections(cfg), cfg.source_voltage_pu),
        "static_centralised": (cfg.buses, *_static_optimum(cfg), cfg.source_voltage_pu),
        "evening_low_source": (cfg.buses, *_evening_low_source(cfg)),
        "stressed_static": (cfg.buses, *static_injections(stressed), cfg.source_voltage_pu),
        "synthetic_60": (synthetic, p_syn, -0.5 * synthetic.q_load_peak_pu[1:], cfg.source_voltage_pu),
    }


POINTS = ("static_no_control", "static_centralised", "evening_low_source", "stressed_static", "synthetic_60")


@pytest.fixture(scope="module")
def points(cfg):
    return _points(cfg)


@pytest.mark.parametrize("name", POINTS)
def test_distflow_agrees_with_newton_raphson(name, points):
    buses, p, q, v0 = points[name]
    feeder = Feeder(buses)
    nr = newton_raphson(buses, p, q, v0)
    df = distflow(feeder, p, q, v0)
    np.testing.assert_allclose(df.voltage_pu, np.abs(nr.voltage), rtol=0, atol=AGREEMENT_PU)
    # sending-end flows of each branch: S = V_parent conj(I), I = (V_parent - V_node) / z
    parent = buses.parent[1:]
    z = buses.r_pu[1:] + 1j * buses.x_pu[1:]
    v_send = nr.voltage[parent]
    s_send = v_send * np.conj((v_send - nr.voltage[1:]) / z)
    np.testing.assert_allclose(df.p_branch_pu, s_send.real, rtol=0, atol=AGREEMENT_PU)
    np.testing.assert_allclose(df.q_branch_pu, s_send.imag, rtol=0, atol=AGREEMENT_PU)
    loss = float(buses.r_pu[1:] @ np.abs((v_send - nr.voltage[1:]) / z) ** 2)
    assert abs(df.loss_physical_pu - loss) < AGREEMENT_PU
    # the point is not trivial: the flows move the voltages well beyond the agreement asked for
    assert np.ptp(df.voltage_pu) > 1e4 * AGREEMENT_PU


def test_newton_raphson_of_the_test_is_itself_right(cfg):
    """Its solution meets the bus injections to its tolerance and, with no injection, is the flat source voltage."""
    p, q = static_injections(cfg)
    nr = newton_raphson(cfg.buses, p, q, cfg.source_voltage_pu)
    y = _admittance(cfg.buses)
    s = nr.voltage * np.conj(y @ nr.voltage)
    np.testing.assert_allclose(s[1:], p + 1j * q, rtol=0, atol=NEWTON_TOL_PU)
    flat = newton_raphson(cfg.buses, 0 * p, 0 * q, cfg.source_voltage_pu)
    np.testing.assert_allclose(flat.voltage, cfg.source_voltage_pu, atol=1e-15)
