"""Penalized detection time (PDT) curve and its area, AUCPDT.

Definitions (binding: ``docs/method.md``; the paper's Appendix "Penalized Detection
Time"). For a threshold ``tau`` an episode is detected at its first step ``k`` with
``s[e][k] >= tau``; the PDT of a failed episode is ``k / T_e``, or 1 when it is not detected.
``PDT(tau)`` is the mean over failed episodes; precision is ``detected failed / detected`` (1
when nothing is detected). Candidates are every distinct score value plus ``+inf``; the kept
points are the Pareto front in (precision up, PDT down), ordered by ascending threshold, and
``AUCPDT = sum_{k>=2} (P_k - P_{k-1}) * PDT_k``.

Algorithm (O(N log N) in the total number of steps N). As ``tau`` falls, an episode's first
detection step only changes when ``tau`` passes one of the episode's *prefix-maximum records*
(a step whose score exceeds every earlier score of the episode); every other score value yields
the same (precision, PDT) as the smallest record above it. So we

1. find all records of all episodes with one segmented running maximum;
2. give each record the change it causes when ``tau`` drops to its value: the episode's
   maximum turns the episode from undetected into detected (a true or false positive, and a
   failed episode's PDT from 1 to ``k / T``); any lower record moves a failed episode's first
   detection earlier, from the later record's step to its own;
3. sort the records by value, accumulate the changes and read the state off once per distinct
   value, which gives (threshold, precision, PDT) at every candidate that can differ.

Where several thresholds give the same (precision, PDT) we keep the largest one (the most
conservative threshold achieving that point). PDT sums are accumulated in extended precision
and compared after rounding to 12 decimals, so that mathematically equal points reached by
different sums are recognised as equal (reported PDTs are exact to 5e-13).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vlafail_rl._validation import as_episode_scores, as_failed

__all__ = ["PDTCurve", "aucpdt", "pdt_curve", "validate_labelled_scores"]

_PDT_DECIMALS = 12


@dataclass(frozen=True)
class PDTCurve:
    """The kept Pareto points of the PDT-vs-precision trade-off.

    Attributes:
        thresholds: ascending thresholds (the last is ``inf``: nothing detected).
        precision: precision at each threshold (non-decreasing).
        pdt: penalized detection time at each threshold (non-decreasing).
        failure_rate: fraction of failed episodes (the precision of flagging everything).
    """

    thresholds: np.ndarray
    precision: np.ndarray
    pdt: np.ndarray
    failure_rate: float

    @property
    def area(self) -> float:
        """AUCPDT: right-hand Riemann sum of PDT over precision."""
        return float(np.sum(np.diff(self.precision) * self.pdt[1:]))


def validate_labelled_scores(scores: Any, failed: Any) -> tuple[list[np.ndarray], np.ndarray]:
    """Validates scores and labels for the threshold-free metrics.

    Raises:
        ValueError: on malformed scores or labels, or when one class is missing (the metrics
            are undefined without both failed and successful episodes).
    """
    episodes = as_episode_scores(scores)
    labels = as_failed(failed, len(episodes))
    n_failed = int(labels.sum())
    if n_failed == 0:
        raise ValueError(
            f"no failed episode among the {labels.size} episodes: failure-detection metrics "
            "are undefined without failures"
        )
    if n_failed == labels.size:
        raise ValueError(
            f"all {labels.size} episodes failed: failure-detection metrics are undefined "
            "without successful episodes"
        )
    return episodes, labels


def _flatten(episodes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lengths = np.fromiter((e.size for e in episodes), dtype=np.int64, count=len(episodes))
    flat = episodes[0] if len(episodes) == 1 else np.concatenate(episodes)
    starts = np.zeros(len(episodes), dtype=np.int64)
    np.cumsum(lengths[:-1], out=starts[1:])
    return flat, lengths, starts


def _records(
    flat: np.ndarray, lengths: np.ndarray, starts: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Prefix-maximum records of every episode.

    Returns:
        ``uniq`` (the sorted distinct scores) and, for the records in episode-then-time order,
        their value ranks into ``uniq``, episode ids and step indices.
    """
    uniq, rank = np.unique(flat, return_inverse=True)
    rank = rank.reshape(-1).astype(np.int64)
    ep_id = np.repeat(np.arange(lengths.size, dtype=np.int64), lengths)
    # Offsetting ranks by episode makes one running maximum act per episode: every key of
    # episode e lies above every key of episode e - 1.
    key = rank + ep_id * (uniq.size + 1)
    running = np.maximum.accumulate(key)
    is_record = np.empty(flat.size, dtype=bool)
    is_record[0] = True
    np.greater(running[1:], running[:-1], out=is_record[1:])
    idx = np.flatnonzero(is_record)
    rec_ep = ep_id[idx]
    return uniq, rank[idx], rec_ep, idx - starts[rec_ep]


