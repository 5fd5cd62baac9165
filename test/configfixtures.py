"""Copies of the shipped configuration for the tests that edit one field and load it again."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from grid_sim_node.config import CONFIG_DIR

CONFIG_FILES = ("system.yaml", "feeder_ieee37.csv", "profiles_1min.csv")


def copy_config(directory: Path) -> Path:
    """The system file and the tables it names, copied into ``directory``; the copy's ``system.yaml``."""
    for name in CONFIG_FILES:
        shutil.copy(CONFIG_DIR / name, directory / name)
    return directory / "system.yaml"


def edit_system_file(path: Path, *edits: Callable[[dict[str, Any]], object]) -> None:
    """Apply each edit to the YAML tree of ``path`` in turn and write it back."""
    tree = yaml.safe_load(path.read_text())
    for edit in edits:
        edit(tree)
    path.write_text(yaml.safe_dump(tree))
