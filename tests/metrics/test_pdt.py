"""AUCPDT and the PDT curve against a brute-force implementation of the spec's definition."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vlafail_rl.metrics import aucpdt, pdt_curve


def brute_force_pdt(scores, failed):
    """Literal transcription of docs/method.md, in exact rational arithmetic."""
    episodes = [list(map(float, e)) for e in scores]
    failed = [bool(f) for f in failed]
    n_failed = sum(failed)
    candidates = [*sorted({v for e in episodes for v in e}), math.inf]
    points = []
    for tau in candidates:
        detected_failed = detected = 0
        pdt_sum = Fraction(0)
        for ep, f in zip(episodes, failed, strict=True):
            first = next((k for k, v in enumerate(ep) if v >= tau), None)
            if first is not None:
                detected += 1
                detected_failed += f
            if f:
                pdt_sum += Fraction(first, len(ep)) if first is not None else Fraction(1)
        precision = Fraction(detected_failed, detected) if detected else Fraction(1)
        points.append((tau, precision, pdt_sum / n_failed))
    kept = []
    for tau, p, d in points:
        dominated = any((p2 >= p and d2 <= d) and (p2 > p or d2 < d) for _, p2, d2 in points)
        if not dominated:
            kept.append((tau, p, d))
    # Keep one of equal (P, PDT) points: the largest threshold.
    unique = {}
    for tau, p, d in kept:
        if (p, d) not in unique or tau > unique[(p, d)]:
            unique[(p, d)] = tau
    kept = sorted(((tau, p, d) for (p, d), tau in unique.items()), key=lambda x: x[0])
    area = sum((kept[k][1] - kept[k - 1][1]) * kept[k][2] for k in range(1, len(kept)))
    return kept, float(area)


def random_episodes(rng, n_episodes, max_len, n_values=None):
    episodes, failed = [], []
    for _ in range(n_episodes):
        length = int(rng.integers(1, max_len + 1))
        if n_values is None:
            ep = rng.normal(size=length)
        else:  # few distinct values: many ties within and across episodes
            ep = rng.integers(0, n_values, size=length).astype(float)
        episodes.append(ep)
        failed.append(bool(rng.random() < 0.4))
    failed[0], failed[1] = True, False
    return episodes, failed


@pytest.mark.parametrize("seed", range(40))
def test_matches_brute_force_on_random_data_with_ties(seed):
    rng = np.random.default_rng(seed)
    n_values = [None, 2, 3, 5][seed % 4]
    episodes, failed = random_episodes(rng, int(rng.integers(2, 14)), 7, n_values)
    if seed % 5 == 0:  # episodes of length 1 only
        episodes = [e[:1] for e in episodes]
    kept, area = brute_force_pdt(episodes, failed)
    curve = pdt_curve(episodes, failed)
    np.testing.assert_array_equal(curve.thresholds, [k[0] for k in kept])
    np.testing.assert_allclose(curve.precision, [float(k[1]) for k in kept], rtol=0, atol=1e-12)
    np.testing.assert_allclose(curve.pdt, [float(k[2]) for k in kept], rtol=0, atol=1e-12)
    assert aucpdt(episodes, failed) == pytest.approx(area, abs=1e-12)


def test_perfect_detector_scores_zero():
    # Failures spike at their first step, successes stay low.
    episodes = [[5.0, 5.0, 5.0], [4.0, 0.0], [0.0, 1.0, 0.5], [0.2]]
    failed = [True, True, False, False]
    assert aucpdt(episodes, failed) == 0.0


def test_uninformative_detector_scores_one_minus_failure_rate():
    # Constant scores: flagging anything flags everything at step 0 with P = failure rate.
    episodes = [np.zeros(5) for _ in range(10)]
    failed = [True] * 3 + [False] * 7
    curve = pdt_curve(episodes, failed)
    np.testing.assert_allclose(curve.precision, [0.3, 1.0])
    np.testing.assert_allclose(curve.pdt, [0.0, 1.0])
    assert aucpdt(episodes, failed) == pytest.approx(0.7)


def test_late_perfect_separation_closed_form():
    # Every failure is detected exactly (with no false alarm) at normalised time 0.5; at
    # lower thresholds everything is flagged at step 0.
    episodes = [[1.0, 1.0, 9.0, 9.0], [1.0, 9.0], [1.0, 1.0, 1.0, 1.0], [1.0, 1.0]]
    failed = [True, True, False, False]
    curve = pdt_curve(episodes, failed)
    np.testing.assert_allclose(curve.thresholds, [1.0, 9.0])
    np.testing.assert_allclose(curve.precision, [0.5, 1.0])
    np.testing.assert_allclose(curve.pdt, [0.0, 0.5])
    assert curve.area == pytest.approx(0.25)


def test_first_point_is_failure_rate_at_zero_pdt_when_kept():
    rng = np.random.default_rng(3)
    episodes, failed = random_episodes(rng, 50, 20)
    curve = pdt_curve(episodes, failed)
    assert curve.thresholds[-1] == np.inf or curve.precision[-1] == 1.0
    assert np.all(np.diff(curve.precision) > 0)
    assert np.all(np.diff(curve.pdt) > 0)
    assert curve.pdt[0] == 0.0 and curve.precision[0] == pytest.approx(np.mean(failed))


def test_accepts_numpy_torch_lists_and_2d_arrays():
    rng = np.random.default_rng(0)
    arr = rng.normal(size=(8, 6))
    failed = np.array([1, 0, 1, 0, 0, 1, 0, 0], dtype=bool)
    ref = aucpdt(list(arr), failed)
    assert aucpdt(arr, failed) == ref
    assert aucpdt(torch.from_numpy(arr), torch.from_numpy(failed)) == ref
    assert aucpdt([row.tolist() for row in arr], failed.tolist()) == ref
    assert aucpdt(list(arr.astype(np.float32)), [int(f) for f in failed]) == pytest.approx(
        ref, abs=1e-6
    )


episode_lists = st.integers(2, 9).flatmap(
    lambda n: st.tuples(
        st.lists(
            st.lists(st.integers(-4, 4).map(float), min_size=1, max_size=6),
            min_size=n,
            max_size=n,
        ),
        st.lists(st.booleans(), min_size=n, max_size=n).filter(lambda f: 0 < sum(f) < len(f)),
    )
)


@settings(max_examples=150, deadline=None)
@given(episode_lists, st.sampled_from(["exp", "cube", "affine", "sigmoid"]))
def test_invariant_under_strictly_monotone_transform(data, transform):
    episodes, failed = data
    fn = {
        "exp": np.exp,
        "cube": lambda x: x**3 + x,
        "affine": lambda x: 3.0 * x - 7.0,
        "sigmoid": lambda x: 1.0 / (1.0 + np.exp(-x)),
    }[transform]
    transformed = [fn(np.asarray(e)) for e in episodes]
    assert aucpdt(transformed, failed) == pytest.approx(aucpdt(episodes, failed), abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(episode_lists)
def test_hypothesis_matches_brute_force(data):
    episodes, failed = data
    assert aucpdt(episodes, failed) == pytest.approx(
        brute_force_pdt(episodes, failed)[1], abs=1e-12
    )


@pytest.mark.parametrize(
    ("scores", "failed", "match"),
    [
        ([[0.1, np.nan]], [True], "non-finite"),
        ([[0.1], [np.inf]], [True, False], "non-finite"),
        ([[0.1], []], [True, False], "empty"),
        ([], [], "no episode"),
        ([[0.1], [0.2]], [True, True], "without successful"),
        ([[0.1], [0.2]], [False, False], "without failures"),
        ([[0.1], [0.2]], [True], "1 labels but there are 2"),
        ([[[0.1, 0.2]], [0.2]], [True, False], "one-dimensional"),
        ([[0.1], [0.2]], [2, 0], "booleans"),
        ("abc", [True], "sequence"),
    ],
)
def test_bad_input_raises_clear_value_error(scores, failed, match):
    with pytest.raises(ValueError, match=match):
        aucpdt(scores, failed)
