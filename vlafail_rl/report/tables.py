"""The report's tables, built from the pipeline's ``metrics.json`` documents.

Each table is a :class:`Table` (a title, a header and rows of cells), rendered to Markdown
or HTML, so the two report formats always show the same numbers.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "Table",
    "ablation_tables",
    "aims",
    "data_table",
    "main_tables",
    "ranks",
    "threshold_tables",
]

_ABLATION_TITLES = {
    "llmd_global": "LLMD (global)",
    "acc_novnorm": "ACC (no velocity norm.)",
}


def _title(name: str) -> str:
    """A detector's title from the registry (ablation variants: their own titles)."""
    from vlafail_rl.detectors.registry import title

    return _ABLATION_TITLES.get(name) or title(name)


def _is_fused(name: str) -> bool:
    from vlafail_rl.detectors import detector_names

    return name in detector_names("fused")


def _order() -> list[str]:
    from vlafail_rl.detectors import detector_names

    return detector_names()


THRESHOLD_METRICS = (
    ("tpr", "Rec"),
    ("precision", "Prec"),
    ("accuracy", "Acc"),
    ("wacc", "WACC"),
    ("f1", "F1"),
    ("tnr", "TNR"),
)
RANK_MARKS = {1: "¹", 2: "²", 3: "³"}


