"""The protocol readings against their definitions: cutting and relabelling under
end-on-success, the Time control, the common prefix and recall per suite (brute force)."""

from __future__ import annotations

import numpy as np
import pytest

from vlafail_rl.detectors import time_control
from vlafail_rl.metrics.pdt import aucpdt
from vlafail_rl.metrics.pr import aucpr
from vlafail_rl.pipeline.readings import (
    available_protocols,
    common_prefix,
    per_suite_recall,
    protocol_view,
    time_scores,
)

Q = 6  # queries per whole episode


def _meta(success: bool, first: int | None, suite: str = "id") -> dict:
    return {"suite": suite, "success": success, "length": Q, "horizon_queries": Q,
            "first_success": first}  # fmt: skip


@pytest.fixture
def scores():
    rng = np.random.default_rng(0)
    # test: (success at the horizon, first success): a clean success, a success that was
    # lost again (a fixed-horizon failure), two failures that never succeed
    test_meta = [_meta(True, 2), _meta(False, 1, "layout"), _meta(False, None, "layout"),
                 _meta(False, None)]  # fmt: skip
    cal_meta = [_meta(True, 3), _meta(False, 4), _meta(False, None)]
    test = {d: [rng.normal(size=Q) for _ in test_meta] for d in ("llmd", "acc")}
    cal = {d: [rng.normal(size=Q) for _ in cal_meta] for d in ("llmd", "acc")}
    return cal, cal_meta, test, test_meta


def test_fixed_horizon_reads_whole_episodes_with_the_horizon_label(scores):
    cal, cal_meta, test, test_meta = scores
    view = protocol_view(cal, cal_meta, test, test_meta, "fixed-horizon")
    assert view.failed.tolist() == [False, True, True, True]
    assert all(len(s) == Q for s in view.test["llmd"])
    assert len(view.calibration["llmd"]) == 1  # only the success at the horizon
    np.testing.assert_array_equal(view.calibration["acc"][0], cal["acc"][0])


def test_end_on_success_cuts_after_the_first_success_and_relabels(scores):
    cal, cal_meta, test, test_meta = scores
    view = protocol_view(cal, cal_meta, test, test_meta, "end-on-success")
    assert view.failed.tolist() == [False, False, True, True]  # the lost success counts
    assert [len(s) for s in view.test["acc"]] == [3, 2, Q, Q]
    np.testing.assert_array_equal(view.test["acc"][1], test["acc"][1][:2])
    # calibration: both episodes that succeeded at some query, cut there
    assert [len(s) for s in view.calibration["llmd"]] == [4, 5]
    np.testing.assert_array_equal(view.calibration["llmd"][1], cal["llmd"][1][:5])


def test_scores_without_per_step_success_read_fixed_horizon_only(scores):
    cal, cal_meta, test, test_meta = scores
    old = [{k: v for k, v in m.items() if k != "first_success"} for m in test_meta]
    assert available_protocols([*cal_meta, *old]) == ["fixed-horizon"]
    with pytest.raises(ValueError, match="'end-on-success' cannot be read"):
        protocol_view(cal, cal_meta, test, old, "end-on-success")


def test_time_control_is_the_elapsed_fraction_of_the_horizon(scores):
    view = protocol_view(*scores, "end-on-success")
    got = time_scores(view)
    for s, n in zip(got, [3, 2, Q, Q], strict=True):
        np.testing.assert_array_equal(s, [(k + 1) / Q for k in range(n)])
    np.testing.assert_array_equal(time_control(2, 4), [0.25, 0.5])
    with pytest.raises(ValueError, match="0 <= length <= horizon_queries"):
        time_control(5, 4)
    # closed forms: under fixed horizon every episode has the same Time scores, so AUCPR is
    # the failure rate (all tied); end-on-success successes stop early, and here Time ranks
    # the failures (length 6) above both successes: a perfect AUCPR from length alone
    fixed = protocol_view(*scores, "fixed-horizon")
    assert aucpr(time_scores(fixed), fixed.failed) == pytest.approx(fixed.failed.mean())
    assert aucpr(got, view.failed) == 1.0
    # but it detects late: precision 2/3 first at the third query (PDT 2/6), precision 1 at
    # the fourth (PDT 3/6), so AUCPDT = (2/3 - 1/2) 2/6 + (1 - 2/3) 3/6 = 2/9, far from 0
    assert aucpdt(got, view.failed) == pytest.approx(2 / 9)


def test_common_prefix_disregards_every_step_past_the_shortest_episode():
    s = {"a": [np.array([1.0, 5.0, 9.0]), np.array([2.0, 3.0])]}
    out, length = common_prefix(s)
    assert length == 2
    floor = 1.0 - 1.0  # below every score
    np.testing.assert_array_equal(out["a"][0], [1.0, 5.0, floor])
    np.testing.assert_array_equal(out["a"][1], [2.0, 3.0])


def test_per_suite_recall_matches_brute_force(scores):
    view = protocol_view(*scores, "fixed-horizon")
    taus = {"llmd": 0.3, "acc": 0.8}
    got = per_suite_recall(view, taus, ("acc", "llmd"))
    for suite in ("id", "layout"):
        idx = [i for i, s in enumerate(view.suites) if s == suite]
        fails = [i for i in idx if view.failed[i]]
        for d in ("llmd", "acc", "fail"):

            def first(i, d=d):
                names = ("acc", "llmd") if d == "fail" else (d,)
                hits = [k for k in range(Q) if any(view.test[n][i][k] > taus[n] for n in names)]
                return hits[0] if hits else None

            caught = [i for i in fails if first(i) is not None]
            row = got[suite][d]
            assert row["failures"] == len(fails)
            assert row["recall"] == pytest.approx(len(caught) / len(fails))
            times = [first(i) / Q for i in caught]
            if times:
                assert row["detection_time"] == pytest.approx(np.mean(times))
            else:
                assert np.isnan(row["detection_time"])
            goods = [i for i in idx if not view.failed[i]]
            if goods:
                assert row["false_alarm"] == np.mean([first(i) is not None for i in goods])
