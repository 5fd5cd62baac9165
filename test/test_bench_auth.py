"""``bench/bench_auth.py``'s comparison of two feeders run side by side: the span both ran through, and each one's
time over the same periods (the figure the authentication cost is read from, issue 10)."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from ros_helpers import ROOT

sys.path.insert(0, str(ROOT / "bench"))
from bench_auth import common_span, period_times


def _steady(start_s: float, seconds_per_period: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Periods 0.. closing after ``seconds_per_period`` each, from ``start_s``."""
    return np.arange(len(seconds_per_period)), start_s + np.cumsum(seconds_per_period)


def test_the_span_compares_the_same_periods_while_both_ran():
    rng = np.random.default_rng(3)
    cost = rng.uniform(0.01, 0.2, 1440)  # the day's periods are unequal: night ones short, noon ones long
    fast = _steady(100.0, cost)
    slow = _steady(100.7, 1.08 * cost)  # started 0.7 s later, 8 % dearer per period
    a_s, b_s, first, last = common_span(fast, slow, 20)
    assert first == 20
    # the slower one's last whole period before the faster one ended, not the day's end
    assert last == np.floor(np.interp(fast[1][-1], slow[1], slow[0]))
    assert slow[1][int(last)] <= fast[1][-1] < slow[1][int(last) + 1]
    assert b_s / a_s == pytest.approx(1.08, abs=1e-12)  # the late start does not enter: each over its own periods
    assert a_s == pytest.approx(fast[1][int(last)] - fast[1][20])


def test_the_span_is_symmetric_in_which_feeder_is_slower():
    cost = np.full(500, 0.05)
    a, b = _steady(0.0, 1.05 * cost), _steady(0.0, cost)
    a_s, b_s, _, _ = common_span(a, b, 10)
    assert a_s / b_s == pytest.approx(1.05, abs=1e-12)


def test_no_span_when_the_slower_feeder_had_barely_started():
    fast = _steady(0.0, np.full(100, 0.01))
    slow = _steady(0.9, np.full(100, 0.01))
    with pytest.raises(ValueError, match="no common span"):
        common_span(fast, slow, 20)


def test_period_times_come_from_the_bringup_summary_on_one_clock():
    summary = {"activated_at_s": 1000.0, "period_done_s": [[0, 0.5], [1, 0.75], [2, 1.5]]}
    periods, times = period_times(summary)
    assert periods.tolist() == [0, 1, 2]
    assert times.tolist() == [1000.5, 1000.75, 1001.5]
    with pytest.raises(RuntimeError, match="fewer than two"):
        period_times({"activated_at_s": 0.0, "period_done_s": [[0, 1.0]]})
