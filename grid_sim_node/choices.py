"""Every list of choices a user can pick from, declared once."""

from __future__ import annotations

from grid_sim_node.config import ConfigError, SystemConfig, stressed_variant
from grid_sim_node.powerflow import SOLVERS

STATIC = "static"
DAY = "day"
CASES = (STATIC, DAY)  # the static case (paper sec. 5.1) and the 24-hour case (sec. 5.2)

NONE = "none"
CENTRALIZED = "centralized"
DISTRIBUTED = "distributed"
PAPER_EXACT = "paper_exact"
PLANT_MODES = (NONE, CENTRALIZED, DISTRIBUTED)  # which controllers answer the plant's rounds
ZONE_MODES = (DISTRIBUTED, PAPER_EXACT)  # step rule of a zone controller: accelerated or the paper's
STUDY_MODES = (NONE, CENTRALIZED, DISTRIBUTED, PAPER_EXACT)  # in-process runs

PLANT_MODELS = tuple(SOLVERS)  # lindistflow, distflow


def plant_mode(study_mode: str) -> str:
    """The plant's round mode of a study mode (both zone step rules answer distributed rounds)."""
    return DISTRIBUTED if study_mode in ZONE_MODES else study_mode


AS_CONFIGURED = "config"
STRESSED = "stressed"
VARIANTS = (AS_CONFIGURED, STRESSED)  # the system file as it is; every PV at cases.stressed.pv_scale x its rating


def with_variant(cfg: SystemConfig, variant: str, where: str = "variant") -> SystemConfig:
    """``cfg`` as the variant ``variant`` has it (ConfigError naming ``where`` for an unknown one)."""
    if variant not in VARIANTS:
        raise ConfigError(where, "variant", f"expected one of {VARIANTS}, got {variant!r}")
    return stressed_variant(cfg) if variant == STRESSED else cfg