@dataclass
class Table:
    """A titled table; ``bold`` marks cells (row, column) to emphasise."""

    title: str
    header: list[str]
    rows: list[list[str]]
    note: str = ""
    bold: set[tuple[int, int]] = field(default_factory=set)

    def to_markdown(self) -> str:
        lines = [f"**{self.title}**", ""] if self.title else []
        lines.append("| " + " | ".join(self.header) + " |")
        lines.append("|" + "|".join("---" for _ in self.header) + "|")
        for i, row in enumerate(self.rows):
            cells = [f"**{c}**" if (i, j) in self.bold else c for j, c in enumerate(row)]
            lines.append("| " + " | ".join(cells) + " |")
        if self.note:
            lines += ["", self.note]
        return "\n".join(lines)

    def to_html(self) -> str:
        out = [f"<h4>{html.escape(self.title)}</h4>" if self.title else "", "<table>"]
        out.append("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in self.header) + "</tr>")
        for i, row in enumerate(self.rows):
            cells = []
            for j, c in enumerate(row):
                text = html.escape(c)
                cells.append(
                    f"<td><b>{text}</b></td>" if (i, j) in self.bold else f"<td>{text}</td>"
                )
            out.append("<tr>" + "".join(cells) + "</tr>")
        out.append("</table>")
        if self.note:
            out.append(f"<p class='note'>{html.escape(self.note)}</p>")
        return "\n".join(out)


def _num(value: Any) -> float:
    return math.nan if value is None else float(value)


def fmt(stat: Mapping[str, Any] | None, digits: int = 3) -> str:
    """``mean ± half-width`` (just the mean with one seed; ``-`` when undefined)."""
    if stat is None:
        return "-"
    mean, hw = _num(stat.get("mean")), _num(stat.get("half_width"))
    if math.isnan(mean):
        return "-"
    return f"{mean:.{digits}f}" if math.isnan(hw) else f"{mean:.{digits}f} ± {hw:.{digits}f}"


def ranks(values: Mapping[str, float], higher_better: bool) -> dict[str, int]:
    """Competition ranks (1 = best; ties share a rank); NaN values get no rank."""
    finite = {k: v for k, v in values.items() if not math.isnan(v)}
    out = {}
    for k, v in finite.items():
        better = sum(1 for w in finite.values() if (w > v if higher_better else w < v))
        out[k] = better + 1
    return out


def _detectors(docs: Sequence[Mapping[str, Any]]) -> list[str]:
    present = set().union(*(d["summary"].keys() for d in docs))
    return [d for d in _order() if d in present]


def main_tables(docs: Sequence[Mapping[str, Any]]) -> list[Table]:
    """The Table 1 analogue: tasks x detectors, AUCPR (higher better) and AUCPDT (lower),
    with the Time control (elapsed fraction of the horizon) in a last, unranked column."""
    dets = _detectors(docs)
    with_time = all(_time_row(doc) is not None for doc in docs)
    tables = []
    for metric, title, higher in (
        ("aucpr", "AUCPR (higher is better)", True),
        ("aucpdt", "AUCPDT (lower is better)", False),
    ):
        rows, bold = [], set()
        means: dict[str, list[float]] = {d: [] for d in dets}
        for i, doc in enumerate(docs):
            stats = {d: doc["summary"].get(d, {}).get(metric) for d in dets}
            vals = {d: _num(s["mean"]) if s else math.nan for d, s in stats.items()}
            rk = ranks(vals, higher)
            row = [doc["task"]]
            for j, d in enumerate(dets, start=1):
                mark = RANK_MARKS.get(rk.get(d, 0), "")
                row.append(fmt(stats[d]) + mark)
                if rk.get(d) == 1:
                    bold.add((i, j))
                means[d].append(vals[d])
            if with_time:
                row.append(fmt(_time_row(doc).get(metric)))
            rows.append(row)
        if len(docs) > 1:
            avg = {d: float(sum(v) / len(v)) if v else math.nan for d, v in means.items()}
            rk = ranks(avg, higher)
            rows.append(
                ["Mean"]
                + [f"{avg[d]:.3f}{RANK_MARKS.get(rk.get(d, 0), '')}" for d in dets]
                + (["-"] if with_time else [])
            )
            bold |= {(len(rows) - 1, j) for j, d in enumerate(dets, 1) if rk.get(d) == 1}
        seeds = sorted({int(doc["num_seeds"]) for doc in docs})
        note = (
            f"Mean ± 95% CI half-width over {'/'.join(map(str, seeds))} seeds "
            "(Student t); ¹²³ mark the best three per row, the best in bold."
            if max(seeds) > 1
            else "One seed (no CI); ¹²³ mark the best three per row, the best in bold."
        )
        if with_time:
            note += (
                " Time (control) scores each query with the elapsed fraction of the horizon: "
                "not a detector and not ranked, it shows what episode length alone gives."
            )
        header = ["Task", *(_title(d) for d in dets), *(["Time (control)"] if with_time else [])]
        tables.append(Table(title, header, rows, note, bold))
    return tables


def _time_row(doc: Mapping[str, Any]) -> Mapping[str, Any] | None:
    """The Time control's metrics under the document's headline protocol, if computed."""
    reading = doc.get("readings", {}).get(doc.get("protocol", "fixed-horizon"))
    return None if reading is None else reading.get("time")


def threshold_tables(docs: Sequence[Mapping[str, Any]], alpha: float) -> list[Table]:
    """Per task, the threshold-dependent metrics at the conformal thresholds (each size)."""
    tables = []
    for doc in docs:
        for n, summary in sorted(doc["by_size"].items(), key=lambda kv: int(kv[0])):
            used = doc["num_calibration"][n]
            taus = doc["thresholds"][n]
            rows = []
            for d in [d for d in _order() if d in summary]:
                tau = taus.get(d)
                rows.append(
                    [
                        _title(d),
                        "OR" if _is_fused(d) else ("inf" if tau is None else f"{tau:.4g}"),
                        *(fmt(summary[d].get(m)) for m, _ in THRESHOLD_METRICS),
                    ]
                )
            tables.append(
                Table(
                    f"{doc['task']}: thresholds at alpha = {alpha:g}, calibrated on {used} "
                    f"successful ID episodes (setting n = {n})",
                    ["Detector", "tau (seed 0)", *(t for _, t in THRESHOLD_METRICS)],
                    rows,
                    ""
                    if used == int(n)
                    else f"Only {used} successful calibration episodes "
                    f"were available for the n = {n} setting.",
                )
            )
    return tables


def ablation_tables(docs: Sequence[Mapping[str, Any]]) -> list[Table]:
    """Token-wise vs global LLMD, ACC with vs without velocity normalisation, ACC vs overlap."""
    docs = [d for d in docs if d.get("ablations")]
    if not docs:
        return []
    variants: list[str] = []
    for doc in docs:
        for name in doc["ablations"]:
            if name not in variants:
                variants.append(name)

    def title(name: str) -> str:
        if name.startswith("acc_O"):
            return f"ACC (O = {name[5:]})"
        if name == "acc":
            return "ACC (O = H - R)"
        return _title(name)

    tables = []
    for metric, label in (("aucpr", "AUCPR"), ("aucpdt", "AUCPDT")):
        rows = []
        for doc in docs:
            rows.append(
                [
                    doc["task"],
                    *(
                        f"{_num(doc['ablations'].get(v, {}).get(metric)):.3f}"
                        if v in doc["ablations"]
                        else "-"
                        for v in variants
                    ),
                ]
            )
        tables.append(
            Table(
                f"Ablations, {label} (seed 0)",
                ["Task", *(title(v) for v in variants)],
                rows,
            )
        )
    return tables


def data_table(docs: Sequence[Mapping[str, Any]], runs: Sequence[Mapping[str, Any]]) -> Table:
    """Per task: the policy's ID success in training evaluation and per-suite test success."""
    suites: list[str] = []
    for doc in docs:
        suites += [s for s in doc["suites"] if s not in suites]
    rows = []
    for doc, run in zip(docs, runs, strict=True):
        ids = run.get("train", {}).get("id_success")
        rows.append(
            [
                doc["task"],
                "-" if ids is None else f"{ids:.0%}",
                f"{doc['num_test']} ({doc['num_failed']} failed)",
                *(
                    f"{doc['suites'][s]['success_rate']:.0%}" if s in doc["suites"] else "-"
                    for s in suites
                ),
            ]
        )
    return Table(
        "Test rollouts: success rate per suite",
        ["Task", "Train-eval ID", "Test episodes", *suites],
        rows,
        "Failures are the positive class; the test set pools ID and every OOD suite.",
    )


def aims(docs: Sequence[Mapping[str, Any]]) -> list[str]:
    """The paper's claims, checked on these results (each line says met or not met)."""
    lines = []
    dets = _detectors(docs)
    in_top3 = 0
    fail_means, acc_means, llmd_means = [], [], []
    for doc in docs:
        vals = {d: _num(doc["summary"][d]["aucpdt"]["mean"]) for d in dets}
        rk = ranks(vals, higher_better=False)
        in_top3 += int(rk.get("fail", 99) <= 3)
        fail_means.append(vals.get("fail", math.nan))
        acc_means.append(vals.get("acc", math.nan))
        llmd_means.append(vals.get("llmd", math.nan))
    need = min(5, len(docs)) if len(docs) >= 6 else len(docs)
    lines.append(
        f"FAIL among the best three detectors by AUCPDT on {in_top3} of {len(docs)} tasks "
        f"(aim: {need} of {len(docs)}): {'met' if in_top3 >= need else 'not met'}."
    )
    f, a, ll = (float(sum(x) / len(x)) for x in (fail_means, acc_means, llmd_means))
    lines.append(
        f"Mean AUCPDT: FAIL {f:.3f}, ACC {a:.3f}, LLMD {ll:.3f} (aim: FAIL below both): "
        f"{'met' if f < a and f < ll else 'not met'}."
    )
    pairs = [
        (_num(d["ablations"]["llmd"]["aucpdt"]), _num(d["ablations"]["llmd_global"]["aucpdt"]))
        for d in docs
        if "llmd_global" in d.get("ablations", {})
    ]
    if pairs:
        tw = sum(p[0] for p in pairs) / len(pairs)
        gl = sum(p[1] for p in pairs) / len(pairs)
        lines.append(
            f"Mean AUCPDT token-wise LLMD {tw:.3f} vs global {gl:.3f} (aim: token-wise "
            f"better): {'met' if tw < gl else 'not met'}."
        )
    return lines
