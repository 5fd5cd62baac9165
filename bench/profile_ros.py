"""Where the CPU of the running ROS system goes: every callback, round event and wire call timed in the processes.

Runs ``bringup`` (distributed, the day case, a stretch of periods) with a ``sitecustomize`` on the
processes' path that wraps, in every node, the zone callbacks, the round-machine events, the wire layer
(``Wire.encode``, ``ManagedNode.receive``: tag and decode) and ``Publisher.publish`` with a timer of the
CPU time of the calling thread. Nothing of the package is changed. A wrapper reads the thread's CPU clock
twice, a system call of about 1 us each on this host, so a timed call costs about 2 us more than it
would, and an enclosing call carries that cost of every timed call inside it. Prints one JSON object:
per role (``plant``, ``controllers``) and call, the count, the CPU seconds and the microseconds per call,
beside each process's CPU seconds and the run's wall time.

The tags' cost is the difference of ``encode`` and ``receive`` between a run with and one without
authentication. ``--tag-calls`` also times the tag calls themselves (``Authenticator.sign``, ``verify``,
``_continued``, one tag's hash) and gives their share of all the run's CPU, measured inside one run (so a host
that is slower or faster that minute scales both sides): at least the keyed hashes (``auth._continued``), at
most everything signing and verifying do, their encoding and decoding included, which an unauthenticated run
does too (``authentication_share_of_cpu``). Those timers sit inside ``encode`` and ``receive``, which then read
the cost of their timers too (sign: one plus one per receiver; verify: two): 3-6 and 7-13
us a call in the nodes (two runs, when verify timed the hash through a method of its own), as much as the tags
themselves cost there or more. Compare ``encode`` and ``receive`` without ``--tag-calls``.

    PYTHONPATH=. .venv/bin/python bench/profile_ros.py [--first-period 600] [--periods 240] [--no-authentication]
        [--tag-calls]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
from ros_helpers import ros_env, run_bringup

# wrapped in every process that imports the module: module -> (class, methods, label prefix)
WRAPPED = {
    "grid_sim_node.ros.common": [("Wire", ("encode",), ""), ("ManagedNode", ("receive",), "")],
    "bess_dist_ctrl.control.rounds": [("ZoneRound", ("on_measurement", "on_multipliers", "on_tick"), "round.")],
    "bess_dist_ctrl.ros.zone_node": [("ZoneControllerNode", ("_on_measurement", "_on_multipliers", "_tick"),
                                      "callback.")],
    "rclpy.publisher": [("Publisher", ("publish",), "")],
}
# the tags (authenticated runs, --tag-calls): signing (hash and encode), verifying (decode and hash), the hash alone
# (a class of None: the module's own function, ``_continued``: one tag's hash, called by sign and verify)
TAG_CALLS = {"bess_msgs_py.auth": [("Authenticator", ("sign", "verify"), "auth."), (None, ("_continued",), "auth.")]}

SITECUSTOMIZE = '''
import atexit, importlib.machinery, os, sys, time
WRAPPED = {wrapped!r}
OUT = {out!r}
_acc = {{}}

def _wrap(owner, name, label):
    inner = getattr(owner, name)
    def timed(*args, **kwargs):
        start = time.thread_time_ns()
        try:
            return inner(*args, **kwargs)
        finally:
            entry = _acc.setdefault(label, [0, 0])
            entry[0] += time.thread_time_ns() - start
            entry[1] += 1
    setattr(owner, name, timed)

class _Finder:
    def find_spec(self, name, path=None, target=None):
        if name not in WRAPPED:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        run = spec.loader.exec_module
        def exec_module(module):
            run(module)
            for cls, methods, prefix in WRAPPED[name]:
                for method in methods:
                    _wrap(module if cls is None else getattr(module, cls), method, prefix + method)
        spec.loader.exec_module = exec_module
        return spec

sys.meta_path.insert(0, _Finder())

def _dump():
    if _acc:
        with open(os.path.join(OUT, str(os.getpid()) + ".json"), "w") as fh:
            fh.write(__import__("json").dumps({{"argv": sys.argv, "calls": _acc}}))

atexit.register(_dump)
'''


def role(argv: list[str]) -> str | None:
    """The role of a process from its command line (the plant, a controller, or None for the others)."""
    line = " ".join(argv)
    if "grid_sim_node" in line:
        return "plant"
    if "bess_dist_ctrl/__main__.py" in line or "bess_dist_ctrl.ros.zone_node" in line:
        return "controllers"
    return None


def authentication_share(totals: dict[str, dict[str, list[float]]], cpu_s: float) -> dict[str, float]:
    """The tags' CPU over all the processes' CPU (``cpu_s``): at least the keyed hashes, at most all of signing
    and verifying (their encode and decode included, which a run without tags does as well)."""
    def summed(*labels: str) -> float:
        return sum(calls[label][1] for calls in totals.values() for label in labels if label in calls)

    return {"hashes": round(summed("auth._continued") / cpu_s, 4),
            "sign_and_verify": round(summed("auth.sign", "auth.verify") / cpu_s, 4)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--first-period", type=int, default=600, help="first period of the day case (600 = 10:00)")
    ap.add_argument("--periods", type=int, default=240, help="periods to run")
    ap.add_argument("--no-authentication", action="store_true", help="run without message authentication")
    ap.add_argument("--tag-calls", action="store_true",
                    help="also time the tag calls (their timers inflate encode and receive, see above)")
    args = ap.parse_args()
    if args.tag_calls and args.no_authentication:
        ap.error("--tag-calls times the tags of an authenticated run; drop --no-authentication")
    wrapped = {**WRAPPED, **TAG_CALLS} if args.tag_calls else WRAPPED
    with tempfile.TemporaryDirectory(prefix="profile_ros_") as tmp:
        site, out = Path(tmp) / "site", Path(tmp) / "calls"
        site.mkdir()
        out.mkdir()
        (site / "sitecustomize.py").write_text(SITECUSTOMIZE.format(wrapped=wrapped, out=str(out)))
        env = ros_env()
        env["PYTHONPATH"] = f"{site}:{env['PYTHONPATH']}"
        extra = ["--first-period", str(args.first_period), "--periods", str(args.periods)]
        if args.no_authentication:
            extra.append("--no-authentication")
        run = run_bringup(Path(tmp) / "bag", "distributed", case="day", env=env, extra=extra, timeout_s=3600)
        totals: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(lambda: [0, 0.0]))
        for file in out.glob("*.json"):
            record = json.loads(file.read_text())
            who = role(record["argv"])
            if who is None:
                continue
            for label, (ns, count) in record["calls"].items():
                totals[who][label][0] += count
                totals[who][label][1] += ns / 1e9
    cpu = run["cpu_s"]
    result = {
        "authentication": not args.no_authentication, "tag_calls_timed": args.tag_calls, "periods": run["periods"],
        "iterations": run["iterations_total"], "run_s": run["run_s"],
        "cpu_s": {"plant": cpu["grid_sim"], "recorder": cpu["recorder"],
                  "controllers": round(sum(c for n, c in cpu.items() if n.startswith("bess_ctrl_")), 2)},
        "calls": {who: {label: {"count": int(n), "cpu_s": round(s, 3), "us_per_call": round(1e6 * s / n, 1)}
                        for label, (n, s) in sorted(calls.items())} for who, calls in sorted(totals.items())},
    }
    if args.tag_calls:
        result["authentication_share_of_cpu"] = authentication_share(totals, sum(cpu.values()))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
