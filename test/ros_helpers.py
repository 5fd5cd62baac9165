"""Helpers for the ROS tests and bench: isolated environments, bringup runs, bag reading."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

ROOT = Path(__file__).resolve().parents[1]


def ros_env(domain_id: int | None = None) -> dict[str, str]:
    """Environment of a test process: its own domain, discovery on this machine only."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id if domain_id is not None else 40 + random.randint(1, 100))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = str(ROOT)
    return env


def run_bringup(bag: Path, mode: str, case: str = "static", env: dict[str, str] | None = None,
                extra: list[str] | None = None, timeout_s: float = 120.0) -> dict:
    """Run bringup to completion; return its JSON summary (raise with its stderr on failure)."""
    proc = start_bringup(bag, mode, case, env, extra)
    out, err = proc.communicate(timeout=timeout_s)
    if proc.returncode != 0:
        raise AssertionError(f"bringup exited {proc.returncode}:\n{err[-4000:]}")
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one JSON line on stdout, got {out!r}"
    return json.loads(lines[0])


def start_bringup(bag: Path, mode: str, case: str = "static", env: dict[str, str] | None = None,
                  extra: list[str] | None = None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "bess_dist_ctrl.bringup", "--mode", mode, "--case", case, "--bag", str(bag),
           *(extra or [])]
    return subprocess.Popen(cmd, env=env or ros_env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def read_bag(bag: Path) -> dict[str, list]:
    """topic -> list of deserialised messages, in bag order."""
    out: dict[str, list] = defaultdict(list)
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages():
            out[conn.topic].append(reader.deserialize(raw, conn.msgtype))
    return dict(out)
