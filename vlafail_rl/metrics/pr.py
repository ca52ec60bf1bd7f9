"""Episode-level precision-recall curve and AUCPR (average precision).

An episode's score is its maximum step score ``M_e = max_k s[e][k]``; AUCPR is the average
precision of ``M_e`` against the failure labels, ``sum_j (R_j - R_{j-1}) P_j`` over descending
distinct thresholds, exactly as scikit-learn's ``average_precision_score`` (no trapezoidal
interpolation). Binding definition: ``docs/method.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlafail_rl.metrics.pdt import validate_labelled_scores

__all__ = ["PRCurve", "aucpr", "episode_maxima", "pr_curve"]


@dataclass(frozen=True)
class PRCurve:
    """Precision and recall of "episode maximum >= threshold" at every distinct threshold.

    Attributes:
        thresholds: ascending distinct episode maxima, then ``inf`` (nothing flagged).
        precision: precision at each threshold (1 at ``inf``).
        recall: recall at each threshold (0 at ``inf``; non-increasing).
        num_failed: the number of failed episodes (recall's denominator).
    """

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    num_failed: int

    @property
    def average_precision(self) -> float:
        """Step-wise area ``sum_j (R_j - R_{j-1}) P_j`` (AUCPR).

        Summed as ``sum_j dTP_j P_j / n_failed`` with exact summation, so that a perfect
        ranking gives exactly 1.0.
        """
        # Recall is non-increasing along ascending thresholds: walk it backwards.
        d_tp = np.rint(-np.diff(self.recall) * self.num_failed)
        area = math.fsum((d_tp * self.precision[:-1]).tolist()) / self.num_failed
        return min(1.0, area)


def episode_maxima(episodes: list[np.ndarray]) -> np.ndarray:
    """Per-episode maximum score of validated episodes."""
    return np.fromiter((e.max() for e in episodes), dtype=np.float64, count=len(episodes))


def pr_curve(scores: Any, failed: Any) -> PRCurve:
    """Episode-level precision-recall curve over the episode maxima.

    Args:
        scores: a sequence of E one-dimensional array-likes (per-step scores).
        failed: E booleans.

    Raises:
        ValueError: on malformed input or a single class.

    Example:
        >>> c = pr_curve([[0.2, 0.9], [0.1, 0.4], [0.6]], [True, False, True])
        >>> c.thresholds.tolist(), c.recall.tolist()
        ([0.4, 0.6, 0.9, inf], [1.0, 1.0, 0.5, 0.0])
    """
    episodes, labels = validate_labelled_scores(scores, failed)
    return curve_of_maxima(episode_maxima(episodes), labels)


def curve_of_maxima(maxima: np.ndarray, labels: np.ndarray) -> PRCurve:
    """:func:`pr_curve` from validated episode maxima and labels (both classes present),
    for callers that evaluate many subsets of one validated set (the episode bootstrap)."""
    order = np.argsort(-maxima, kind="stable")
    m_sorted = maxima[order]
    y_sorted = labels[order]
    tp = np.cumsum(y_sorted)
    fp = np.cumsum(~y_sorted)
    last_of_value = np.ones(m_sorted.size, dtype=bool)
    last_of_value[:-1] = m_sorted[1:] != m_sorted[:-1]
    tp, fp, thr = tp[last_of_value], fp[last_of_value], m_sorted[last_of_value]
    precision = tp / (tp + fp)
    recall = tp / labels.sum()
    # Descending -> ascending, then the "nothing flagged" point.
    return PRCurve(
        thresholds=np.concatenate((thr[::-1], [np.inf])),
        precision=np.concatenate((precision[::-1], [1.0])),
        recall=np.concatenate((recall[::-1], [0.0])),
        num_failed=int(labels.sum()),
    )


def aucpr(scores: Any, failed: Any) -> float:
    """Area under the precision-recall curve of episode maxima (average precision).

    Example:
        >>> round(aucpr([[0.2, 0.9], [0.1, 0.4], [0.6]], [True, False, True]), 6)
        1.0
    """
    return pr_curve(scores, failed).average_precision
