"""Confidence intervals over seeds (Student's t), without SciPy.

``mean +- t_{(1+c)/2, S-1} * sd / sqrt(S)`` with the sample standard deviation (ddof = 1), as
``docs/method.md`` fixes it. The t quantile comes from the regularised incomplete beta
function (Lentz's continued fraction) inverted by bisection, accurate to ~1e-12. The same
function, inverted directly (:func:`beta_quantile`), gives the exact (Clopper-Pearson)
binomial interval of a rate, :func:`clopper_pearson`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlafail_rl._validation import to_numpy_1d

__all__ = [
    "ConfidenceInterval",
    "beta_quantile",
    "clopper_pearson",
    "seed_confidence_interval",
    "student_t_quantile",
]


def _betacf(a: float, b: float, x: float) -> float:
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = (
        math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    )
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def _t_cdf(t: float, df: float) -> float:
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t >= 0 else tail


def student_t_quantile(p: float, df: float) -> float:
    """Quantile of Student's t distribution with ``df`` degrees of freedom.

    Example:
        >>> round(student_t_quantile(0.975, 2), 4)
        4.3027
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must lie in (0, 1), got {p!r}")
    if not df > 0:
        raise ValueError(f"df must be positive, got {df!r}")
    if p < 0.5:
        return -student_t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while _t_cdf(hi, df) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-13 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def beta_quantile(p: float, a: float, b: float) -> float:
    """Quantile of the Beta(``a``, ``b``) distribution: the ``x`` in [0, 1] with
    ``I_x(a, b) = p``, by bisection on the regularised incomplete beta (to ~1e-15).

    Example:
        >>> round(beta_quantile(0.5, 1.0, 1.0), 12), round(beta_quantile(0.25, 2.0, 1.0), 12)
        (0.5, 0.5)
    """
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"p must lie in [0, 1], got {p!r}")
    if not (a > 0 and b > 0):
        raise ValueError(f"beta parameters must be positive, got a={a!r}, b={b!r}")
    if p in (0.0, 1.0):
        return float(p)
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _betainc(a, b, mid) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-16:
            break
    return 0.5 * (lo + hi)


def clopper_pearson(count: int, total: int, confidence: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper-Pearson) interval of a binomial rate, ``count`` of ``total``.

    With ``a = 1 - confidence``: the lower end is the ``a/2`` quantile of
    Beta(count, total - count + 1) (0 when ``count = 0``), the upper end the ``1 - a/2``
    quantile of Beta(count + 1, total - count) (1 when ``count = total``). Equivalently, the
    lower end is the rate at which seeing ``count`` or more has probability ``a/2``, the upper
    end the rate at which seeing ``count`` or fewer has probability ``a/2``.

    Raises:
        ValueError: for ``total < 1``, a count outside ``[0, total]`` or a bad ``confidence``.

    Example:
        >>> low, high = clopper_pearson(0, 10)
        >>> low, round(high, 4)
        (0.0, 0.3085)
    """
    for name, v in (("count", count), ("total", total)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name} must be an int, got {v!r}")
    if total < 1:
        raise ValueError(f"a binomial interval needs at least 1 trial, got total={total!r}")
    if not 0 <= count <= total:
        raise ValueError(f"count must lie in [0, total={total}], got {count!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    a = 1.0 - confidence
    low = 0.0 if count == 0 else beta_quantile(a / 2.0, count, total - count + 1)
    high = 1.0 if count == total else beta_quantile(1.0 - a / 2.0, count + 1, total - count)
    return low, high


@dataclass(frozen=True)
class ConfidenceInterval:
    """``mean +- half_width`` over ``num_seeds`` seeds."""

    mean: float
    half_width: float
    num_seeds: int

    @property
    def low(self) -> float:
        return self.mean - self.half_width

    @property
    def high(self) -> float:
        return self.mean + self.half_width


def seed_confidence_interval(values: Any, confidence: float = 0.95) -> ConfidenceInterval:
    """Student-t confidence interval of a metric measured over seeds.

    Args:
        values: one metric value per seed (at least two).
        confidence: the coverage, 0.95 by default.

    Raises:
        ValueError: with fewer than two values, non-finite values or a bad ``confidence``.

    Example:
        >>> ci = seed_confidence_interval([0.5, 0.5, 0.5])
        >>> ci.mean, ci.half_width
        (0.5, 0.0)
    """
    arr = to_numpy_1d(values, "values")
    if arr.size < 2:
        raise ValueError(
            f"a confidence interval over seeds needs at least 2 values, got {arr.size}"
        )
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    sd = float(np.std(arr, ddof=1))
    t = student_t_quantile(0.5 + confidence / 2.0, arr.size - 1)
    return ConfidenceInterval(float(arr.mean()), t * sd / math.sqrt(arr.size), int(arr.size))
