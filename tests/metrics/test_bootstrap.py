"""Episode bootstrap, paired differences, Clopper-Pearson and the OR false-alarm bound, each
against a brute-force transcription of docs/method.md or a closed form."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import numpy as np
import pytest

from vlafail_rl.metrics import aucpdt
from vlafail_rl.metrics.bootstrap import (
    alarm_rate,
    bootstrap_ci,
    bootstrap_replicates,
    or_false_alarm_bound,
    paired_bootstrap,
    percentile_interval,
)
from vlafail_rl.metrics.confidence import beta_quantile, clopper_pearson


def _brute_percentile(values, confidence):
    """Smallest value whose empirical CDF reaches q, resp. 1 - q (exact fractions)."""
    v = sorted(values)
    q = (1 - Fraction(repr(confidence))) / 2
    m = len(v)

    def first_reaching(level):
        return next(x for x in v if Fraction(sum(1 for y in v if y <= x), m) >= level)

    return first_reaching(q), first_reaching(1 - q)


def _brute_bootstrap(metric, suites, n_resamples, confidence, seed):
    """A plain loop: per replicate, per suite in order, one draw of n_s indices."""
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(n_resamples):
        drawn = []
        for idx in suites.values():
            picks = rng.integers(0, len(idx), size=len(idx))
            for p in picks:
                drawn.append(idx[p])
        v = metric(np.array(drawn))
        if not math.isnan(v):
            values.append(v)
    return _brute_percentile(values, confidence)


def test_bootstrap_ci_equals_a_plain_resample_loop_with_the_same_draws():
    x = np.array([0.3, 1.7, -0.2, 4.0, 2.5, 0.9, 3.3])

    def metric(i):
        return float(np.mean(x[i]) - 0.1 * np.max(x[i]))

    suites = {"id": [0, 1, 2], "heavy": [3, 4], "layout": [5, 6]}
    ci = bootstrap_ci(metric, suites, n_resamples=200, confidence=0.9, seed=7)
    assert (ci.low, ci.high) == _brute_bootstrap(metric, suites, 200, 0.9, 7)
    assert ci.estimate == metric(np.arange(7))
    assert (ci.num_resamples, ci.num_defined) == (200, 200)
    again = bootstrap_ci(metric, suites, n_resamples=200, confidence=0.9, seed=7)
    assert again == ci
    other = bootstrap_ci(metric, suites, n_resamples=200, confidence=0.9, seed=8)
    assert (other.low, other.high) != (ci.low, ci.high)


def test_bootstrap_of_aucpdt_matches_the_loop_and_leaves_undefined_replicates_out():
    rng = np.random.default_rng(0)
    scores = [rng.normal(size=int(rng.integers(2, 6))) for _ in range(8)]
    failed = np.array([1, 0, 0, 1, 0, 1, 0, 0], dtype=bool)

    def metric(i):
        f = failed[i]
        if f.all() or not f.any():
            return math.nan
        return aucpdt([scores[j] for j in i], f)

    suites = {"id": [0, 1, 2], "ood": [3, 4, 5, 6, 7]}
    ci = bootstrap_ci(metric, suites, n_resamples=300, seed=3)
    assert (ci.low, ci.high) == _brute_bootstrap(metric, suites, 300, 0.95, 3)
    reps = bootstrap_replicates([metric], suites, 300, seed=3)[:, 0]
    assert ci.num_defined == int(np.sum(~np.isnan(reps))) and ci.num_defined < 300


def test_percentile_interval_against_exhaustive_enumeration_of_three_episodes():
    """All 27 resamples of 3 episodes are equally likely: the exact bootstrap distribution.
    With many replicates the Monte Carlo interval lands on its exact percentiles (the CDF
    steps are chosen well away from the levels, so a correct sampler cannot miss them)."""
    x = np.array([0.0, 1.0, 5.0])
    exact = [float(np.mean(x[list(t)])) for t in itertools.product(range(3), repeat=3)]
    conf = 0.6  # levels 0.2 and 0.8
    values = sorted(set(exact))
    cdf = {v: Fraction(sum(e <= v for e in exact), 27) for v in values}
    assert all(abs(float(c) - lv) > 0.02 for c in cdf.values() for lv in (0.2, 0.8))
    want = _brute_percentile(exact, conf)
    assert percentile_interval(exact, conf) == want
    ci = bootstrap_ci(lambda i: float(np.mean(x[i])), {"id": [0, 1, 2]}, 20000, conf, seed=1)
    assert (ci.low, ci.high) == want
    # closed form: sums of three draws; F(mean 1/3) = 4/27 < 0.2 <= F(2/3) = 7/27 and
    # F(7/3) = 20/27 < 0.8 <= F(10/3) = 23/27
    assert want == (2.0 / 3.0, 10.0 / 3.0)


def test_percentile_interval_closed_forms():
    assert percentile_interval(np.arange(1.0, 101.0), 0.9) == (5.0, 95.0)
    assert percentile_interval([2.0], 0.95) == (2.0, 2.0)
    assert percentile_interval([1.0, math.nan, 3.0], 0.5) == (1.0, 3.0)
    assert all(math.isnan(v) for v in percentile_interval([math.nan], 0.9))


def test_stratification_keeps_every_suite_at_its_size():
    suites = {"id": [0, 1, 2, 3], "heavy": [10, 11], "dim": [20, 21, 22]}
    seen = []

    def record(i):
        seen.append(i.copy())
        return 0.0

    bootstrap_replicates([record], suites, n_resamples=50, seed=0)
    assert len(seen) == 50
    for i in seen:
        assert i.size == 9
        assert np.isin(i[:4], suites["id"]).all()
        assert np.isin(i[4:6], suites["heavy"]).all()
        assert np.isin(i[6:], suites["dim"]).all()
    assert any(len(set(i[:4])) < 4 for i in seen)  # with replacement


def test_paired_difference_of_a_detector_with_itself_is_exactly_zero():
    rng = np.random.default_rng(1)
    scores = [rng.normal(size=4) for _ in range(10)]
    failed = np.array([1, 0] * 5, dtype=bool)

    def metric(i):
        f = failed[i]
        return math.nan if f.all() or not f.any() else aucpdt([scores[j] for j in i], f)

    d = paired_bootstrap(metric, metric, {"id": list(range(10))}, n_resamples=200, seed=0)
    assert (d.estimate, d.mean, d.low, d.high) == (0.0, 0.0, 0.0, 0.0)
    assert d.fraction_positive == 0.0 and d.p_value == 1.0 and not d.significant


def test_paired_difference_uses_the_same_draws_for_both_metrics():
    x = np.array([0.0, 1.0, 2.0, 3.0, 4.0])

    def a(i):
        return float(np.sum(x[i])) + 1.0  # integer sums: exact in floating point

    def b(i):
        return float(np.sum(x[i]))

    d = paired_bootstrap(a, b, {"id": [0, 1, 2, 3, 4]}, n_resamples=100, seed=0)
    # paired: the shared mean cancels in every replicate, the difference is exactly 1
    assert (d.low, d.high, d.mean, d.estimate) == (1.0, 1.0, 1.0, 1.0)
    assert d.significant and d.fraction_positive == 1.0 and d.p_value == 0.0
    reps = bootstrap_replicates([a, b], {"id": [0, 1, 2, 3, 4]}, 100, seed=0)
    brute = sorted(reps[:, 0] - reps[:, 1])
    assert d.fraction_positive == sum(v > 0 for v in brute) / 100


def test_paired_difference_p_value_and_significance_brute_force():
    rng = np.random.default_rng(5)
    x, y = rng.normal(size=12), rng.normal(size=12) + 0.2

    def a(i):
        return float(np.mean(x[i]))

    def b(i):
        return float(np.mean(y[i]))

    suites = {"s1": list(range(6)), "s2": list(range(6, 12))}
    d = paired_bootstrap(a, b, suites, n_resamples=400, confidence=0.9, seed=2)
    reps = bootstrap_replicates([a, b], suites, 400, seed=2)
    diff = list(reps[:, 0] - reps[:, 1])
    assert (d.low, d.high) == _brute_percentile(diff, 0.9)
    le, ge = sum(v <= 0 for v in diff), sum(v >= 0 for v in diff)
    assert d.p_value == min(1.0, 2 * min(le, ge) / 400)
    assert d.significant == (d.low > 0 or d.high < 0)
    assert d.mean == pytest.approx(sum(diff) / 400, abs=1e-15)


@pytest.mark.parametrize("n", [1, 2, 5, 20, 137])
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_clopper_pearson_closed_forms_at_zero_and_all(n, confidence):
    a = 1 - confidence
    low, high = clopper_pearson(0, n, confidence)
    assert low == 0.0 and high == pytest.approx(1 - (a / 2) ** (1 / n), abs=1e-13)
    low, high = clopper_pearson(n, n, confidence)
    assert high == 1.0 and low == pytest.approx((a / 2) ** (1 / n), abs=1e-13)


def _binom_tail_ge(x, n, p):
    return sum(math.comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(x, n + 1))


@pytest.mark.parametrize("x,n", [(1, 10), (3, 10), (7, 20), (12, 50), (49, 50), (5, 137)])
def test_clopper_pearson_ends_solve_the_binomial_tail_equations(x, n):
    """Brute force from the definition: P(X >= x | low) = a/2 and P(X <= x | high) = a/2,
    and each end is the extreme rate not rejected (a step beyond is rejected)."""
    low, high = clopper_pearson(x, n, 0.95)
    assert _binom_tail_ge(x, n, low) == pytest.approx(0.025, abs=1e-10)
    assert 1 - _binom_tail_ge(x + 1, n, high) == pytest.approx(0.025, abs=1e-10)
    assert _binom_tail_ge(x, n, low - 1e-4) < 0.025 < _binom_tail_ge(x, n, low + 1e-4)
    assert 0 < low < x / n < high < 1


def test_clopper_pearson_matches_published_values():
    # R: binom.test(3, 10)$conf.int
    low, high = clopper_pearson(3, 10)
    assert low == pytest.approx(0.06673951, abs=1e-8)
    assert high == pytest.approx(0.65245285, abs=1e-8)


def test_beta_quantile_inverts_closed_form_cdfs():
    # Beta(a, 1): CDF x^a; Beta(1, b): CDF 1 - (1 - x)^b
    for p in (0.01, 0.3, 0.9):
        assert beta_quantile(p, 3.0, 1.0) == pytest.approx(p ** (1 / 3), abs=1e-14)
        assert beta_quantile(p, 1.0, 4.0) == pytest.approx(1 - (1 - p) ** 0.25, abs=1e-14)
    assert beta_quantile(0.0, 2.0, 2.0) == 0.0 and beta_quantile(1.0, 2.0, 2.0) == 1.0


def test_alarm_rate_counts_and_interval():
    r = alarm_rate(np.array([True, False, False, True, False]))
    assert (r.count, r.total, r.rate) == (2, 5, 0.4)
    assert (r.low, r.high) == clopper_pearson(2, 5)
    assert alarm_rate([0, 1, 1]).count == 2


def test_or_false_alarm_bound():
    assert or_false_alarm_bound(0.05) == pytest.approx(0.1)
    assert or_false_alarm_bound(0.05, members=3) == pytest.approx(0.15)
    assert or_false_alarm_bound(0.05, split="bonferroni") == 0.05
    assert or_false_alarm_bound(0.6) == 1.0


@pytest.mark.parametrize(
    "call,quoted",
    [
        (lambda: bootstrap_ci(np.mean, {"id": []}), "'id'"),
        (lambda: bootstrap_ci(np.mean, {}), "no suite"),
        (lambda: bootstrap_ci(np.mean, {"id": [0]}, confidence=1.0), "1.0"),
        (lambda: bootstrap_ci(np.mean, {"id": [0]}, confidence=0.0), "0.0"),
        (lambda: bootstrap_ci(np.mean, {"id": [0]}, n_resamples=0), "0"),
        (lambda: paired_bootstrap(np.mean, np.mean, {"id": [0]}, n_resamples=-3), "-3"),
        (lambda: bootstrap_ci(np.mean, {"id": [0.5]}), "float64"),
        (lambda: clopper_pearson(0, 0), "total=0"),
        (lambda: clopper_pearson(4, 3), "4"),
        (lambda: clopper_pearson(1, 3, confidence=1.5), "1.5"),
        (lambda: alarm_rate([]), "(0,)"),
        (lambda: alarm_rate([0, 2]), "int"),
        (lambda: or_false_alarm_bound(1.2), "1.2"),
        (lambda: or_false_alarm_bound(0.05, split="holm"), "'holm'"),
        (lambda: beta_quantile(1.2, 1.0, 1.0), "1.2"),
    ],
)
def test_bad_inputs_give_one_line_errors_quoting_the_value(call, quoted):
    with pytest.raises(ValueError) as err:
        call()
    msg = str(err.value)
    assert quoted in msg and "\n" not in msg
