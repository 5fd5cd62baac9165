"""The repository as a colcon / ament_python package (package.xml, setup.py, setup.cfg).

colcon (colcon-core and colcon-ros from the dev extras) builds the checkout, linked as ``src/bess_dist_ctrl``
of a temporary workspace, into that workspace's build and install trees. Every later step runs in the
environment of the sourced ``install/setup.sh`` without the checkout on ``PYTHONPATH`` and from another
working directory: executables are found with ``ament_index_python`` as ``ros2 run`` finds them, the installed
code is checked to load its modules, config and parameter files from the install tree, each node executable
starts and configures, the static distributed case runs from there with its bag, the installed compare reports
on that bag and the installed study runs.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory
from catkin_pkg.package import parse_package
from lifecycle_msgs.msg import Transition
from ros_helpers import ROOT, Probe, read_bag, ros_env

from bess_dist_ctrl.control.inprocess import run_static
from bess_msgs_py import topics
from bess_msgs_py.messages import PeriodSummary
from grid_sim_node import config as config_module
from grid_sim_node.config import load_system

PACKAGE = "bess_dist_ctrl"
CONFIG_GLOBS = ("config/*.yaml", "config/*.csv", "config/ros/*.yaml", "config/ros/*.xml")  # what setup.py installs
EXECUTABLES = ("grid_sim", "bess_ctrl", "bess_ctrl_container", "central_ctrl", "recorder", "bringup", "compare",
               "replay", "study")
MANAGED = {"grid_sim": [], "bess_ctrl": ["-p", "bess_node:=9"], "central_ctrl": []}  # executable -> extra args
RUN_DEPENDENCIES = {"rclpy", "std_msgs", "sensor_msgs", "diagnostic_msgs", "rosgraph_msgs", "lifecycle_msgs",
                    "builtin_interfaces", "rcl_interfaces", "ament_index_python", "python3-numpy", "python3-scipy",
                    "python3-yaml"}


@dataclass(frozen=True)
class Workspace:
    root: Path
    install: Path  # the install base (isolated layout: install/<package>/...)
    env: dict[str, str]  # the environment after sourcing install/setup.sh, on a domain of its own


def colcon_executable() -> str:
    """The colcon of this interpreter's environment (the venv's bin/)."""
    exe = Path(sys.executable).parent / "colcon"
    assert exe.is_file(), f"colcon is not installed beside {sys.executable} (dev extras of pyproject.toml)"
    return str(exe)


def sourced_env(install: Path, base: dict[str, str]) -> dict[str, str]:
    """``base`` after ``. install/setup.sh``, as a user's shell has it before ``ros2 run``."""
    done = subprocess.run(["sh", "-c", '. "$1/setup.sh" && env -0', "sh", str(install)], env=base,
                          capture_output=True, check=True, timeout=60)
    pairs = (item.split("=", 1) for item in done.stdout.decode().split("\0") if "=" in item)
    return dict(pairs)


def colcon_build(ws: Path, *options: str) -> Workspace:
    """``colcon build [options]`` of the checkout, linked as ``src/bess_dist_ctrl`` of the new workspace ``ws``,
    and the sourced environment of its install."""
    (ws / "src").mkdir()
    (ws / "src" / PACKAGE).symlink_to(ROOT, target_is_directory=True)
    base = ros_env(random.randint(1, 101))
    for var in ("PYTHONPATH", "AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH", "CMAKE_PREFIX_PATH"):
        base.pop(var, None)  # nothing of the checkout or of another workspace
    base["COLCON_HOME"] = str(ws / "colcon_home")  # no user defaults or mixins
    cmd = [colcon_executable(), "--log-base", str(ws / "log"), "build", "--base-paths", str(ws / "src"),
           "--build-base", str(ws / "build"), "--install-base", str(ws / "install"), *options]
    done = subprocess.run(cmd, cwd=ws, env=base, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"colcon build failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    assert f"Finished <<< {PACKAGE}" in done.stdout
    return Workspace(ws, ws / "install", sourced_env(ws / "install", base))


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    """``colcon build`` of the checkout into a temporary workspace."""
    return colcon_build(tmp_path_factory.mktemp("colcon_ws"))


def run_probe(code: str, env: dict[str, str], cwd: Path) -> dict:
    """What a Python snippet printed as JSON, run in ``env`` from ``cwd`` (where an install finds its code)."""
    done = subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout)


