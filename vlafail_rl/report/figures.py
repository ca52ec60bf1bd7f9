"""The report's figures (matplotlib, headless Agg backend, PNG files).

- :func:`curves_figure`: PR curves and PDT-vs-precision curves of every detector on a task;
- :func:`traces_figure`: LLMD and ACC score traces of a successful and a failed test episode
  with the calibrated thresholds and FAIL's first alarm (the paper's Fig. 2);
- :func:`overhead_figure`: per-query cost ratios to raw sampling (the paper's Fig. 1b);
- :func:`suite_recall_figure`: recall of each OOD suite's failures per detector.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vlafail_rl.detectors.registry import fail_members
from vlafail_rl.metrics.pdt import pdt_curve
from vlafail_rl.metrics.pr import pr_curve

__all__ = ["curves_figure", "overhead_figure", "suite_recall_figure", "traces_figure"]


def _title(name: str) -> str:
    from vlafail_rl.detectors.registry import title

    return title(name)


def _color(name: str) -> str:
    from vlafail_rl.detectors import detectors

    return next((d.color for d in detectors() if d.name == name), "#7f7f7f")


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def curves_figure(
    task: str, scores: Mapping[str, Sequence[np.ndarray]], failed: np.ndarray, path: Path
) -> Path:
    """PR curves (left) and PDT vs precision (right) of every detector in ``scores``."""
    plt = _plt()
    fig, (ax_pr, ax_pdt) = plt.subplots(1, 2, figsize=(10, 4))
    for name, s in scores.items():
        color = _color(name)
        width = 2.2 if name == "fail" else 1.4
        pr = pr_curve(s, failed)
        ax_pr.step(
            pr.recall,
            pr.precision,
            where="post",
            color=color,
            lw=width,
            label=f"{_title(name)} ({pr.average_precision:.2f})",
        )
        pdt = pdt_curve(s, failed)
        ax_pdt.step(
            pdt.precision,
            pdt.pdt,
            where="post",
            color=color,
            lw=width,
            label=f"{_title(name)} ({pdt.area:.2f})",
        )
    ax_pr.set(
        xlabel="recall",
        ylabel="precision",
        title=f"{task}: PR (AUCPR)",
        xlim=(0, 1),
        ylim=(0, 1.02),
    )
    ax_pdt.set(
        xlabel="precision",
        ylabel="PDT (fraction of the episode)",
        title=f"{task}: PDT vs precision (AUCPDT)",
        xlim=(0, 1),
        ylim=(0, 1.02),
    )
    for ax in (ax_pr, ax_pdt):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def pick_examples(
    scores: Mapping[str, Sequence[np.ndarray]],
    meta: Sequence[Mapping[str, Any]],
    thresholds: Mapping[str, float],
) -> tuple[int | None, int | None]:
    """A successful episode without alarm (else any) and a failed one with an alarm (else any)."""

    def alarmed(k: int) -> bool:
        return bool(any((scores[d][k] > thresholds[d]).any() for d in fail_members()))

    good = [k for k, m in enumerate(meta) if m["success"]]
    bad = [k for k, m in enumerate(meta) if not m["success"]]
    ok = next((k for k in good if not alarmed(k)), good[0] if good else None)
    fail = next((k for k in bad if alarmed(k)), bad[0] if bad else None)
    return ok, fail


def traces_figure(
    task: str,
    scores: Mapping[str, Sequence[np.ndarray]],
    meta: Sequence[Mapping[str, Any]],
    thresholds: Mapping[str, float],
    path: Path,
) -> Path | None:
    """LLMD and ACC traces of one successful and one failed test episode."""
    ok, fail = pick_examples(scores, meta, thresholds)
    chosen = [(k, lab) for k, lab in ((ok, "success"), (fail, "failure")) if k is not None]
    if not chosen:
        return None
    plt = _plt()
    rows = len(fail_members())
    fig, axes = plt.subplots(
        rows, len(chosen), figsize=(5 * len(chosen), 2.5 * rows), squeeze=False
    )
    for col, (k, label) in enumerate(chosen):
        m = meta[k]
        members = fail_members()  # one panel per FAIL member
        alarm = np.zeros(scores[members[0]][k].size, dtype=bool)
        for d in members:
            alarm |= scores[d][k] > thresholds[d]
        first = int(np.argmax(alarm)) if alarm.any() else None
        for row, d in enumerate(members):
            ax = axes[row][col]
            ax.plot(scores[d][k], color=_color(d), marker=".", lw=1.4, label=_title(d))
            ax.axhline(thresholds[d], color="k", ls="--", lw=1, label="threshold")
            if first is not None:
                ax.axvline(first, color=_color("fail"), lw=1.5, label="FAIL first alarm")
            if row == 0:
                ax.set_title(f"{task} {m['suite']} #{m['index']}: {label}")
            ax.set(xlabel="policy query", ylabel=_title(d))
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def overhead_figure(ratios: Mapping[str, Mapping[str, float]], path: Path) -> Path:
    """Grouped bars: per-query cost ratio to raw sampling, one group per setting (batch)."""
    plt = _plt()
    settings = list(ratios)
    methods = list(next(iter(ratios.values())))
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(methods)), 3.8))
    width = 0.8 / len(settings)
    x = np.arange(len(methods))
    for i, s in enumerate(settings):
        vals = [ratios[s].get(m, np.nan) for m in methods]
        ax.bar(x + i * width, vals, width, label=s)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xticks(x + width * (len(settings) - 1) / 2, methods, rotation=20, fontsize=8)
    ax.set_ylabel("per-query time / raw sampling")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def suite_recall_figure(doc: Mapping[str, Any], path: Path) -> Path | None:
    """Grouped bars: per suite with failures, each detector's recall at the calibrated
    thresholds under the headline protocol (``doc["protocol"]``); None without per-suite
    results."""
    from vlafail_rl.detectors import detector_names

    reading = doc.get("readings", {}).get(doc.get("protocol", "fixed-horizon"), {})
    suites = {
        s: v for s, v in reading.get("per_suite", {}).items()
        if next(iter(v.values()))["failures"]["mean"] > 0
    }  # fmt: skip
    if not suites:
        return None
    dets = [d for d in detector_names() if any(d in v for v in suites.values())]
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(suites)), 3.6))
    width = 0.8 / len(dets)
    x = np.arange(len(suites))
    for j, d in enumerate(dets):
        vals = [float(v[d]["recall"]["mean"]) if d in v else np.nan for v in suites.values()]
        ax.bar(x + (j - (len(dets) - 1) / 2) * width, vals, width, label=_title(d), color=_color(d))
    ax.set_xticks(x, list(suites), rotation=30, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("recall of the suite's failures")
    ax.set_title(
        f"{doc['task']}: which detector catches which failure ({reading and doc['protocol']})"
    )
    ax.legend(fontsize=7, ncol=min(len(dets), 6), loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
