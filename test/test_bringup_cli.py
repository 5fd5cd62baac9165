"""bringup's command line: arguments checked before any process starts, progress for long runs."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest
from ros_helpers import ROOT, ros_env

from bess_dist_ctrl.analysis.progress import Progress


@pytest.mark.parametrize(("extra", "says"), [
    (["--periods", "-3"], "--periods must be 0"),
    (["--first-period", "5000"], "beyond the day case's 1440 periods"),
    (["--first-period", "1400", "--periods", "50"], "has 40 periods from period 1400"),
    (["--real-time-factor", "-1"], "--real-time-factor must be"),
    (["--config", "/nonexistent/system.yaml"], "system.yaml"),
    (["--mode", "centralized", "--reference"], "--reference is for --mode distributed"),
])
def test_a_bad_argument_fails_at_once_naming_it_and_leaves_no_bag(tmp_path, extra, says):
    bag = tmp_path / "bag"
    out = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.bringup", "--mode", "distributed", "--case", "day",
                          "--bag", str(bag), *extra], cwd=ROOT, env=ros_env(), capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and says in out.stderr, out.stderr
    assert not bag.exists() and "grid_sim" not in out.stderr  # no process was started


def test_every_option_of_bringup_has_help_text():
    from bess_dist_ctrl.ros.bringup import build_parser

    actions = [a for a in build_parser()._actions if a.dest != "help"]
    assert len(actions) > 10 and not [a.dest for a in actions if not a.help]


def test_progress_writes_a_line_every_tenth_when_not_on_a_terminal():
    stream = io.StringIO()
    p = Progress(200, "bringup: period", stream)
    p.t0 = 0.0
    for done in range(1, 201):
        p.update(done)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 10 and lines[0].startswith("bringup: period 20/200 (10 %)") and "ETA" in lines[0]
    assert lines[-1].startswith("bringup: period 200/200 (100 %)")


def test_the_reference_runs_by_default_in_real_time_only():
    from bess_dist_ctrl.ros.bringup import parse_args, with_reference

    base, rt = ["--case", "day", "--bag", "b"], ["--real-time-factor", "60"]
    assert not with_reference(parse_args(["--mode", "distributed", *base]))
    assert with_reference(parse_args(["--mode", "distributed", *base, *rt]))
    assert not with_reference(parse_args(["--mode", "distributed", *base, *rt, "--no-reference"]))
    assert with_reference(parse_args(["--mode", "distributed", *base, "--reference"]))
    assert not with_reference(parse_args(["--mode", "none", *base, *rt]))
