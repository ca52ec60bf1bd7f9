"""Threshold calibration by a constant conformal band (pure numpy).

See :mod:`vlafail_rl.calibration.conformal` for the definition and the Bonferroni option.
"""

from __future__ import annotations

from vlafail_rl.calibration.conformal import (
    DetectorThreshold,
    ThresholdSet,
    calibrate,
    conformal_rank,
    conformal_threshold,
    min_calibration_size,
)

__all__ = [
    "DetectorThreshold",
    "ThresholdSet",
    "calibrate",
    "conformal_rank",
    "conformal_threshold",
    "min_calibration_size",
]
