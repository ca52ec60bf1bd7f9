"""The pipeline's episode statistics (bootstrap of the seed-mean metrics, the paired
FAIL - LLMD difference, FAIL's ID false alarms and the benign-OOD alarms) against plain
brute-force loops written from docs/method.md."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlafail_rl.detectors import fail_members, rank_fusion
from vlafail_rl.metrics import aucpdt, aucpr
from vlafail_rl.metrics.confidence import clopper_pearson
from vlafail_rl.pipeline.readings import ProtocolView
from vlafail_rl.pipeline.statistics import episode_statistics

SUITES = ["id"] * 6 + ["heavy"] * 4 + ["dim"] * 3


def _views(seeds=2, seed=0):
    rng = np.random.default_rng(seed)
    n = len(SUITES)
    failed = np.array([0, 0, 0, 0, 1, 1, 0, 1, 1, 0, 1, 0, 0], dtype=bool)
    lengths = rng.integers(3, 7, size=n)
    acc = [rng.normal(size=k) for k in lengths]  # ACC has no seed: shared
    views = []
    for _ in range(seeds):
        llmd = [rng.normal(size=k) + 1.5 * f for k, f in zip(lengths, failed, strict=True)]
        views.append(
            ProtocolView(
                "fixed-horizon", {}, {"acc": acc, "llmd": llmd}, failed, lengths, list(SUITES)
            )
        )
    return views


def _brute_draws(n_resamples, seed):
    rng = np.random.default_rng(seed)
    groups = {}
    for i, s in enumerate(SUITES):
        groups.setdefault(s, []).append(i)
    for _ in range(n_resamples):
        idx = []
        for g in groups.values():
            idx += [g[p] for p in rng.integers(0, len(g), size=len(g))]
        yield idx


def _seed_mean(views, idx, det, metric):
    f = views[0].failed[idx]
    if f.all() or not f.any():
        return math.nan
    vals = []
    for v in views:
        test = {d: [v.test[d][i] for i in idx] for d in ("acc", "llmd")}
        s = rank_fusion(test["llmd"], test["acc"]) if det == "fail" else test[det]
        vals.append((aucpr if metric == "aucpr" else aucpdt)(s, f))
    return float(np.mean(vals))


def _percentile(values, confidence):
    v = sorted(x for x in values if not math.isnan(x))
    q = (1 - confidence) / 2
    return v[max(1, math.ceil(len(v) * q - 1e-9)) - 1], v[math.ceil(len(v) * (1 - q) - 1e-9) - 1]


def test_bootstrap_and_paired_difference_match_a_plain_loop():
    views = _views()
    taus = [{"acc": 0.5, "llmd": 1.0}, {"acc": 0.5, "llmd": 1.2}]
    got = episode_statistics(views, taus, ["acc", "llmd"], fail_members(), 0.05, n_resamples=60)
    draws = list(_brute_draws(60, 0))
    everything = list(range(len(SUITES)))
    for det in ("acc", "llmd", "fail"):
        for metric in ("aucpr", "aucpdt"):
            reps = [_seed_mean(views, idx, det, metric) for idx in draws]
            row = got["bootstrap"][det][metric]
            assert (row["low"], row["high"]) == _percentile(reps, 0.95)
            assert row["estimate"] == pytest.approx(_seed_mean(views, everything, det, metric))
            assert row["num_defined"] == sum(not math.isnan(r) for r in reps)
    diff = [
        _seed_mean(views, idx, "fail", "aucpdt") - _seed_mean(views, idx, "llmd", "aucpdt")
        for idx in draws
    ]
    diff = [d for d in diff if not math.isnan(d)]
    paired = got["paired"]["fail-llmd"]["aucpdt"]
    assert (paired["low"], paired["high"]) == pytest.approx(_percentile(diff, 0.95), abs=1e-12)
    assert paired["mean"] == pytest.approx(np.mean(diff))
    assert paired["fraction_positive"] == pytest.approx(np.mean([d > 0 for d in diff]))
    assert paired["significant"] == (paired["low"] > 0 or paired["high"] < 0)


def test_false_alarms_on_id_successes_and_benign_ood_alarms_match_brute_force():
    views = _views()
    taus = [{"acc": 0.8, "llmd": 0.9}, {"acc": 0.8, "llmd": 1.4}]
    got = episode_statistics(views, taus, ["acc", "llmd"], fail_members(), 0.05, n_resamples=5)
    fa = got["false_alarm"]
    assert fa["bound"] == pytest.approx(0.1) and fa["split"] == "none"
    ok_id = [i for i, s in enumerate(SUITES) if s == "id" and not views[0].failed[i]]
    assert fa["successes"] == len(ok_id) == 4

    def alarmed(view, t, i, det):
        names = ("acc", "llmd") if det == "fail" else (det,)
        return any(bool(np.any(view.test[n][i] > t[n])) for n in names)

    for s, (view, t) in enumerate(zip(views, taus, strict=True)):
        x = sum(alarmed(view, t, i, "fail") for i in ok_id)
        row = fa["seeds"][s]
        assert (row["count"], row["total"]) == (x, 4)
        assert (row["low"], row["high"]) == clopper_pearson(x, 4)
        assert row["within_bound"] == (x / 4 <= 0.1)
        assert row["exceeds_bound"] == (row["low"] > 0.1)
        for m in fail_members():
            assert fa["member_seeds"][m][s]["count"] == sum(alarmed(view, t, i, m) for i in ok_id)
    for suite in ("heavy", "dim"):
        ok = [i for i, x in enumerate(SUITES) if x == suite and not views[0].failed[i]]
        entry = got["benign_ood"][suite]
        assert entry["successes"] == len(ok)
        for det in ("acc", "llmd", "fail"):
            for s, (view, t) in enumerate(zip(views, taus, strict=True)):
                assert entry["detectors"][det][s]["count"] == sum(
                    alarmed(view, t, i, det) for i in ok
                )
    assert "id" not in got["benign_ood"]


def test_views_of_other_rollouts_are_refused():
    a, b = _views(seeds=1, seed=0)[0], _views(seeds=1, seed=1)[0]
    b.failed = ~b.failed
    with pytest.raises(ValueError, match="same rollouts"):
        episode_statistics([a, b], [{"acc": 1.0, "llmd": 1.0}] * 2, ["acc", "llmd"],
                           fail_members(), 0.05, n_resamples=2)  # fmt: skip
