"""Conformal thresholds against the definition, the coverage guarantee, and the JSON file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from vlafail_rl.calibration import (
    ThresholdSet,
    calibrate,
    conformal_rank,
    conformal_threshold,
    min_calibration_size,
)


def brute_force_threshold(episodes, alpha):
    maxima = sorted(max(e) for e in episodes)
    n = len(maxima)
    # k* = ceil((n + 1)(1 - alpha)), computed without floating point.
    from fractions import Fraction

    k = math.ceil((n + 1) * (1 - Fraction(str(alpha))))
    return math.inf if k > n else maxima[k - 1]


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2, 0.5, 0.01])
@pytest.mark.parametrize("n", [1, 5, 19, 20, 39, 100])
def test_matches_definition(n, alpha):
    rng = np.random.default_rng(n)
    episodes = [rng.normal(size=rng.integers(1, 10)) for _ in range(n)]
    assert conformal_threshold(episodes, alpha) == brute_force_threshold(episodes, alpha)


def test_rank_is_exact_on_integer_boundaries():
    # (19 + 1)(1 - 0.05) = 19 exactly: k* = 19, not 20.
    assert conformal_rank(19, 0.05) == 19
    assert conformal_rank(20, 0.05) == 20
    assert conformal_rank(9, 0.1) == 9
    assert conformal_threshold([[float(i)] for i in range(19)], 0.05) == 18.0


def test_too_few_episodes_give_infinite_threshold():
    assert conformal_threshold([[1.0], [2.0], [3.0]], 0.05) == math.inf


def test_false_alarm_rate_is_controlled_on_exchangeable_data():
    # Marginal coverage: over many draws, a fresh successful episode exceeds tau with
    # probability <= alpha (and close to it).
    rng = np.random.default_rng(0)
    alpha, n, trials = 0.1, 30, 4000
    alarms = 0
    for _ in range(trials):
        maxima = rng.normal(size=n + 1)
        tau = conformal_threshold([[m] for m in maxima[:n]], alpha)
        alarms += maxima[n] > tau
    rate = alarms / trials
    assert rate <= alpha + 3 * math.sqrt(alpha * (1 - alpha) / trials)
    assert rate >= alpha - 0.05


def test_bonferroni_controls_the_or_rule():
    rng = np.random.default_rng(1)
    alpha, n, trials = 0.1, 40, 3000
    rates = {}
    for split in ("none", "bonferroni"):
        alarms = 0
        for _ in range(trials):
            llmd, acc = rng.normal(size=(2, n + 1))  # independent detectors: worst case
            ts = calibrate(
                {"llmd": [[v] for v in llmd[:n]], "acc": [[v] for v in acc[:n]]},
                alpha,
                alpha_split=split,
            )
            alarms += (llmd[n] > ts["llmd"]) or (acc[n] > ts["acc"])
        rates[split] = alarms / trials
    assert rates["bonferroni"] <= alpha + 0.02
    assert rates["none"] > alpha + 0.03  # the paper's choice can exceed alpha


def test_thresholds_file_round_trip(tmp_path):
    ts = calibrate(
        {"llmd": [[1.0, 2.0], [3.0]], "acc": [[0.1], [0.2]], "ace": [[5.0], [6.0]]},
        alpha=0.5,
        alpha_split="bonferroni",
    )
    assert ts.detectors["llmd"].alpha == 0.25 and ts.detectors["ace"].alpha == 0.5
    with pytest.raises(ValueError, match="needs at least 3 successful ones"):
        ts.save(tmp_path / "thresholds.json")  # an infinite threshold never alarms
    assert not (tmp_path / "thresholds.json").exists()
    path = ts.save(tmp_path / "thresholds.json", allow_infinite=True)
    doc = json.loads(path.read_text())
    assert doc["alpha"] == 0.5 and doc["n"] == 2 and doc["version"] == 1
    assert doc["fail"]["members"] == ["acc", "llmd"]  # the registry's FAIL members, in table order
    assert doc["detectors"]["llmd"]["threshold"] is None  # k* = 3 > n = 2: inf
    with pytest.raises(ValueError, match="is infinite, so it never alarms: 2 calibration"):
        ThresholdSet.load(path)
    loaded = ThresholdSet.load(path, require=["llmd", "acc"], allow_infinite=True)
    assert loaded["llmd"] == math.inf and loaded["ace"] == ts["ace"]
    assert loaded.alpha_split == "bonferroni"


def test_thresholds_file_errors(tmp_path):
    ts = calibrate({"llmd": [[1.0]], "acc": [[0.1]]}, alpha=0.5)
    path = ts.save(tmp_path / "t.json")
    with pytest.raises(ValueError, match=r"no threshold for \['stac'\]"):
        ThresholdSet.load(path, require=["stac"])
    with pytest.raises(KeyError, match="calibrated"):
        ts["stac"]
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        ThresholdSet.load(bad)
    bad.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a vlafail thresholds file"):
        ThresholdSet.load(bad)
    with pytest.raises(FileNotFoundError):
        ThresholdSet.load(tmp_path / "missing.json")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"alpha": 0.0}, r"\(0, 1\)"),
        ({"alpha": 1.0}, r"\(0, 1\)"),
        ({"alpha_split": "holm"}, "alpha_split"),
        ({"fail_members": ("llmd", "stac")}, r"\['stac'\]"),
    ],
)
def test_calibrate_validates(kwargs, match):
    with pytest.raises(ValueError, match=match):
        calibrate({"llmd": [[1.0]], "acc": [[0.1]]}, **kwargs)


def test_calibrate_rejects_unequal_episode_sets_and_nan():
    with pytest.raises(ValueError, match="different numbers of episodes"):
        calibrate({"llmd": [[1.0]], "acc": [[0.1], [0.2]]})
    with pytest.raises(ValueError, match="non-finite"):
        conformal_threshold([[1.0, math.nan]])


def test_min_calibration_size_matches_the_brute_force_rank():
    for alpha in (0.01, 0.05, 0.1, 0.2, 0.25, 0.3, 0.5, 0.9):
        brute = next(n for n in range(1, 10_000) if conformal_rank(n, alpha) <= n)
        assert min_calibration_size(alpha) == brute, alpha
    assert min_calibration_size(0.05) == 19


@pytest.mark.parametrize(
    ("value", "match"),
    [("NaN", "is NaN"), ("-1.5", "is negative"), ("1e999", "not a finite number")],
)
def test_thresholds_file_with_a_non_finite_or_negative_value_is_refused(tmp_path, value, match):
    path = calibrate({"llmd": [[1.0]], "acc": [[0.1]]}, alpha=0.5).save(tmp_path / "t.json")
    text = path.read_text().replace('"threshold": 1.0', f'"threshold": {value}')
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as err:
        ThresholdSet.load(path)
    assert str(path) in str(err.value)


def test_an_infinite_threshold_with_enough_episodes_is_called_inconsistent_not_too_few(tmp_path):
    """The message never contradicts itself: 20 episodes are enough at alpha 0.05, so a null
    threshold with n = 20 is an inconsistent file, not 'too few episodes'."""
    cal = [[float(i)] for i in range(20)]
    path = calibrate({"llmd": cal, "acc": cal}, alpha=0.05).save(tmp_path / "t.json")
    doc = json.loads(path.read_text())
    doc["detectors"]["llmd"]["threshold"] = None
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="inconsistent") as err:
        ThresholdSet.load(path)
    assert "needs at least" not in str(err.value) and str(path) in str(err.value)


def test_thresholds_bound_to_other_statistics_or_acc_settings_are_refused(tmp_path):
    ts = calibrate({"llmd": [[1.0]], "acc": [[0.1]]}, alpha=0.5)
    bound = {"checkpoint": "aa11", "llmd_stats": "bb22", "acc": {"v_min": 0.001, "ema": 0.9}}
    ts = ThresholdSet(ts.detectors, ts.alpha, fail_members=ts.fail_members, bound_to=bound)
    path = ts.save(tmp_path / "t.json")
    assert ThresholdSet.load(path, expected=bound).bound_to == bound
    with pytest.raises(ValueError, match="llmd_stats='bb22', not 'cc33'") as err:
        ThresholdSet.load(path, expected={**bound, "llmd_stats": "cc33"})
    assert str(path) in str(err.value)
    other_acc = {**bound, "acc": {"v_min": 0.02, "ema": 0.9}}
    with pytest.raises(ValueError, match="calibrated for acc="):
        ThresholdSet.load(path, expected=other_acc)
    unbound = calibrate({"llmd": [[1.0]], "acc": [[0.1]]}, alpha=0.5).save(tmp_path / "u.json")
    with pytest.raises(ValueError, match="checkpoint=None, not 'aa11'"):
        ThresholdSet.load(unbound, expected=bound)
