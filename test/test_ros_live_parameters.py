"""Live parameters over ROS: an operator narrows the voltage band of a running feeder through the standard
parameter service; a bad value is refused with the reason and changes nothing; a good one takes effect at the
next period, visibly in the bag, and the controllers then hold the new band."""

from __future__ import annotations

import time

import numpy as np
from ros_helpers import Probe, bringup_failed, read_bag, ros_env, start_bringup, stop_bringup, wait_active

from bess_msgs_py.messages import PeriodSummary

PERIODS, FACTOR = 16, 60.0  # a 60 s period lasts 1 s: room to set the parameters of eight nodes mid-run
NEW_UPPER = 1.04  # below the noon optimum's 1.047 p.u.: the band then binds


def test_a_narrower_band_set_live_is_refused_when_bad_applied_next_period_when_good_and_held(cfg, tmp_path):
    env = ros_env()
    bag = tmp_path / "live"
    proc = start_bringup(bag, "distributed", case="day", env=env,
                         extra=["--first-period", "720", "--periods", str(PERIODS), "--real-time-factor", str(FACTOR)])
    probe = Probe(env)
    nodes = ["/grid_sim", *(f"/bess_ctrl_{b}" for b in cfg.bess.nodes)]
    try:
        assert wait_active(probe, "/grid_sim"), bringup_failed(proc, "the plant never became active")
        ok, reason = probe.set_parameters("/bess_ctrl_9", {"v_upper_pu": 0.9})  # below the lower limit
        assert not ok and "lower < upper" in reason, reason
        ok, reason = probe.set_parameters("/grid_sim", {"resend_after_s": 5.0})  # beyond the round deadline
        assert not ok and "round_deadline_s" in reason, reason
        time.sleep(3.0)  # a few periods at the configured band
        for name in nodes:
            ok, reason = probe.set_parameters(name, {"v_upper_pu": NEW_UPPER})
            assert ok, (name, reason)
        _, err = proc.communicate(timeout=180)
    finally:
        probe.close()
        stop_bringup(proc)
    assert proc.returncode == 0, err[-3000:]
    msgs = read_bag(bag)
    retuned: dict[str, int] = {}
    for m in msgs["/diagnostics"]:
        for st in m.status:
            values = {kv.key: kv.value for kv in st.values}
            if "retuned_at_period" in values:
                assert float(values["v_upper_pu"]) == NEW_UPPER
                retuned.setdefault(st.name.split(":")[0], int(values["retuned_at_period"]))
    assert set(retuned) == {n.lstrip("/") for n in nodes}, retuned  # every node reported when it took effect
    summaries = sorted((PeriodSummary.from_msg(m, "bag") for m in msgs["/grid/period_summary"]),
                       key=lambda s: s.period)
    first = max(retuned.values())  # from this period on every node uses the new band
    assert 2 <= first < PERIODS - 3
    before = np.array([s.v_max_pu for s in summaries[:min(retuned.values())]])
    after = np.array([s.v_max_pu for s in summaries[first + 1:]])
    assert before.max() > NEW_UPPER + 2e-3  # the old band did not bind at 1.04
    assert after.max() < NEW_UPPER + 1e-3, after  # the new one is held (to the controllers' tolerance)
