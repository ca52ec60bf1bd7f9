"""Threshold-dependent metrics at a fixed (calibrated) threshold.

An episode is flagged at its first step whose score is strictly greater than the threshold
(the calibrated alarm rule of ``docs/method.md``; pass ``strict=False`` for ``>=``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from vlafail_rl._validation import as_episode_scores, as_failed

__all__ = ["first_alarm_steps", "threshold_metrics", "timestep_weighted_accuracy"]


def first_alarm_steps(
    episodes: list[np.ndarray], threshold: float, strict: bool = True
) -> np.ndarray:
    """First alarm step of each episode, or -1 where the score never crosses ``threshold``.

    Example:
        >>> first_alarm_steps([np.array([0.0, 2.0, 3.0]), np.array([1.0])], 1.0).tolist()
        [1, -1]
    """
    if math.isnan(threshold):
        raise ValueError("threshold is NaN")
    out = np.full(len(episodes), -1, dtype=np.int64)
    for i, ep in enumerate(episodes):
        hit = ep > threshold if strict else ep >= threshold
        k = int(hit.argmax())
        if hit[k]:
            out[i] = k
    return out


def _validate(scores: Any, failed: Any) -> tuple[list[np.ndarray], np.ndarray]:
    episodes = as_episode_scores(scores)
    return episodes, as_failed(failed, len(episodes))


def threshold_metrics(
    scores: Any, failed: Any, threshold: float, strict: bool = True
) -> dict[str, float]:
    """Recall, specificity, precision, accuracy, F1, balanced accuracy and detection time.

    Args:
        scores: a sequence of E one-dimensional array-likes (per-step scores).
        failed: E booleans.
        threshold: the alarm threshold (may be ``inf``: nothing is flagged).
        strict: flag on ``score > threshold`` (default, the calibrated alarm) or ``>=``.

    Returns:
        A dict with ``tpr`` (= recall), ``tnr``, ``precision`` (1 when nothing is flagged),
        ``accuracy``, ``f1`` (0 when there is no true positive), ``wacc`` (balanced accuracy,
        ``(tpr + tnr) / 2``), ``detection_time`` (mean normalised first-alarm time ``k / T``
        of the true positives; NaN when there is none, which ``num_tp == 0`` tells apart),
        ``twa`` (FIPER's timestep-weighted accuracy, see
        :func:`timestep_weighted_accuracy`), and the counts ``num_tp``, ``num_fp``,
        ``num_tn``, ``num_fn``. ``tpr`` is NaN without failed episodes and ``tnr`` NaN without
        successful ones.

    Example:
        >>> m = threshold_metrics([[0.0, 2.0], [0.5, 0.2], [3.0]], [True, False, True], 1.0)
        >>> m["tpr"], m["tnr"], m["precision"], m["detection_time"]
        (1.0, 1.0, 1.0, 0.25)
    """
    episodes, labels = _validate(scores, failed)
    first = first_alarm_steps(episodes, float(threshold), strict=strict)
    flagged = first >= 0
    tp = int(np.sum(flagged & labels))
    fp = int(np.sum(flagged & ~labels))
    fn = int(np.sum(~flagged & labels))
    tn = int(np.sum(~flagged & ~labels))
    n_pos, n_neg = tp + fn, tn + fp
    tpr = tp / n_pos if n_pos else math.nan
    tnr = tn / n_neg if n_neg else math.nan
    precision = tp / (tp + fp) if tp + fp else 1.0
    f1 = 2 * tp / (2 * tp + fp + fn) if tp else 0.0
    lengths = np.fromiter((e.size for e in episodes), dtype=np.float64, count=len(episodes))
    tp_mask = flagged & labels
    detection_time = float(np.mean(first[tp_mask] / lengths[tp_mask])) if tp else math.nan
    return {
        "tpr": tpr,
        "tnr": tnr,
        "precision": precision,
        "accuracy": (tp + tn) / labels.size,
        "f1": f1,
        "wacc": (tpr + tnr) / 2,
        "detection_time": detection_time,
        "twa": _twa(first, lengths, labels),
        "num_tp": tp,
        "num_fp": fp,
        "num_tn": tn,
        "num_fn": fn,
    }


def _twa(first: np.ndarray, lengths: np.ndarray, labels: np.ndarray) -> float:
    flagged = first >= 0
    credit = np.where(labels, np.where(flagged, 1.0 - first / lengths, 0.0), ~flagged)
    return float(credit.mean())


def timestep_weighted_accuracy(
    scores: Any, failed: Any, threshold: float, strict: bool = True
) -> float:
    """FIPER's timestep-weighted accuracy (Römer et al., 2026), as we read it.

    Each successful episode earns 1 when it raises no alarm; each failed episode earns
    ``1 - k / T`` when its first alarm is at step ``k`` (earlier detections earn more) and 0
    when it is missed; the metric is the mean credit over all episodes. It is reported under
    this name only, never as WACC (which is balanced accuracy).

    Example:
        >>> timestep_weighted_accuracy([[0.0, 2.0], [0.5, 0.2]], [True, False], 1.0)
        0.75
    """
    episodes, labels = _validate(scores, failed)
    first = first_alarm_steps(episodes, float(threshold), strict=strict)
    lengths = np.fromiter((e.size for e in episodes), dtype=np.float64, count=len(episodes))
    return _twa(first, lengths, labels)
