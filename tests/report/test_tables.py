"""Report tables: ranks and marks, formatting, the aims lines, Markdown and HTML agree."""

from __future__ import annotations

import math

from vlafail_rl.report.tables import Table, aims, fmt, main_tables, ranks


def _doc(task, aucpdt, aucpr=None, seeds=1, ablations=None):
    aucpr = aucpr or {d: 1 - v for d, v in aucpdt.items()}
    hw = 0.01 if seeds > 1 else math.nan
    return {
        "task": task,
        "num_seeds": seeds,
        "summary": {
            d: {
                "aucpdt": {"mean": aucpdt[d], "half_width": hw},
                "aucpr": {"mean": aucpr[d], "half_width": hw},
            }
            for d in aucpdt
        },
        "ablations": ablations or {},
    }


def test_ranks_are_competition_ranks_with_ties_and_nan():
    assert ranks({"a": 0.1, "b": 0.3, "c": 0.1, "d": math.nan}, higher_better=False) == {
        "a": 1,
        "c": 1,
        "b": 3,
    }
    assert ranks({"a": 0.1, "b": 0.3}, higher_better=True) == {"b": 1, "a": 2}


def test_fmt_shows_ci_only_with_several_seeds():
    assert fmt({"mean": 0.5, "half_width": math.nan}) == "0.500"
    assert fmt({"mean": 0.5, "half_width": 0.02}) == "0.500 ± 0.020"
    assert fmt({"mean": None, "half_width": None}) == "-"


def test_main_table_marks_the_best_three_and_bolds_the_best():
    values = {"ace": 0.5, "diff": 0.4, "stac": 0.45, "acc": 0.3, "llmd": 0.2, "fail": 0.1}
    docs = [_doc("A", values, seeds=3), _doc("B", {**values, "fail": 0.6}, seeds=3)]
    pr, pdt = main_tables(docs)
    assert pdt.header == ["Task", "ACE", "Diff", "STAC", "ACC", "LLMD", "FAIL"]
    row_a = pdt.rows[0]
    assert row_a[6].endswith("¹") and row_a[5].endswith("²") and row_a[4].endswith("³")
    assert not row_a[1].endswith(("¹", "²", "³"))
    assert (0, 6) in pdt.bold and (1, 5) in pdt.bold  # task B: LLMD is best
    assert pdt.rows[2][0] == "Mean" and pdt.rows[2][6].startswith("0.350")
    assert "**0.100 ± 0.010¹**" in pdt.to_markdown()
    assert "<td><b>0.100 ± 0.010¹</b></td>" in pdt.to_html()
    # AUCPR is higher-better: the largest value gets rank 1
    assert pr.rows[0][6].endswith("¹")


def test_aims_report_met_and_not_met_honestly():
    good = {"ace": 0.5, "diff": 0.4, "stac": 0.45, "acc": 0.3, "llmd": 0.2, "fail": 0.1}
    abl = {"llmd": {"aucpdt": 0.2}, "llmd_global": {"aucpdt": 0.3}}
    lines = aims([_doc(t, good, ablations=abl) for t in "ABCDEF"])
    assert lines[0].endswith("on 6 of 6 tasks (aim: 5 of 6): met.")
    assert lines[1].endswith("(aim: FAIL below both): met.")
    assert lines[2].endswith("(aim: token-wise better): met.")
    bad = {**good, "fail": 0.9}
    lines = aims([*(_doc(t, bad, ablations=abl) for t in "ABCDE"), _doc("F", good)])
    assert "on 1 of 6 tasks" in lines[0] and lines[0].endswith("not met.")
    assert lines[1].endswith("not met.")


def test_table_escapes_html():
    t = Table("a<b", ["x"], [["<script>"]])
    assert "<script>" not in t.to_html() and "&lt;script&gt;" in t.to_html()


def test_a_list_after_a_heading_line_renders_as_a_list_in_the_html_report():
    """The failure prevented: report.html rendered the "Aims checked" list (a line "Under
    fixed-horizon:" then bullets) as one paragraph with inline dashes."""
    from vlafail_rl.report.build import _markdownish_to_html

    html = _markdownish_to_html("Under fixed-horizon:\n- LLMD catches `layout`\n- ACC adds none")
    assert html == (
        "<p>Under fixed-horizon:</p><ul><li>LLMD catches layout</li><li>ACC adds none</li></ul>"
    )
    assert _markdownish_to_html("one\n\ntwo") == "<p>one</p><p>two</p>"
