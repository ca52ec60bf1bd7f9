"""Threshold-free and threshold-dependent failure-detection metrics (pure numpy).

Definitions are binding in ``docs/method.md``: AUCPR over episode maxima, AUCPDT over
the Pareto front of (precision, penalized detection time), threshold metrics at a calibrated
threshold, Student-t confidence intervals over seeds, and the episode bootstrap and binomial
intervals of :mod:`vlafail_rl.metrics.bootstrap`.
"""

from __future__ import annotations

from vlafail_rl.metrics.bootstrap import (
    BootstrapInterval,
    PairedDifference,
    alarm_rate,
    bootstrap_ci,
    or_false_alarm_bound,
    paired_bootstrap,
)
from vlafail_rl.metrics.confidence import (
    ConfidenceInterval,
    clopper_pearson,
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
    "BootstrapInterval",
    "ConfidenceInterval",
    "PDTCurve",
    "PRCurve",
    "PairedDifference",
    "alarm_rate",
    "aucpdt",
    "aucpr",
    "bootstrap_ci",
    "clopper_pearson",
    "first_alarm_steps",
    "or_false_alarm_bound",
    "paired_bootstrap",
    "pdt_curve",
    "pr_curve",
    "seed_confidence_interval",
    "student_t_quantile",
    "threshold_metrics",
    "timestep_weighted_accuracy",
]
