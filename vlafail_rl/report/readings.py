"""The report's tables of the protocol readings (built from ``metrics.json``'s ``readings``):
both protocols side by side with the Time control and the common prefix, the Time warning,
recall per OOD suite, and the ACC ablation grid."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from vlafail_rl.report.tables import Table, _num, _order, _title, fmt

__all__ = [
    "acc_grid_tables",
    "executed_tables",
    "per_suite_tables",
    "protocol_tables",
    "reading_docs",
    "time_warnings",
    "vmin_lines",
]


def reading_docs(docs: Sequence[Mapping[str, Any]], protocol: str) -> list[dict[str, Any]]:
    """The documents as ``protocol`` reads them (``summary`` etc. from its reading), for the
    tables and aims written against one reading; tasks without it are left out."""
    out = []
    for doc in docs:
        reading = doc.get("readings", {}).get(protocol)
        if reading is not None:
            out.append({**doc, **reading, "task": doc["task"], "num_seeds": doc["num_seeds"]})
    return out


def _protocols(docs: Sequence[Mapping[str, Any]]) -> list[str]:
    seen: list[str] = []
    for doc in docs:
        seen += [p for p in doc.get("protocols", []) if p not in seen]
    return seen


def _detectors(reading: Mapping[str, Any]) -> list[str]:
    return [d for d in _order() if d in reading["summary"]]


def protocol_tables(docs: Sequence[Mapping[str, Any]]) -> list[Table]:
    """Per metric, every task under each protocol, whole episodes and the common prefix, with
    the Time control in its own column (not ranked)."""
    tables = []
    for metric, label in (("aucpr", "AUCPR (higher is better)"), ("aucpdt", "AUCPDT (lower)")):
        rows, bold, dets = [], set(), []
        for doc in docs:
            for protocol in doc.get("protocols", []):
                r = doc["readings"][protocol]
                dets = dets or _detectors(r)
                for reading, stats, time in (
                    ("whole episodes", r["summary"], r["time"]),
                    (f"first {r['prefix_length']} queries", r["prefix"], r["prefix"].get("time")),
                ):
                    if protocol == "fixed-horizon" and reading != "whole episodes":
                        continue  # every fixed-horizon episode is whole: the prefix is all
                    vals = {d: _num((stats.get(d) or {}).get(metric, {}).get("mean")) for d in dets}
                    finite = [v for v in vals.values() if not math.isnan(v)]
                    best = (max if metric == "aucpr" else min)(finite) if finite else math.nan
                    i = len(rows)
                    bold |= {(i, 3 + j) for j, d in enumerate(dets) if vals[d] == best}
                    rows.append(
                        [
                            doc["task"],
                            protocol,
                            reading,
                            *(fmt((stats.get(d) or {}).get(metric)) for d in dets),
                            fmt((time or {}).get(metric)),
                        ]
                    )
        if rows:
            tables.append(
                Table(
                    f"Episode protocols, {label}",
                    [
                        "Task",
                        "Protocol",
                        "Scores read",
                        *(_title(d) for d in dets),
                        "Time (control)",
                    ],
                    rows,
                    "Time scores each query with the elapsed fraction of the horizon: it knows "
                    "only how long the episode has run, so what it achieves is what episode "
                    "length leaks. Under end-on-success, 'first L queries' reads every "
                    "episode's first L queries only (L: the task's shortest test episode), "
                    "where length cannot leak. Best detector per row in bold.",
                    bold,
                )
            )
    return tables


def time_warnings(docs: Sequence[Mapping[str, Any]]) -> list[str]:
    """A sentence per (task, protocol, reading, metric) where the Time control beats the best
    detector or comes within its 95% CI (with one seed: matches or beats it)."""
    lines = []
    for doc in docs:
        for protocol in doc.get("protocols", []):
            r = doc["readings"][protocol]
            for reading, stats, time in (
                ("whole episodes", r["summary"], r["time"]),
                ("common prefix", r["prefix"], r["prefix"].get("time")),
            ):
                if time is None or (protocol == "fixed-horizon" and reading != "whole episodes"):
                    continue
                for metric, higher in (("aucpr", True), ("aucpdt", False)):
                    vals = {
                        d: (_num(s[metric]["mean"]), _num(s[metric]["half_width"]))
                        for d, s in stats.items()
                        if d != "time" and metric in s
                    }
                    if not vals:
                        continue
                    pick = max if higher else min
                    best = pick(vals, key=lambda d: vals[d][0])
                    mean, hw = vals[best]
                    no_ci = math.isnan(hw)
                    hw = 0.0 if no_ci else hw
                    t = _num(time[metric]["mean"])
                    close = t >= mean - hw if higher else t <= mean + hw
                    if close:
                        beats = t > mean if higher else t < mean
                        if no_ci:
                            how = (
                                f"matches or beats the best detector ({_title(best)}, "
                                f"{mean:.3f}; one seed, no CI)"
                            )
                        else:
                            where = "beats" if beats else "is within the 95% CI of"
                            how = (
                                f"{where} the best detector ({_title(best)}, {mean:.3f} ± {hw:.3f})"
                            )
                        lines.append(
                            f"Warning ({doc['task']}, {protocol}, {reading}): the Time control's "
                            f"{metric.upper()} {t:.3f} {how}: under this reading "
                            f"{metric.upper()} rewards knowing the episode length, not detecting "
                            "failures."
                        )
    return lines


def per_suite_tables(docs: Sequence[Mapping[str, Any]], alpha: float) -> list[Table]:
    """Per task and protocol: per OOD suite (failure mode), each detector's recall of the
    suite's failures at the alpha thresholds and the mean detection time of those caught."""
    tables = []
    for doc in docs:
        for protocol in doc.get("protocols", []):
            r = doc["readings"][protocol]
            suites = r.get("per_suite", {})
            if not suites:
                continue
            dets = [d for d in _order() if any(d in v for v in suites.values())]
            rows = []
            for suite, per_det in suites.items():
                n = per_det[dets[0]]["failures"]["mean"]
                cells = []
                for d in dets:
                    rec = per_det[d]["recall"]
                    time = per_det[d]["detection_time"]
                    cells.append(
                        "-" if math.isnan(_num(rec["mean"])) else f"{fmt(rec, 2)} @ {fmt(time, 2)}"
                    )
                rows.append([suite, f"{n:.0f}", *cells])
            tables.append(
                Table(
                    f"{doc['task']} ({protocol}): recall per suite at alpha = {alpha:g} "
                    "(recall @ mean detection time k/T)",
                    ["Suite", "Failures", *(_title(d) for d in dets)],
                    rows,
                    "Recall of the suite's failed episodes at the conformal thresholds of the "
                    "largest calibration set; after @, the mean normalised time of the first "
                    "alarm of the failures caught. FAIL alarms when LLMD or ACC does.",
                )
            )
    return tables


