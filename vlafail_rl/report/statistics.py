"""The report's tables of the episode statistics (``metrics.json``'s ``episode_stats``, see
:mod:`vlafail_rl.pipeline.statistics`): seed and episode-bootstrap intervals side by side,
the paired FAIL - LLMD difference, FAIL's false alarms on ID successes against its bound and
the alarms on benign OOD episodes."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from vlafail_rl.report.tables import Table, _num, _order, _title, fmt

__all__ = [
    "benign_ood_tables",
    "false_alarm_table",
    "interval_table",
    "paired_table",
    "sampling_line",
    "statistics_items",
]

SAMPLING_WORDS = {
    "fixed": "fixed: actions from a0* (the benchmark's default so far)",
    "parallel": "parallel: fresh noise for actions, LLMD from a0* (the paper's default)",
}


def _stats(doc: Mapping[str, Any]) -> Mapping[str, Any] | None:
    return doc.get("episode_stats")


def _interval(row: Mapping[str, Any] | None, digits: int = 3) -> str:
    if not row or math.isnan(_num(row.get("low"))):
        return "-"
    return f"[{_num(row['low']):.{digits}f}, {_num(row['high']):.{digits}f}]"


def _resamples(docs: Sequence[Mapping[str, Any]]) -> str:
    ns = sorted({int(_stats(d)["settings"]["n_resamples"]) for d in docs if _stats(d)})
    return "/".join(map(str, ns))


def interval_table(docs: Sequence[Mapping[str, Any]]) -> Table | None:
    """Per task and detector: AUCPR and AUCPDT with the seed interval (Student t over a0*
    seeds) and the episode-bootstrap interval (episodes resampled within each suite)."""
    docs = [d for d in docs if _stats(d)]
    if not docs:
        return None
    rows = []
    for doc in docs:
        boot = _stats(doc)["bootstrap"]
        for d in [d for d in _order() if d in doc["summary"]]:
            rows.append(
                [
                    doc["task"],
                    _title(d),
                    *(
                        cell
                        for m in ("aucpr", "aucpdt")
                        for cell in (
                            fmt(doc["summary"][d].get(m)),
                            _interval(boot.get(d, {}).get(m)),
                        )
                    ),
                ]
            )
    return Table(
        "AUCPR and AUCPDT: seed interval and episode-bootstrap interval",
        [
            "Task",
            "Detector",
            "AUCPR (seeds)",
            "AUCPR episode bootstrap",
            "AUCPDT (seeds)",
            "AUCPDT episode bootstrap",
        ],
        rows,
        "Seeds: mean ± 95% CI half-width over the a0* seeds (Student t; the mean alone with one "
        "seed), which measures only how much the seed moves the metric on these very episodes. "
        f"Episode bootstrap: 95% percentile interval over {_resamples(docs)} resamples of the "
        "test episodes, each suite resampled with replacement to its own size (the seed-mean "
        "metric on each resample): how much the metric would move on other episodes like these.",
    )


def _verdict(diff: Mapping[str, Any]) -> str:
    if not diff.get("significant"):
        return "not significant"
    return "significant: FAIL lower" if _num(diff["high"]) < 0 else "significant: LLMD lower"


def paired_table(docs: Sequence[Mapping[str, Any]]) -> Table | None:
    """Per task: FAIL - LLMD AUCPDT by a paired episode bootstrap."""
    rows = []
    for doc in docs:
        diff = ((_stats(doc) or {}).get("paired") or {}).get("fail-llmd", {}).get("aucpdt")
        if not diff:
            continue
        boot = _stats(doc)["bootstrap"]
        rows.append(
            [
                doc["task"],
                f"{_num(boot['fail']['aucpdt']['estimate']):.3f}",
                f"{_num(boot['llmd']['aucpdt']['estimate']):.3f}",
                f"{_num(diff['estimate']):+.3f}",
                _interval(diff),
                f"{_num(diff['fraction_positive']):.2f}",
                f"{_num(diff['p_value']):.3f}",
                _verdict(diff),
            ]
        )
    if not rows:
        return None
    return Table(
        "FAIL - LLMD AUCPDT, paired episode bootstrap (lower AUCPDT is better)",
        [
            "Task",
            "FAIL",
            "LLMD",
            "FAIL - LLMD",
            "95% CI",
            "P(diff > 0)",
            "p (two-sided)",
            "Verdict",
        ],
        rows,
        "Both detectors are scored on the same resampled episodes in every replicate (each "
        "suite resampled to its own size). 'Significant' only when the 95% interval excludes "
        "0; the p-value is 2 min(P(diff <= 0), P(diff >= 0)) over the replicates.",
    )


def _rate_cell(r: Mapping[str, Any]) -> str:
    return f"{_num(r['rate']):.2f} ({r['count']}/{r['total']})"


def false_alarm_table(docs: Sequence[Mapping[str, Any]]) -> Table | None:
    """Per task: FAIL's false-alarm rate on the successful ID test episodes (seed 0), its
    Clopper-Pearson interval, the bound and whether the rate is within it."""
    rows = []
    for doc in docs:
        fa = (_stats(doc) or {}).get("false_alarm")
        if fa is None:
            continue
        seeds = fa["seeds"]
        if not seeds:
            rows.append([doc["task"], "0", "-", "-", f"{fa['bound']:.3f}", "-", "-"])
            continue
        r = seeds[0]
        within = sum(bool(s["within_bound"]) for s in seeds)
        rows.append(
            [
                doc["task"],
                str(r["total"]),
                _rate_cell(r),
                _interval(r),
                f"{_num(fa['bound']):.3f}",
                ("yes" if r["within_bound"] else "no")
                + (" (the interval lies above it)" if r["exceeds_bound"] else ""),
                f"{within} of {len(seeds)}",
            ]
        )
    if not rows:
        return None
    alphas = sorted({float(_stats(d)["false_alarm"]["alpha"]) for d in docs if _stats(d)})
    return Table(
        "FAIL's false alarms on successful ID test episodes, against its bound",
        [
            "Task",
            "ID successes",
            "FAIL false alarms (seed 0)",
            "95% CI (Clopper-Pearson)",
            "Bound",
            "Within bound",
            "Seeds within bound",
        ],
        rows,
        f"FAIL alarms when LLMD or ACC crosses its conformal threshold at alpha = "
        f"{'/'.join(f'{a:g}' for a in alphas)}, so the union bound on its false-alarm rate is "
        "2 alpha (alpha with the Bonferroni split, each member at alpha / 2). The bound holds "
        "on average over calibration sets; one calibration set's rate can exceed it by chance, "
        "which the exact binomial interval of the test rate helps judge.",
    )


def benign_ood_tables(docs: Sequence[Mapping[str, Any]]) -> list[Table]:
    """Per task: per OOD suite, the alarm rate of its successful episodes (seed 0)."""
    tables = []
    for doc in docs:
        benign = (_stats(doc) or {}).get("benign_ood")
        if not benign:
            continue
        dets = [d for d in _order() if any(d in v["detectors"] for v in benign.values())]
        rows = []
        for suite, entry in benign.items():
            cells = []
            for d in dets:
                seeds = entry["detectors"].get(d) or []
                cells.append(f"{_rate_cell(seeds[0])} {_interval(seeds[0], 2)}" if seeds else "-")
            rows.append([suite, str(entry["successes"]), *cells])
        tables.append(
            Table(
                f"{doc['task']}: alarms on benign OOD episodes (perturbed, yet successful)",
                ["Suite", "Successes", *(_title(d) for d in dets)],
                rows,
                "Fraction of the suite's successful episodes on which the detector alarms at "
                "its calibrated threshold (seed 0), with the 95% Clopper-Pearson interval: an "
                "intervention that would have been needed for nothing. No bound applies: these "
                "episodes are not exchangeable with the calibration set.",
            )
        )
    return tables


def sampling_line(docs: Sequence[Mapping[str, Any]]) -> str | None:
    """The run's sampling mode in words (None for documents that do not record it)."""
    modes = sorted({str(d["sampling"]) for d in docs if d.get("sampling")})
    if not modes:
        return None
    return "Sampling: " + "; ".join(SAMPLING_WORDS.get(m, m) for m in modes) + "."


def statistics_items(docs: Sequence[Mapping[str, Any]]) -> list[Table | str]:
    """The report section's tables, in order (empty when no document has the statistics)."""
    items: list[Table | str] = []
    for table in (interval_table(docs), paired_table(docs), false_alarm_table(docs)):
        if table is not None:
            items.append(table)
    items += benign_ood_tables(docs)
    return items
