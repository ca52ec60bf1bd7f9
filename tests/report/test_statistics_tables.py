"""The report's episode-statistics tables: what each cell shows, the significance word only
when the interval excludes 0, the bound verdicts, and nothing for documents without them."""

from __future__ import annotations

from vlafail_rl.report.statistics import (
    benign_ood_tables,
    false_alarm_table,
    interval_table,
    paired_table,
    sampling_line,
    statistics_items,
)


def _rate(count, total, low, high, bound=None):
    r = {"count": count, "total": total, "rate": count / total, "low": low, "high": high}
    if bound is not None:
        r.update(bound=bound, within_bound=count / total <= bound, exceeds_bound=low > bound)
    return r


def _doc(task, diff_low, diff_high, fa_counts=((1, 20),), sampling=None):
    boot = {
        d: {
            "aucpr": {"estimate": 0.7, "low": 0.6, "high": 0.8, "num_defined": 100},
            "aucpdt": {"estimate": v, "low": v - 0.05, "high": v + 0.04, "num_defined": 100},
        }
        for d, v in (("acc", 0.4), ("llmd", 0.3), ("fail", 0.25))
    }
    diff = {"estimate": -0.05, "mean": -0.05, "low": diff_low, "high": diff_high,
            "fraction_positive": 0.1, "p_value": 0.2,
            "significant": diff_low > 0 or diff_high < 0}  # fmt: skip
    doc = {
        "task": task,
        "num_seeds": 2,
        "summary": {
            d: {m: {"mean": boot[d][m]["estimate"], "half_width": 0.01} for m in boot[d]}
            for d in boot
        },
        "episode_stats": {
            "settings": {"n_resamples": 1000, "confidence": 0.95, "seed": 0},
            "bootstrap": boot,
            "paired": {"fail-llmd": {"aucpdt": diff}},
            "false_alarm": {
                "alpha": 0.05,
                "bound": 0.1,
                "split": "none",
                "successes": fa_counts[0][1],
                "seeds": [_rate(x, n, max(0.0, x / n - 0.08), 0.5, 0.1) for x, n in fa_counts],
            },
            "benign_ood": {
                "heavy": {
                    "successes": 4,
                    "detectors": {d: [_rate(1, 4, 0.01, 0.81)] for d in ("acc", "llmd", "fail")},
                },
                "dim": {"successes": 0, "detectors": {d: [] for d in ("acc", "llmd", "fail")}},
            },
        },
    }
    if sampling:
        doc["sampling"] = sampling
    return doc


def test_interval_table_puts_the_bootstrap_interval_beside_the_seed_interval():
    t = interval_table([_doc("A", -0.1, 0.02)])
    assert t.header[2:] == ["AUCPR (seeds)", "AUCPR episode bootstrap", "AUCPDT (seeds)",
                            "AUCPDT episode bootstrap"]  # fmt: skip
    fail = next(r for r in t.rows if r[1] == "FAIL")
    assert fail[4] == "0.250 ± 0.010" and fail[5] == "[0.200, 0.290]"
    assert "1000 resamples" in t.note


def test_paired_table_says_significant_only_when_the_interval_excludes_zero():
    t = paired_table([_doc("A", -0.1, 0.02), _doc("B", -0.1, -0.01), _doc("C", 0.01, 0.1)])
    verdicts = [r[-1] for r in t.rows]
    assert verdicts == ["not significant", "significant: FAIL lower", "significant: LLMD lower"]
    assert t.rows[0][3] == "-0.050" and t.rows[0][4] == "[-0.100, 0.020]"


def test_false_alarm_table_compares_the_rate_with_the_bound():
    within = _doc("A", 0, 0, fa_counts=((2, 20), (3, 20)))
    above = _doc("B", 0, 0, fa_counts=((8, 20),))
    t = false_alarm_table([within, above])
    a, b = t.rows
    assert a[2] == "0.10 (2/20)" and a[4] == "0.100" and a[5] == "yes" and a[6] == "1 of 2"
    assert b[5] == "no (the interval lies above it)" and b[6] == "0 of 1"
    assert "2 alpha" in t.note


def test_benign_ood_table_has_a_row_per_suite_and_dashes_without_successes():
    (t,) = benign_ood_tables([_doc("A", 0, 0)])
    assert [r[0] for r in t.rows] == ["heavy", "dim"]
    assert t.rows[0][2:] == ["0.25 (1/4) [0.01, 0.81]"] * 3
    assert t.rows[1][1:] == ["0", "-", "-", "-"]


def test_documents_without_episode_statistics_give_no_tables():
    old = _doc("A", 0, 0)
    del old["episode_stats"]
    assert statistics_items([old]) == []
    assert len(statistics_items([_doc("A", 0, 0)])) == 4
    assert sampling_line([old]) is None
    line = sampling_line([_doc("A", 0, 0, sampling="parallel")])
    assert "fresh noise for actions, LLMD from a0*" in line and "paper's default" in line
