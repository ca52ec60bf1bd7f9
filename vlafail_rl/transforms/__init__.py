"""TorchRL transforms that score every collected step: LLMD, ACC and FAIL's alarms, and the
sampling baselines (ACE, STAC, Diff) online."""

from __future__ import annotations

from vlafail_rl.transforms.baselines import (
    ACEScore,
    DiffScore,
    STACScore,
    baseline_generator_seed,
)
from vlafail_rl.transforms.scores import ACCScore, FailureMonitor, LLMDScore, scored_transforms

__all__ = [
    "ACCScore",
    "ACEScore",
    "DiffScore",
    "FailureMonitor",
    "LLMDScore",
    "STACScore",
    "baseline_generator_seed",
    "scored_transforms",
]