def _candidate_points(
    episodes: list[np.ndarray], labels: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(threshold, precision, pdt) at +inf and at every distinct record value.

    Ordered by descending threshold (index 0 is ``+inf``).
    """
    flat, lengths, starts = _flatten(episodes)
    uniq, rec_rank, rec_ep, rec_k = _records(flat, lengths, starts)
    n_rec = rec_rank.size
    is_last = np.ones(n_rec, dtype=bool)  # the episode maximum is its last record
    is_last[:-1] = rec_ep[1:] != rec_ep[:-1]
    rec_failed = labels[rec_ep]
    t_norm = rec_k.astype(np.longdouble) / lengths[rec_ep].astype(np.longdouble)
    later = np.ones(n_rec, dtype=np.longdouble)  # PDT before this record fires
    later[:-1] = np.where(is_last[:-1], 1.0, t_norm[1:])
    d_pdt = np.where(rec_failed, t_norm - later, 0.0)
    d_tp = (is_last & rec_failed).astype(np.int64)
    d_fp = (is_last & ~rec_failed).astype(np.int64)

    order = np.argsort(-rec_rank, kind="stable")
    sorted_rank = rec_rank[order]
    # Read the cumulative state at the end of each group of equal values.
    group_end = np.ones(n_rec, dtype=bool)
    group_end[:-1] = sorted_rank[1:] != sorted_rank[:-1]
    n_failed = int(labels.sum())
    tp = np.cumsum(d_tp[order])[group_end]
    fp = np.cumsum(d_fp[order])[group_end]
    pdt_sum = n_failed + np.cumsum(d_pdt[order])[group_end]

    thresholds = np.concatenate(([np.inf], uniq[sorted_rank[group_end]]))
    detected = tp + fp
    precision = np.ones(thresholds.size)
    precision[1:] = np.divide(tp, detected, out=np.ones(tp.size), where=detected > 0)
    pdt = np.ones(thresholds.size)
    pdt[1:] = (pdt_sum / n_failed).astype(np.float64)
    # Rounding removes the last bits of summation error, so that exact cases stay exact
    # (PDT 0 when everything is flagged at step 0) and equal points compare equal.
    return thresholds, precision, np.clip(np.round(pdt, _PDT_DECIMALS), 0.0, 1.0)


def _pareto(precision: np.ndarray, pdt_key: np.ndarray) -> np.ndarray:
    """Indices (into the descending-threshold arrays) of the kept, deduplicated points."""
    position = np.arange(precision.size)  # 0 = +inf; larger = smaller threshold
    order = np.lexsort((position, pdt_key, -precision))
    p_sorted = precision[order]
    first_of_p = np.ones(order.size, dtype=bool)
    first_of_p[1:] = p_sorted[1:] != p_sorted[:-1]
    heads = order[first_of_p]  # per precision value: lowest PDT, then largest threshold
    head_pdt = pdt_key[heads]
    best_before = np.full(heads.size, np.inf)
    if heads.size > 1:
        best_before[1:] = np.minimum.accumulate(head_pdt[:-1])
    return heads[head_pdt < best_before]


def pdt_curve(scores: Any, failed: Any) -> PDTCurve:
    """Computes the Pareto-optimal PDT-vs-precision points.

    Args:
        scores: a sequence of E one-dimensional array-likes, one score per step of each episode
            (higher means more likely failure).
        failed: E booleans, the ground-truth failure label of each episode.

    Returns:
        The kept points in ascending threshold order.

    Raises:
        ValueError: on NaN/inf scores, empty episodes, mismatched lengths or a single class.

    Example:
        >>> curve = pdt_curve([[0.1, 0.9], [0.2, 0.3]], [True, False])
        >>> curve.thresholds.tolist(), curve.precision.tolist(), curve.pdt.tolist()
        ([0.1, 0.9], [0.5, 1.0], [0.0, 0.5])
    """
    episodes, labels = validate_labelled_scores(scores, failed)
    return curve_of_validated(episodes, labels)


def curve_of_validated(episodes: list[np.ndarray], labels: np.ndarray) -> PDTCurve:
    """:func:`pdt_curve` of scores and labels already validated by
    :func:`validate_labelled_scores` (float64 episodes, both classes present), for callers
    that evaluate many subsets of one validated set (the episode bootstrap)."""
    thresholds, precision, pdt = _candidate_points(episodes, labels)
    kept = np.sort(_pareto(precision, pdt))[::-1]  # ascending threshold
    return PDTCurve(
        thresholds=thresholds[kept],
        precision=precision[kept],
        pdt=pdt[kept],
        failure_rate=float(labels.mean()),
    )


def aucpdt(scores: Any, failed: Any) -> float:
    """Area under the penalized-detection-time curve (lower is better).

    A perfect detector (every failure flagged at its first step, no false alarm) scores 0; a
    detector that never separates failures scores about ``1 - failure rate``.

    Example:
        >>> round(aucpdt([[0.0, 5.0], [0.0, 1.0], [0.0, 0.0]], [True, False, False]), 6)
        0.333333
    """
    return pdt_curve(scores, failed).area