def ros2_run_path(package: str, executable: str) -> Path:
    """What ``ros2 run <package> <executable>`` runs (ros2run's get_executable_path): the one executable file
    of that name under ``lib/<package>/`` of the package's prefix in the ament index (``AMENT_PREFIX_PATH``)."""
    base = Path(get_package_prefix(package)) / "lib" / package
    found = [p for p in sorted(base.rglob(executable)) if p.is_file() and os.access(p, os.X_OK)
             and not any(part.startswith(".") for part in p.relative_to(base).parts)]  # ros2run skips dot dirs
    assert len(found) == 1, f"ros2 run {package} {executable}: found {found} under {base}"
    return found[0]


def test_build_installs_an_ament_package(workspace: Workspace, monkeypatch: pytest.MonkeyPatch) -> None:
    """Marker, manifest and every config file the code loads are installed; package.xml is format 3
    ament_python with the real run dependencies."""
    monkeypatch.setenv("AMENT_PREFIX_PATH", workspace.env["AMENT_PREFIX_PATH"])
    prefix = Path(get_package_prefix(PACKAGE))
    assert prefix.is_relative_to(workspace.install)
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()
    share = Path(get_package_share_directory(PACKAGE))
    manifest = parse_package(share / "package.xml")
    assert manifest.name == PACKAGE and manifest.package_format == 3
    assert manifest.get_build_type() == "ament_python"
    assert [str(lic) for lic in manifest.licenses] == ["Apache-2.0"]
    assert "Apache License" in (ROOT / "LICENSE").read_text()
    assert RUN_DEPENDENCIES <= {d.name for d in manifest.exec_depends}
    wanted = {p.relative_to(ROOT) for pattern in CONFIG_GLOBS for p in ROOT.glob(pattern)}
    installed = {p.relative_to(share) for p in (share / "config").rglob("*") if p.is_file()}
    assert wanted and installed == wanted
    for rel in wanted:
        assert (share / rel).read_bytes() == (ROOT / rel).read_bytes()


def test_ros2_run_finds_every_executable(workspace: Workspace, monkeypatch: pytest.MonkeyPatch) -> None:
    """Each executable is where ``ros2 run`` looks, nothing else is there, and pip users get the same names."""
    monkeypatch.setenv("AMENT_PREFIX_PATH", workspace.env["AMENT_PREFIX_PATH"])
    paths = {exe: ros2_run_path(PACKAGE, exe) for exe in EXECUTABLES}
    lib = Path(get_package_prefix(PACKAGE)) / "lib" / PACKAGE
    assert {p.name for p in lib.iterdir() if os.access(p, os.X_OK)} == set(EXECUTABLES)
    assert all(p.is_relative_to(workspace.install) for p in paths.values())
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(scripts) == set(EXECUTABLES)


def test_installed_code_needs_no_checkout(workspace: Workspace, tmp_path: Path) -> None:
    """From the install tree the modules, config/ and the parameter files all come from the install
    (config through ament_index_python), and bringup's children get the install's packages."""
    probe = ("import json, bess_dist_ctrl, bess_msgs_py, grid_sim_node, grid_sim_node.config as c, "
             "bess_dist_ctrl.ros.bringup as b; print(json.dumps({'modules': [m.__file__ for m in "
             "(bess_dist_ctrl, bess_msgs_py, grid_sim_node)], 'config': str(c.CONFIG_DIR), "
             "'system': str(c.DEFAULT_SYSTEM_FILE), 'params': str(b.PARAMS_DIR), 'root': str(b.ROOT)}))")
    where = run_probe(probe, workspace.env, tmp_path)
    share = workspace.install / PACKAGE / "share" / PACKAGE
    site = Path(where["root"])
    assert site.is_relative_to(workspace.install) and site.name == "site-packages"
    assert all(Path(m).is_relative_to(site) for m in where["modules"])
    assert Path(where["config"]) == share / "config"
    assert Path(where["system"]) == share / "config" / "system.yaml"
    assert Path(where["params"]) == share / "config" / "ros"


