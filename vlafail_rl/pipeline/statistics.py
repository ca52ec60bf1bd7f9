"""Statistics over the test episodes of one protocol reading (``docs/method.md``,
"Statistics over episodes"): the episode-bootstrap interval of every detector's AUCPR and
AUCPDT, the paired FAIL - LLMD difference, FAIL's false-alarm rate on the successful ID test
episodes against its bound, and the alarm rate of each OOD suite's successful ("benign")
episodes.

Every seed of a run scores the same rollouts (only LLMD's ``a0*`` and the baselines' sampling
change), so the episodes, their labels and suites are the same across seeds: a bootstrap
replicate draws one set of episode indices and computes each metric as the mean over seeds
on those episodes, i.e. the quantity the seed-mean column of the report shows. Thresholded
alarm rates are given per seed (each seed has its own LLMD threshold).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from vlafail_rl.metrics.bootstrap import (
    alarm_rate,
    bootstrap_replicates,
    or_false_alarm_bound,
    paired_difference,
    percentile_interval,
)
from vlafail_rl.metrics.pdt import curve_of_validated
from vlafail_rl.metrics.pr import curve_of_maxima, episode_maxima
from vlafail_rl.pipeline.readings import ProtocolView

__all__ = ["ID_SUITE", "alarms", "episode_statistics"]

ID_SUITE = "id"
"""The in-distribution suite: its successful test episodes are the exchangeable ones the
conformal bound speaks about."""

METRICS = ("aucpr", "aucpdt")


class _SeedMeanMetrics:
    """Every detector's AUCPR and AUCPDT on a set of episode indices, averaged over seeds;
    computed once per index array (the bootstrap calls one function per metric with the
    same array)."""

    def __init__(self, views: Sequence[ProtocolView], detectors: Sequence[str]) -> None:
        from vlafail_rl._validation import as_episode_scores
        from vlafail_rl.metrics.pr import episode_maxima

        self.views = views
        self.detectors = list(detectors)
        self.failed = views[0].failed
        # validated once: every replicate evaluates subsets of these arrays
        self.scores = [{d: as_episode_scores(v.test[d], d) for d in detectors} for v in views]
        self.maxima = [{d: episode_maxima(s[d]) for d in detectors} for s in self.scores]
        self._last: np.ndarray | None = None
        self._values: dict[tuple[str, str], float] = {}

    def values(self, idx: np.ndarray) -> dict[tuple[str, str], float]:
        if self._last is idx:
            return self._values
        from vlafail_rl.detectors import fail_scores

        f = self.failed[idx]
        out: dict[tuple[str, str], list[float]] = {
            (d, m): [] for d in [*self.detectors, "fail"] for m in METRICS
        }
        if f.any() and not f.all():
            for scores, maxima in zip(self.scores, self.maxima, strict=True):
                test = {d: [scores[d][j] for j in idx] for d in self.detectors}
                test["fail"] = fail_scores(test)
                top = {d: maxima[d][idx] for d in self.detectors}
                top["fail"] = episode_maxima(test["fail"])
                for d, m in out:
                    if m == "aucpr":
                        out[(d, m)].append(curve_of_maxima(top[d], f).average_precision)
                    else:
                        out[(d, m)].append(curve_of_validated(test[d], f).area)
        self._last = idx
        self._values = {k: float(np.mean(v)) if v else math.nan for k, v in out.items()}
        return self._values

    def fn(self, key: tuple[str, str]) -> Any:
        return lambda idx: self.values(idx)[key]


def alarms(
    view: ProtocolView, thresholds: Mapping[str, float], members: Sequence[str]
) -> dict[str, np.ndarray]:
    """Per member and ``"fail"`` (their OR): whether each test episode raises an alarm at
    ``thresholds`` (a score strictly above; an infinite threshold never alarms)."""
    from vlafail_rl.metrics.summary import fail_alarm_indicator
    from vlafail_rl.metrics.thresholded import first_alarm_steps

    taus = [math.inf if thresholds[m] is None else float(thresholds[m]) for m in members]
    out = {m: first_alarm_steps(view.test[m], t) >= 0 for m, t in zip(members, taus, strict=True)}
    indicator = fail_alarm_indicator([view.test[m] for m in members], taus)
    out["fail"] = first_alarm_steps(indicator, 0.5) >= 0
    return out


def _rate(alarmed: np.ndarray, confidence: float, bound: float | None = None) -> dict[str, Any]:
    r = alarm_rate(alarmed, confidence).to_dict()
    if bound is not None:
        r["bound"] = bound
        r["within_bound"] = bool(r["rate"] <= bound)
        r["exceeds_bound"] = bool(r["low"] > bound)  # even the interval's low end is above
    return r


def episode_statistics(
    views: Sequence[ProtocolView],
    thresholds: Sequence[Mapping[str, float]],
    detectors: Sequence[str],
    members: Sequence[str],
    alpha: float,
    n_resamples: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """The episode statistics of one protocol reading.

    Args:
        views: the reading under each seed (same episodes and labels).
        thresholds: per seed, detector -> calibrated threshold (the main calibration size).
        detectors: the scored detectors (FAIL, ``"fail"``, is added as their rank fusion).
        members: FAIL's members (its calibrated alarm is their OR).
        alpha: the conformal level every member was calibrated at (no split).
        n_resamples, confidence, seed: of the bootstrap.

    Returns:
        ``{"settings", "bootstrap": {detector: {metric: interval}}, "paired":
        {"fail-llmd": {metric: difference}}, "false_alarm": {...}, "benign_ood": {suite:
        {"successes", "detectors": {detector: [rate per seed]}}}}`` (plain JSON values).

    Raises:
        ValueError: when the views disagree on the episodes' labels or suites.
    """
    first = views[0]
    for v in views[1:]:
        if not np.array_equal(v.failed, first.failed) or v.suites != first.suites:
            raise ValueError(
                "the seeds' readings disagree on the test episodes' labels or suites; the "
                "episode statistics need every seed to score the same rollouts"
            )
    suites: dict[str, list[int]] = {}
    for i, s in enumerate(first.suites):
        suites.setdefault(s, []).append(i)
    metrics = _SeedMeanMetrics(views, detectors)
    keys = list(metrics.values(np.arange(first.failed.size)).keys())
    full = dict(metrics.values(np.arange(first.failed.size)))
    reps = bootstrap_replicates([metrics.fn(k) for k in keys], suites, n_resamples, seed)
    col = {k: reps[:, j] for j, k in enumerate(keys)}
    boot: dict[str, dict[str, Any]] = {}
    for d, m in keys:
        low, high = percentile_interval(col[(d, m)], confidence)
        boot.setdefault(d, {})[m] = {
            "estimate": full[(d, m)],
            "low": low,
            "high": high,
            "num_defined": int(np.sum(~np.isnan(col[(d, m)]))),
        }
    paired = {}
    if "llmd" in detectors:
        paired["fail-llmd"] = {
            m: paired_difference(
                col[("fail", m)], col[("llmd", m)], full[("fail", m)] - full[("llmd", m)],
                confidence,
            ).to_dict()
            for m in METRICS
        }  # fmt: skip
    bound = or_false_alarm_bound(alpha, len(members), "none")
    per_seed = [alarms(v, t, members) for v, t in zip(views, thresholds, strict=True)]
    suite_arr = np.array(first.suites)
    id_ok = (suite_arr == ID_SUITE) & ~first.failed
    false_alarm: dict[str, Any] = {
        "alpha": alpha,
        "members": list(members),
        "split": "none",
        "bound": bound,
        "successes": int(id_ok.sum()),
        "seeds": [_rate(a["fail"][id_ok], confidence, bound) for a in per_seed]
        if id_ok.any()
        else [],
        "member_seeds": {
            m: [_rate(a[m][id_ok], confidence, alpha) for a in per_seed] if id_ok.any() else []
            for m in members
        },
    }
    benign: dict[str, Any] = {}
    for suite in suites:
        if suite == ID_SUITE:
            continue
        ok = (suite_arr == suite) & ~first.failed
        benign[suite] = {
            "successes": int(ok.sum()),
            "detectors": {
                d: [_rate(a[d][ok], confidence) for a in per_seed] if ok.any() else []
                for d in [*members, "fail"]
            },
        }
    return {
        "settings": {
            "n_resamples": n_resamples,
            "confidence": confidence,
            "seed": seed,
            "strata": "suite",
            "seeds_averaged": len(views),
        },
        "bootstrap": boot,
        "paired": paired,
        "false_alarm": false_alarm,
        "benign_ood": benign,
    }
