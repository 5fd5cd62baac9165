"""Every list of choices a user can pick from, declared once."""

from __future__ import annotations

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
