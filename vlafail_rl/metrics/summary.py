"""One table of every metric for a set of detectors scored on the same episodes.

This is what ``make demo`` prints and what later reports build on: per detector, the
threshold-free AUCPR and AUCPDT, and, at calibrated thresholds, Rec, Prec, Acc, WACC, F1, TNR,
the mean detection time of true positives and FIPER's timestep-weighted accuracy. FAIL's
threshold-free score is the rank fusion of its members; its calibrated alarm is their OR.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from vlafail_rl._validation import as_episode_scores
from vlafail_rl.metrics.pdt import aucpdt
from vlafail_rl.metrics.pr import aucpr
from vlafail_rl.metrics.thresholded import threshold_metrics

__all__ = ["evaluate_detectors", "fail_alarm_indicator", "format_table"]

THRESHOLD_COLUMNS = ("tpr", "precision", "accuracy", "wacc", "f1", "tnr", "detection_time", "twa")
COLUMN_TITLES = {
    "aucpr": "AUCPR^",
    "aucpdt": "AUCPDT_",
    "tpr": "Rec",
    "precision": "Prec",
    "accuracy": "Acc",
    "wacc": "WACC",
    "f1": "F1",
    "tnr": "TNR",
    "detection_time": "DetTime",
    "twa": "TWA(FIPER)",
}


def fail_alarm_indicator(
    member_scores: Sequence[Any], thresholds: Sequence[float]
) -> list[np.ndarray]:
    """Per-step 0/1 indicator of FAIL's OR alarm (:func:`vlafail_rl.detectors.or_alarm`),
    per episode.

    Thresholding the indicator at 0.5 reproduces FAIL's calibrated alarm exactly.
    """
    from vlafail_rl.detectors.fusion import or_alarm

    members = [as_episode_scores(s, f"member {i}") for i, s in enumerate(member_scores)]
    return [
        or_alarm([m[e] for m in members], thresholds).astype(np.float64)
        for e in range(len(members[0]))
    ]


def evaluate_detectors(
    scores: Mapping[str, Any],
    failed: Any,
    thresholds: Mapping[str, float] | None = None,
    fail_scores: Any | None = None,
    fail_members: Sequence[str] | None = None,
) -> dict[str, dict[str, float]]:
    """Every metric of every detector.

    Args:
        scores: detector name -> per-episode step scores (all on the same test episodes).
        failed: per-episode failure labels.
        thresholds: detector name -> calibrated threshold; without it only the threshold-free
            metrics are computed. FAIL's row uses the thresholds of ``fail_members``.
        fail_scores: FAIL's threshold-free scores (the rank fusion); adds a ``fail`` row.
        fail_members: the detectors OR-ed by FAIL's calibrated alarm (default: the
            registry's FAIL members).

    Returns:
        detector name -> metric name -> value.
    """
    if fail_members is None:
        from vlafail_rl.detectors.registry import fail_members as registered

        fail_members = registered()
    rows: dict[str, dict[str, float]] = {}
    for name, s in scores.items():
        row = {"aucpr": aucpr(s, failed), "aucpdt": aucpdt(s, failed)}
        if thresholds is not None and name in thresholds:
            m = threshold_metrics(s, failed, thresholds[name])
            row.update({k: m[k] for k in THRESHOLD_COLUMNS})
        rows[name] = row
    if fail_scores is not None:
        row = {"aucpr": aucpr(fail_scores, failed), "aucpdt": aucpdt(fail_scores, failed)}
        if thresholds is not None and all(m in thresholds for m in fail_members):
            indicator = fail_alarm_indicator(
                [scores[m] for m in fail_members], [thresholds[m] for m in fail_members]
            )
            m = threshold_metrics(indicator, failed, 0.5)
            row.update({k: m[k] for k in THRESHOLD_COLUMNS})
        rows["fail"] = row
    return rows


def format_table(rows: Mapping[str, Mapping[str, float]], digits: int = 3) -> str:
    """A Markdown table of :func:`evaluate_detectors` rows (NaN printed as "-")."""
    columns = [
        c for c in ("aucpr", "aucpdt", *THRESHOLD_COLUMNS) if any(c in r for r in rows.values())
    ]
    header = ["detector", *(COLUMN_TITLES[c] for c in columns)]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for name, row in rows.items():
        cells = []
        for c in columns:
            v = row.get(c, math.nan)
            cells.append(
                "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"
            )
        lines.append("| " + " | ".join([name.upper(), *cells]) + " |")
    return "\n".join(lines)
