"""Shared fixtures of the core tests."""

from __future__ import annotations

import pytest

from grid_sim_node.config import SystemConfig, load_system
from grid_sim_node.feeder import Feeder


@pytest.fixture(scope="session")
def cfg() -> SystemConfig:
    return load_system()


@pytest.fixture(scope="session")
def feeder(cfg: SystemConfig) -> Feeder:
    return Feeder(cfg.buses)
