"""``make demo``: the paper's studies in-process, then over ROS 2 with every run recorded, then the report.

1. in-process static and 24-hour studies (JSON summaries into ``out/``), also of the stressed variant
   (``cases.stressed`` in ``system.yaml``: PV at ``pv_scale`` times its rating, the upper voltage limit
   binding around noon; ``out/stressed_*_summary.json``);
2. the static and the 24-hour case over ROS 2 for distributed, centralised and no-BESS control,
   each recorded to ``bags/<case>_<mode>/`` by ``bess_dist_ctrl.bringup``;
3. ``bess_dist_ctrl.compare`` over those bags: ``out/report/report.html``;
4. the same six runs of the stressed variant (``bags/stressed_<case>_<mode>/``) and their report,
   ``out/report_stressed/report.html``, where Figs. 5 and 7 show the controllers holding 1.05 p.u.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from bess_dist_ctrl.analysis.progress import PERIOD_PROGRESS
from bess_dist_ctrl.studies.study import DAY_MODES, STATIC_MODES, day_study, static_study
from grid_sim_node.choices import AS_CONFIGURED, CASES, CENTRALIZED, DISTRIBUTED, NONE, STRESSED
from grid_sim_node.config import CONFIG_DIR, SystemConfig, load_system, stressed_variant

ROOT = CONFIG_DIR.parent  # the checkout: bags/ and out/ live here


def _in_process(cfg: SystemConfig, out: Path, prefix: str, title: str) -> None:
    """The static and the 24-hour study of ``cfg`` in process: JSON summaries and CSV series into ``out``."""
    print(f"== in-process static study{title}", flush=True)
    static = static_study(cfg, "lindistflow", out / f"{prefix}static")
    (out / f"{prefix}static_summary.json").write_text(json.dumps(static, indent=2))
    for name in STATIC_MODES:
        e = static[name]
        extra = f", {e['iterations']} iterations" if "iterations" in e else ""
        print(f"  {name:>12}: loss eq. 13 {e['loss_eq13_pu']:.5f} p.u., ratio {e['ratio']:.3f}, "
              f"Vmax {e['vmax_pu']:.4f}, violations {100 * e['violation_fraction']:.1f}%{extra}")
    print(f"== in-process 24-hour study{title}", flush=True)
    day = day_study(cfg, "lindistflow", out / f"{prefix}day", progress=sys.stderr.isatty())
    (out / f"{prefix}day_summary.json").write_text(json.dumps(day, indent=2))
    for name in DAY_MODES:
        e = day[name]
        print(f"  {name:>12}: {e['energy_loss_eq13_mwh']:.4f} MWh lost (eq. 13), {e['overvoltage_minutes']:g} min > "
              f"1.05 p.u., SoC {e['soc_min']:.2f}..{e['soc_max']:.2f}, "
              f"BESS delivered {e['bess_net_energy_mwh']:.3f} MWh, "
              f"substation supplied {e['substation_energy_mwh']:.3f} MWh")


def main() -> int:
    cfg = load_system()
    out = ROOT / "out"
    out.mkdir(exist_ok=True)
    _in_process(cfg, out, "", "")
    _in_process(stressed_variant(cfg), out, "stressed_", f" (stressed: PV at {cfg.stressed_pv_scale:g} x its rating)")
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    for prefix, variant, report in (("", AS_CONFIGURED, "report"), ("stressed_", STRESSED, "report_stressed")):
        code = _ros_runs_and_report(prefix, variant, logs, out / report)
        if code != 0:
            return code
    print("make report-check renders the report in headless Chromium and checks it (the stressed one: make "
          "report-check REPORT_DIR=out/report_stressed REPORT_BAGS=\"$(echo bags/stressed_*/)\")")
    return 0


def _ros_runs_and_report(prefix: str, variant: str, logs: Path, report: Path) -> int:
    """Both cases over ROS 2 in every mode for ``variant`` into ``bags/<prefix><case>_<mode>``, then their
    report; a process exit code."""
    bags = []
    for case in CASES:
        for mode in (DISTRIBUTED, CENTRALIZED, NONE):
            bag = ROOT / "bags" / f"{prefix}{case}_{mode}"
            log = logs / f"{prefix}{case}_{mode}.log"
            print(f"== ROS 2 run: {case} / {mode} ({variant}) -> {bag.relative_to(ROOT)} "
                  f"(node logs: {log.relative_to(ROOT)})", flush=True)
            cmd = [sys.executable, "-m", "bess_dist_ctrl.bringup", "--mode", mode, "--case", case,
                   "--variant", variant, "--bag", str(bag), "--overwrite"]
            code, summary = _bringup(cmd, log)
            if code != 0:
                print(f"bringup failed for {case}/{mode} (exit {code}); see {log}", file=sys.stderr)
                return code
            print("  " + summary)
            bags.append(str(bag))
    print(f"== comparison from the bags ({variant})", flush=True)
    done = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.compare", *bags, "--out", str(report)], cwd=ROOT)
    if done.returncode == 0:
        print(f"report: {report / 'report.html'}")
    return done.returncode


def _bringup(cmd: list[str], log: Path) -> tuple[int, str]:
    """Run one bringup: every node's output into ``log``, its progress lines (a line every 10 %) shown on
    stderr as well; (exit code, its JSON summary line)."""
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stderr is not None
        for line in proc.stderr:
            out.write(line)
            if line.startswith(PERIOD_PROGRESS):
                print("  " + line.rstrip(), file=sys.stderr, flush=True)
        stdout = proc.stdout.read() if proc.stdout else ""
        code = proc.wait()
    lines = stdout.strip().splitlines()
    return code, lines[-1] if lines else ""


if __name__ == "__main__":
    sys.exit(main())