def acc_grid_tables(docs: Sequence[Mapping[str, Any]]) -> list[Table]:
    """Per task and protocol: ACC alone and FAIL with that ACC, for every v_min x EMA factor
    x EMA start of the ablation grid."""
    tables = []
    for doc in docs:
        for protocol in doc.get("protocols", []):
            grid = doc["readings"][protocol].get("acc_grid", {})
            if not grid:
                continue

            def order(name: str) -> tuple[float, float, str]:
                f = _grid_fields(name)
                return (
                    math.inf if f["v"] == "demos" else float(f["v"]),
                    float(f["ema"]),
                    f["start"],
                )

            rows = []
            for name in sorted(grid, key=order):
                res = grid[name]
                fields = _grid_fields(name)
                rows.append(
                    [
                        fields["v"],
                        fields["ema"],
                        fields["start"],
                        *(fmt(res[d].get(m)) for d in ("acc", "fail") for m in ("aucpr", "aucpdt")),
                        fmt(res["fail"].get("tpr")),
                        fmt(res["fail"].get("tnr")),
                    ]
                )
            tables.append(
                Table(
                    f"{doc['task']} ({protocol}): ACC settings",
                    [
                        "v_min",
                        "EMA",
                        "start",
                        "ACC AUCPR",
                        "ACC AUCPDT",
                        "FAIL AUCPR",
                        "FAIL AUCPDT",
                        "FAIL Rec",
                        "FAIL TNR",
                    ],
                    rows,
                    "Each row rescores ACC offline from the stored chunks with that setting and "
                    "recalibrates its threshold on the same calibration episodes; FAIL combines "
                    "it with LLMD. v_min 'demos' is the value from the demonstrations.",
                )
            )
    return tables


def _grid_fields(name: str) -> dict[str, str]:
    """``accgrid:v=<v_min>;ema=<a>;start=<s>`` -> its fields."""
    return dict(kv.split("=", 1) for kv in name.removeprefix("accgrid:").split(";"))


def vmin_lines(docs: Sequence[Mapping[str, Any]]) -> list[str]:
    """Per task, the v_min the demonstration rule gave (the run's ``acc.v_min`` is in the
    configuration: ``"demos"`` means this value)."""
    lines = []
    for doc in docs:
        v = doc.get("acc_vmin") or {}
        if v.get("v_min") is not None:
            lines.append(
                f"{doc['task']}: v_min from the demonstrations = "
                f"{1000 * float(v['v_min']):.2f} mm ({v['rule']})."
            )
    return lines


def executed_tables(
    docs: Sequence[Mapping[str, Any]], runs: Sequence[Mapping[str, Any]]
) -> list[Table]:
    """The same checkpoint executing other R per query (``collect.ablation_executed``) next
    to its own R: LLMD, ACC, FAIL and the Time control, AUCPR / AUCPDT, per protocol."""
    import json
    from pathlib import Path

    rows = []
    for doc, run in zip(docs, runs, strict=True):
        variants = {
            r: json.loads(Path(v["path"]).read_text())
            for r, v in (run.get("executed_ablation") or {}).items()
        }
        if not variants:
            continue
        own = {p: doc["readings"][p] for p in doc.get("protocols", [])}
        for protocol in own:
            entries = [("policy's R (main run)", own[protocol])]
            entries += [(f"R = {r}", v["readings"].get(protocol)) for r, v in variants.items()]
            for label, reading in entries:
                if reading is None:
                    rows.append([doc["task"], protocol, label, "one class only", "", "", ""])
                    continue
                s = reading["summary"]

                def cell(stats: Mapping[str, Any] | None) -> str:
                    if not stats:
                        return "-"
                    return f"{fmt(stats.get('aucpr'))} / {fmt(stats.get('aucpdt'))}"

                rows.append(
                    [
                        doc["task"],
                        protocol,
                        label,
                        *(cell(s.get(d)) for d in ("llmd", "acc", "fail")),
                        cell(reading.get("time")),
                    ]
                )
    if not rows:
        return []
    return [
        Table(
            "Actions executed per query (R), same checkpoint: AUCPR / AUCPDT",
            ["Task", "Protocol", "R", "LLMD", "ACC", "FAIL", "Time (control)"],
            rows,
            "Each R has its own calibration and test rollouts (same seeds) and its own "
            "thresholds; a smaller R queries the policy more often, with a longer overlap "
            "H - R for ACC. The main run's cells with several seeds are means over seeds; "
            "the other R use seed 0's a0* only.",
        )
    ]