def test_node_executables_start_and_configure(workspace: Workspace, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """The four node executables, found as ``ros2 run`` does, start their nodes; the managed ones configure
    (which loads the installed system.yaml); the recorder writes its bag; SIGINT stops each with code 0."""
    monkeypatch.setenv("AMENT_PREFIX_PATH", workspace.env["AMENT_PREFIX_PATH"])
    cmds = {exe: [str(ros2_run_path(PACKAGE, exe)), "--ros-args", "-p", "authentication:=false", *extra]
            for exe, extra in MANAGED.items()}
    cmds["recorder"] = [str(ros2_run_path(PACKAGE, "recorder")), "--ros-args", "-p", f"bag:={tmp_path / 'bag'}"]
    procs = {exe: subprocess.Popen(cmd, env=workspace.env, cwd=tmp_path, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.PIPE, text=True) for exe, cmd in cmds.items()}
    probe = Probe(workspace.env, "colcon_probe")
    try:
        for exe, node in (("grid_sim", "grid_sim"), ("bess_ctrl", "bess_ctrl_9"), ("central_ctrl", "central_ctrl")):
            assert probe.change_state(node, Transition.TRANSITION_CONFIGURE, timeout_s=60.0), f"{exe}: configure"
        end = time.monotonic() + 30.0
        while "recorder" not in probe.node.get_node_names() and time.monotonic() < end:
            probe.spin()
        assert "recorder" in probe.node.get_node_names()
    finally:
        probe.close()
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        errors = {exe: proc.communicate(timeout=60)[1] for exe, proc in procs.items()}
    codes = {exe: proc.returncode for exe, proc in procs.items()}
    assert all(c == 0 for c in codes.values()), f"exit codes {codes}:\n" + "\n".join(
        f"--- {exe}\n{err[-1500:]}" for exe, err in errors.items())
    assert (tmp_path / "bag" / "metadata.yaml").is_file()


def test_static_distributed_case_from_the_install_tree(workspace: Workspace, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """``ros2 run bess_dist_ctrl bringup --mode distributed --case static``: every process from the install
    tree, the bag written, and its period summary that of the in-process study."""
    monkeypatch.setenv("AMENT_PREFIX_PATH", workspace.env["AMENT_PREFIX_PATH"])
    bag = tmp_path / "static_distributed"
    cmd = [str(ros2_run_path(PACKAGE, "bringup")), "--mode", "distributed", "--case", "static", "--bag", str(bag)]
    done = subprocess.run(cmd, env=workspace.env, cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, f"bringup exited {done.returncode}:\n{done.stderr[-4000:]}"
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["periods"] == 1 and set(summary["exit_codes"].values()) == {0}
    msgs = read_bag(bag)
    (summary_msg,) = msgs["/" + topics.PERIOD_SUMMARY]
    period = PeriodSummary.from_msg(summary_msg, "bag")
    ref = run_static(load_system(), "distributed")
    assert period.iterations == ref.iterations == summary["iterations_total"]
    np.testing.assert_allclose(period.p_applied_pu, ref.p_pu, rtol=0, atol=1e-9)
    # the installed compare turns that bag into Table 2 and the report
    report = tmp_path / "report"
    done = subprocess.run([str(ros2_run_path(PACKAGE, "compare")), str(bag), "--out", str(report)],
                          env=workspace.env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "distributed" in (report / "table2.md").read_text() and (report / "report.html").is_file()


def test_tool_executables_run_from_the_install_tree(workspace: Workspace, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """``study`` runs the static study on the installed config; ``replay`` answers ``--help`` (its run needs
    a live graph and a bag: the ROS tests cover it)."""
    monkeypatch.setenv("AMENT_PREFIX_PATH", workspace.env["AMENT_PREFIX_PATH"])
    done = subprocess.run([str(ros2_run_path(PACKAGE, "study")), "static", "--json"], env=workspace.env,
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    study = json.loads(done.stdout)
    assert study["case"] == "static" and study["distributed"]["violation_fraction"] == 0.0
    done = subprocess.run([str(ros2_run_path(PACKAGE, "replay")), "--help"], env=workspace.env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "--rate" in done.stdout, done.stderr[-3000:]


def test_symlink_install_runs_the_checkout(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> None:
    """``colcon build --symlink-install``: the executables are where ``ros2 run`` looks, and they run the
    checkout's modules and config (an edit takes effect without a rebuild); the static study runs from there."""
    ws = colcon_build(tmp_path_factory.mktemp("colcon_symlink_ws"), "--symlink-install")
    lib = ws.install / PACKAGE / "lib" / PACKAGE
    assert {p.name for p in lib.iterdir() if os.access(p, os.X_OK)} == set(EXECUTABLES)
    share = ws.install / PACKAGE / "share" / PACKAGE
    assert (share / "config" / "system.yaml").resolve() == ROOT / "config" / "system.yaml"
    probe = ("import json, os, bess_dist_ctrl, bess_msgs_py, grid_sim_node, grid_sim_node.config as c; "
             "print(json.dumps({'modules': [os.path.realpath(m.__file__) for m in "
             "(bess_dist_ctrl, bess_msgs_py, grid_sim_node)], 'config': os.path.realpath(c.CONFIG_DIR)}))")
    where = run_probe(probe, ws.env, tmp_path)
    assert all(Path(m).is_relative_to(ROOT) for m in where["modules"]) and Path(where["config"]) == ROOT / "config"
    done = subprocess.run([str(lib / "study"), "static", "--json"], env=ws.env, cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout)["distributed"]["violation_fraction"] == 0.0


def test_config_dir_is_found_in_checkout_then_ament_index_then_prefix(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """``find_config_dir``: the checkout's config/ when there is one, else share/bess_dist_ctrl/config of the
    package in the ament index, else that folder under sys.prefix (a plain ``pip install .``)."""
    def prefix_with_config(name: str, marker: bool) -> Path:
        prefix = tmp_path / name
        (prefix / "share" / PACKAGE / "config").mkdir(parents=True)
        (prefix / "share" / PACKAGE / "config" / "system.yaml").write_text("{}\n")
        if marker:
            (prefix / "share" / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
            (prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).write_text("")
        return prefix

    assert config_module.find_config_dir() == ROOT / "config"  # this checkout
    ament, pip_prefix = prefix_with_config("ament", marker=True), prefix_with_config("pip", marker=False)
    monkeypatch.setattr(config_module, "CHECKOUT_CONFIG_DIR", tmp_path / "no_checkout" / "config")
    monkeypatch.setattr(sys, "prefix", str(pip_prefix))
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(ament))
    assert config_module.find_config_dir() == ament / "share" / PACKAGE / "config"
    monkeypatch.delenv("AMENT_PREFIX_PATH")
    assert config_module.find_config_dir() == pip_prefix / "share" / PACKAGE / "config"
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "empty"))
    assert config_module.find_config_dir() == tmp_path / "no_checkout" / "config"  # loading then names this path


def test_wheel_gives_pip_users_the_same_scripts_and_config(tmp_path: Path) -> None:
    """``pip install .`` (the wheel, built the way pip builds it) installs the same console scripts and puts
    config/ under ``share/bess_dist_ctrl/`` of the environment, where ``find_config_dir`` looks third."""
    src = tmp_path / "src"  # a copy: an in-tree build would leave build/ in the shared checkout
    keep = ("bess_dist_ctrl", "bess_msgs_py", "grid_sim_node", "config", "resource")
    for name in keep:
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in ("pyproject.toml", "setup.py", "setup.cfg", "package.xml"):
        shutil.copy(ROOT / name, src / name)
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path / "dist"),
                           str(src)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        (entry_points,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
        lines = z.read(entry_points).decode().splitlines()
    start = lines.index("[console_scripts]") + 1
    scripts = dict(ln.split(" = ") for ln in lines[start:] if " = " in ln)
    assert scripts == tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(scripts) == set(EXECUTABLES)
    data = {n.split(".data/data/", 1)[1] for n in names if ".data/data/" in n}
    wanted = {f"share/{PACKAGE}/{p.relative_to(ROOT)}" for pattern in CONFIG_GLOBS for p in ROOT.glob(pattern)}
    assert data == wanted | {f"share/{PACKAGE}/package.xml", f"share/ament_index/resource_index/packages/{PACKAGE}"}
