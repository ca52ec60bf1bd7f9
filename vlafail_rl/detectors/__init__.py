"""Failure detectors as pure torch/numpy functions (no environment or TorchRL imports).

- :class:`LLMDStatistics`: token-wise last-layer Mahalanobis distance (fit, score, save/load).
- :func:`acc_scores` / :func:`acc_step`: action chunk consistency, batch and incremental.
- :func:`rank_fusion` / :func:`or_alarm`: FAIL, threshold-free and calibrated.
- :func:`ace_scores`, :func:`stac_scores`, :func:`diff_scores`: the paper's baselines.
"""

from __future__ import annotations

from vlafail_rl.detectors.acc import ACCConfig, ACCState, acc_raw, acc_scores, acc_step
from vlafail_rl.detectors.baselines import (
    ace_cell_size,
    ace_scores,
    diff_scores,
    mmd_rbf_median,
    sample_diff_inputs,
    stac_scores,
)
from vlafail_rl.detectors.fusion import empirical_rank, or_alarm, rank_fusion
from vlafail_rl.detectors.llmd import LLMDAccumulator, LLMDStatistics
from vlafail_rl.detectors.registry import (
    Detector,
    LiveContext,
    detector_names,
    detectors,
    fail_members,
    fail_scores,
    get_detector,
    register_detector,
    unregister_detector,
)

__all__ = [
    "ACCConfig",
    "ACCState",
    "Detector",
    "LLMDAccumulator",
    "LLMDStatistics",
    "LiveContext",
    "acc_raw",
    "acc_scores",
    "acc_step",
    "ace_cell_size",
    "ace_scores",
    "detector_names",
    "detectors",
    "diff_scores",
    "empirical_rank",
    "fail_members",
    "fail_scores",
    "get_detector",
    "mmd_rbf_median",
    "or_alarm",
    "rank_fusion",
    "register_detector",
    "sample_diff_inputs",
    "stac_scores",
    "unregister_detector",
]
