"""Failure detectors as pure torch/numpy functions (no environment or TorchRL imports).

- :class:`LLMDStatistics`: token-wise last-layer Mahalanobis distance (fit, score, save/load).
- :func:`acc_scores` / :func:`acc_step` / :func:`acc_update`: action chunk consistency, batch,
  incremental, and incremental as a pure function of the carried state.
- :func:`rank_fusion` / :func:`or_alarm`: FAIL, threshold-free and calibrated.
- :func:`ace_scores`, :func:`stac_scores`, :func:`diff_scores`: the paper's baselines.
"""

from __future__ import annotations

from vlafail_rl._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "ACCConfig": "acc_config",
        "ACCState": "acc",
        "Detector": "registry",
        "EMA_STARTS": "acc_config",
        "LLMDAccumulator": "llmd",
        "LLMDStatistics": "llmd",
        "LiveContext": "registry",
        "acc_raw": "acc",
        "acc_scores": "acc",
        "acc_step": "acc",
        "acc_update": "acc",
        "calibrate_replay": "registry",
        "ace_cell_size": "baselines",
        "ace_scores": "baselines",
        "detector_names": "registry",
        "detectors": "registry",
        "diff_scores": "baselines",
        "empirical_rank": "fusion",
        "fail_members": "registry",
        "fail_scores": "registry",
        "get_detector": "registry",
        "mmd_rbf_median": "baselines",
        "or_alarm": "fusion",
        "rank_fusion": "fusion",
        "register_detector": "registry",
        "sample_diff_inputs": "baselines",
        "stac_scores": "baselines",
        "time_control": "registry",
        "unregister_detector": "registry",
        "vmin_from_demos": "acc",
    },
)

__all__ = [
    "EMA_STARTS",
    "ACCConfig",
    "ACCState",
    "Detector",
    "LLMDAccumulator",
    "LLMDStatistics",
    "LiveContext",
    "acc_raw",
    "acc_scores",
    "acc_step",
    "acc_update",
    "ace_cell_size",
    "ace_scores",
    "calibrate_replay",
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
    "time_control",
    "unregister_detector",
    "vmin_from_demos",
]
