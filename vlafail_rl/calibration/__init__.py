"""Threshold calibration by a constant conformal band (pure numpy).

See :mod:`vlafail_rl.calibration.conformal` for the definition and the Bonferroni option.
"""

from __future__ import annotations

from vlafail_rl._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "DetectorThreshold": "conformal",
        "ThresholdSet": "conformal",
        "calibrate": "conformal",
        "conformal_rank": "conformal",
        "conformal_threshold": "conformal",
        "min_calibration_size": "conformal",
    },
)

__all__ = [
    "DetectorThreshold",
    "ThresholdSet",
    "calibrate",
    "conformal_rank",
    "conformal_threshold",
    "min_calibration_size",
]
