"""Threshold-free and threshold-dependent failure-detection metrics (pure numpy).

Definitions are binding in ``docs/method.md``: AUCPR over episode maxima, AUCPDT over
the Pareto front of (precision, penalized detection time), threshold metrics at a calibrated
threshold, and Student-t confidence intervals over seeds.
"""

from __future__ import annotations

from vlafail_rl.metrics.confidence import (
    ConfidenceInterval,
    seed_confidence_interval,
    student_t_quantile,
)
from vlafail_rl.metrics.pdt import PDTCurve, aucpdt, pdt_curve
from vlafail_rl.metrics.pr import PRCurve, aucpr, pr_curve
from vlafail_rl.metrics.thresholded import (
    first_alarm_steps,
    threshold_metrics,
    timestep_weighted_accuracy,
)

__all__ = [
    "ConfidenceInterval",
    "PDTCurve",
    "PRCurve",
    "aucpdt",
    "aucpr",
    "first_alarm_steps",
    "pdt_curve",
    "pr_curve",
    "seed_confidence_interval",
    "student_t_quantile",
    "threshold_metrics",
    "timestep_weighted_accuracy",
]
