"""Statistics over episodes: stratified bootstrap intervals, paired bootstrap differences and
binomial false-alarm rates (pure numpy).

Binding definitions: ``docs/method.md``, "Statistics over episodes".

- **Stratified episode bootstrap.** The test set is a union of suites, each of a fixed size
  by design. One replicate resamples every suite's episodes with replacement to the suite's
  own size (suites in the order given, one ``rng.integers(0, n_s, size=n_s)`` draw each, from
  one ``np.random.Generator`` seeded once) and pools them; the metric is computed on the
  pooled resample. A replicate on which the metric is undefined (NaN, e.g. a resample with
  only failures) is left out and counted. The interval is the percentile interval of the
  defined replicates (:func:`percentile_interval`).
- **Paired difference.** Both metrics are computed on the same resampled indices in every
  replicate, so what the two detectors share (which episodes were drawn) cancels; the
  difference is "significant" only when its interval excludes 0.
- **Alarm rates.** A count of alarmed episodes among ``n`` with its exact Clopper-Pearson
  interval (:func:`vlafail_rl.metrics.confidence.clopper_pearson`), and the false-alarm bound
  of an OR of conformal thresholds (:func:`or_false_alarm_bound`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from vlafail_rl.metrics.confidence import clopper_pearson

__all__ = [
    "BinomialRate",
    "BootstrapInterval",
    "PairedDifference",
    "alarm_rate",
    "bootstrap_ci",
    "bootstrap_replicates",
    "or_false_alarm_bound",
    "paired_bootstrap",
    "percentile_interval",
    "resample_indices",
]

MetricFn = Callable[[np.ndarray], float]
"""A metric of a set of episodes, given as an integer array of episode indices (with
repeats); NaN where the metric is undefined on them."""


@dataclass(frozen=True)
class BootstrapInterval:
    """A percentile bootstrap interval.

    Attributes:
        estimate: the metric on the episodes as observed (no resampling).
        low: lower end of the interval (NaN when no replicate was defined).
        high: upper end.
        confidence: the nominal coverage.
        num_resamples: replicates drawn.
        num_defined: replicates on which the metric was defined (finite).
    """

    estimate: float
    low: float
    high: float
    confidence: float
    num_resamples: int
    num_defined: int

    def to_dict(self) -> dict[str, float | int]:
        return {
            "estimate": self.estimate,
            "low": self.low,
            "high": self.high,
            "confidence": self.confidence,
            "num_resamples": self.num_resamples,
            "num_defined": self.num_defined,
        }


@dataclass(frozen=True)
class PairedDifference:
    """A paired bootstrap of ``metric_a - metric_b``.

    Attributes:
        estimate: the difference on the episodes as observed.
        mean: the mean difference over the defined replicates.
        low: lower end of the percentile interval of the replicate differences.
        high: upper end.
        fraction_positive: fraction of defined replicates with a difference > 0.
        p_value: two-sided bootstrap p-value,
            ``min(1, 2 min(#(d <= 0), #(d >= 0)) / num_defined)``.
        confidence, num_resamples, num_defined: as in :class:`BootstrapInterval`.
    """

    estimate: float
    mean: float
    low: float
    high: float
    fraction_positive: float
    p_value: float
    confidence: float
    num_resamples: int
    num_defined: int

    @property
    def significant(self) -> bool:
        """Whether the interval excludes 0 (and nothing else counts as significant)."""
        return bool(self.low > 0.0 or self.high < 0.0)

    def to_dict(self) -> dict[str, float | int | bool]:
        return {
            "estimate": self.estimate,
            "mean": self.mean,
            "low": self.low,
            "high": self.high,
            "fraction_positive": self.fraction_positive,
            "p_value": self.p_value,
            "significant": self.significant,
            "confidence": self.confidence,
            "num_resamples": self.num_resamples,
            "num_defined": self.num_defined,
        }


def _check_confidence(confidence: float) -> float:
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)):
        raise ValueError(f"confidence must be a number in (0, 1), got {confidence!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    return float(confidence)


def _check_resamples(n_resamples: int) -> int:
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, (int, np.integer)):
        raise ValueError(f"n_resamples must be an int >= 1, got {n_resamples!r}")
    if n_resamples < 1:
        raise ValueError(f"n_resamples must be >= 1, got {n_resamples!r}")
    return int(n_resamples)


def _groups(episodes_by_suite: Mapping[str, Sequence[int]]) -> list[np.ndarray]:
    """Validated per-suite episode index arrays, in the mapping's order."""
    if not episodes_by_suite:
        raise ValueError("episodes_by_suite names no suite: nothing to resample")
    out = []
    for suite, idx in episodes_by_suite.items():
        arr = np.asarray(idx)
        if arr.ndim != 1 or arr.size == 0:
            raise ValueError(f"suite {suite!r} has no episodes to resample (got shape {arr.shape})")
        if not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"suite {suite!r}: episode indices must be ints, got {arr.dtype}")
        out.append(arr.astype(np.int64))
    return out


def resample_indices(groups: Sequence[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """One stratified replicate: every group resampled with replacement to its own size,
    pooled in group order."""
    return np.concatenate([g[rng.integers(0, g.size, size=g.size)] for g in groups])


def bootstrap_replicates(
    metric_fns: Sequence[MetricFn],
    episodes_by_suite: Mapping[str, Sequence[int]],
    n_resamples: int = 1000,
    seed: int = 0,
) -> np.ndarray:
    """The metrics on ``n_resamples`` stratified replicates, all on the same draws.

    Returns:
        An array of shape ``(n_resamples, len(metric_fns))`` (NaN where undefined).
    """
    n_resamples = _check_resamples(n_resamples)
    groups = _groups(episodes_by_suite)
    rng = np.random.default_rng(seed)
    out = np.empty((n_resamples, len(metric_fns)), dtype=np.float64)
    for b in range(n_resamples):
        idx = resample_indices(groups, rng)
        for j, fn in enumerate(metric_fns):
            out[b, j] = float(fn(idx))
    return out


def percentile_interval(values: Any, confidence: float = 0.95) -> tuple[float, float]:
    """The percentile interval of bootstrap replicates (inverted empirical CDF).

    With the ``m`` sorted values ``v_(1) <= .. <= v_(m)`` and ``q = (1 - confidence) / 2``:
    ``low = v_(max(1, ceil(m q)))`` and ``high = v_(ceil(m (1 - q)))``, i.e. the smallest
    values whose empirical CDF reaches ``q`` and ``1 - q``. NaN values are ignored;
    ``(nan, nan)`` when none is left.

    Example:
        >>> percentile_interval([4.0, 1.0, 3.0, 2.0], confidence=0.5)
        (1.0, 3.0)
    """
    confidence = _check_confidence(confidence)
    v = np.sort(np.asarray(values, dtype=np.float64).reshape(-1))
    v = v[~np.isnan(v)]
    m = v.size
    if m == 0:
        return math.nan, math.nan
    q = (1.0 - confidence) / 2.0
    # the small tolerance keeps m q landing on an integer from being pushed up by rounding
    lo = max(1, math.ceil(m * q - 1e-9))
    hi = min(m, max(1, math.ceil(m * (1.0 - q) - 1e-9)))
    return float(v[lo - 1]), float(v[hi - 1])


def _all_indices(episodes_by_suite: Mapping[str, Sequence[int]]) -> np.ndarray:
    return np.concatenate(_groups(episodes_by_suite))


def bootstrap_ci(
    metric_fn: MetricFn,
    episodes_by_suite: Mapping[str, Sequence[int]],
    n_resamples: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> BootstrapInterval:
    """Stratified episode-bootstrap percentile interval of a metric.

    Args:
        metric_fn: the metric of a set of episodes given by their indices (NaN: undefined).
        episodes_by_suite: suite -> the indices of its episodes (each suite non-empty).
        n_resamples: replicates B (>= 1).
        confidence: the coverage, in (0, 1).
        seed: seeds the one ``np.random.Generator`` of all draws.

    Raises:
        ValueError: for an empty suite or mapping, ``n_resamples < 1`` or a bad confidence.

    Example:
        >>> ci = bootstrap_ci(lambda i: float(np.mean(np.array([0.0, 1.0])[i])), {"id": [0, 1]})
        >>> ci.estimate, ci.low, ci.high
        (0.5, 0.0, 1.0)
    """
    confidence = _check_confidence(confidence)
    reps = bootstrap_replicates([metric_fn], episodes_by_suite, n_resamples, seed)[:, 0]
    low, high = percentile_interval(reps, confidence)
    return BootstrapInterval(
        estimate=float(metric_fn(_all_indices(episodes_by_suite))),
        low=low,
        high=high,
        confidence=confidence,
        num_resamples=int(reps.size),
        num_defined=int(np.sum(~np.isnan(reps))),
    )


def paired_difference(
    replicates_a: np.ndarray,
    replicates_b: np.ndarray,
    estimate: float,
    confidence: float = 0.95,
) -> PairedDifference:
    """A :class:`PairedDifference` from the two metrics' replicates on the same draws (a
    replicate counts where both are defined)."""
    confidence = _check_confidence(confidence)
    a = np.asarray(replicates_a, dtype=np.float64)
    b = np.asarray(replicates_b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired replicates differ in shape: {a.shape} vs {b.shape}")
    d = (a - b)[~(np.isnan(a) | np.isnan(b))]
    low, high = percentile_interval(d, confidence)
    m = d.size
    return PairedDifference(
        estimate=float(estimate),
        mean=float(d.mean()) if m else math.nan,
        low=low,
        high=high,
        fraction_positive=float(np.mean(d > 0)) if m else math.nan,
        p_value=min(1.0, 2.0 * min(np.sum(d <= 0), np.sum(d >= 0)) / m) if m else math.nan,
        confidence=confidence,
        num_resamples=int(a.size),
        num_defined=int(m),
    )


def paired_bootstrap(
    metric_a: MetricFn,
    metric_b: MetricFn,
    episodes_by_suite: Mapping[str, Sequence[int]],
    n_resamples: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> PairedDifference:
    """Paired stratified bootstrap of ``metric_a - metric_b``: both on the same resampled
    episodes in every replicate.

    Raises:
        ValueError: as :func:`bootstrap_ci`.

    Example:
        >>> f = lambda i: float(np.mean(np.array([0.0, 1.0, 3.0])[i]))
        >>> d = paired_bootstrap(f, f, {"id": [0, 1, 2]}, n_resamples=50)
        >>> d.low, d.high, d.significant
        (0.0, 0.0, False)
    """
    confidence = _check_confidence(confidence)
    reps = bootstrap_replicates([metric_a, metric_b], episodes_by_suite, n_resamples, seed)
    full = _all_indices(episodes_by_suite)
    return paired_difference(
        reps[:, 0], reps[:, 1], float(metric_a(full)) - float(metric_b(full)), confidence
    )


@dataclass(frozen=True)
class BinomialRate:
    """``count`` of ``total`` episodes, with the exact Clopper-Pearson interval."""

    count: int
    total: int
    low: float
    high: float
    confidence: float

    @property
    def rate(self) -> float:
        return self.count / self.total

    def to_dict(self) -> dict[str, float | int]:
        return {
            "count": self.count,
            "total": self.total,
            "rate": self.rate,
            "low": self.low,
            "high": self.high,
            "confidence": self.confidence,
        }


def alarm_rate(alarmed: Any, confidence: float = 0.95) -> BinomialRate:
    """The fraction of episodes that raised an alarm, with its Clopper-Pearson interval.

    Args:
        alarmed: one boolean per episode.

    Raises:
        ValueError: with no episode, non-boolean values or a bad confidence.

    Example:
        >>> r = alarm_rate([False, True, False, False])
        >>> r.count, r.total, r.rate
        (1, 4, 0.25)
    """
    arr = np.asarray(alarmed)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"an alarm rate needs at least one episode, got shape {arr.shape}")
    if arr.dtype != np.bool_:
        if not np.isin(arr, (0, 1)).all():
            raise ValueError(f"alarmed must hold booleans, got dtype {arr.dtype}")
        arr = arr.astype(bool)
    count, total = int(arr.sum()), int(arr.size)
    low, high = clopper_pearson(count, total, confidence)
    return BinomialRate(count, total, low, high, _check_confidence(confidence))


def or_false_alarm_bound(
    alpha: float, members: int = 2, split: Literal["none", "bonferroni"] = "none"
) -> float:
    """The false-alarm bound of an OR of ``members`` conformal thresholds on successful
    in-distribution episodes (union bound): ``members * alpha`` with each member at
    ``alpha`` (``split="none"``, the paper's FAIL: ``2 alpha``), ``alpha`` with each member at
    ``alpha / members`` (``"bonferroni"``); capped at 1.

    Example:
        >>> or_false_alarm_bound(0.05), or_false_alarm_bound(0.05, split="bonferroni")
        (0.1, 0.05)
    """
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha!r}")
    if isinstance(members, bool) or not isinstance(members, int) or members < 1:
        raise ValueError(f"members must be a positive int, got {members!r}")
    if split == "none":
        return min(1.0, members * float(alpha))
    if split == "bonferroni":
        return float(alpha)
    raise ValueError(f"split must be 'none' or 'bonferroni', got {split!r}")
