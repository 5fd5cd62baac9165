"""``bench/floor.py``, the floor every ROS figure of ``bench_ros.py`` is set beside: the bare message pattern of an
iteration completes its rounds in both layouts, with and without a recorder subscribed to every topic, and says
which floor it measured."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from ros_helpers import ROOT, ros_env


@pytest.mark.parametrize("flags, key", [
    ([], "floor_iteration_ms"),
    (["--recorder"], "floor_recorded_iteration_ms"),
    (["--container"], "floor_container_iteration_ms"),
    (["--container", "--recorder"], "floor_container_recorded_iteration_ms"),
])
def test_floor_runs_its_rounds_in_each_layout(flags, key):
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "floor.py"), "--iterations", "50", *flags],
                          env=ros_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-4000:]
    figures = json.loads(proc.stdout)
    assert list(figures) == [key]
    assert 0.0 < figures[key] < 100.0  # ms per round: every one of the 250 rounds closed, none timed out
