"""Wall time of a run, stage by stage, read from the stage records (``stage.json``).

Every finished stage records how long it ran (``seconds``); nothing is timed here. The
stages of a task are grouped the way the benchmark reports them (:data:`STAGE_GROUPS`), and
:func:`stage_times_section` makes the report's table: one column per task, one row per
group, with totals.

A stage keeps the time of the run that made it: a stage skipped because its inputs were
unchanged shows the time it took when it was computed, and a stage that was interrupted and
resumed shows only the time of its last, resumed run.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vlafail_rl.pipeline.cache import read_stage

__all__ = ["STAGE_GROUPS", "stage_group", "stage_seconds", "stage_times_section"]

_R_ABLATION = re.compile(r"(^ablation-R\d+$)|(^rollouts-.*-R\d+$)")

STAGE_GROUPS: tuple[str, ...] = (
    "demonstrations",
    "training (or loading the checkpoint)",
    "LLMD fits",
    "ACC v_min from the demos",
    "calibration rollouts",
    "test rollouts",
    "executed-actions (R) ablation: its rollouts",
    "scores: baseline replay",
    "thresholds + evaluate",
)
"""The rows of the stage-time table, in pipeline order."""


def stage_group(name: str) -> str | None:
    """The :data:`STAGE_GROUPS` row a stage folder's name belongs to (None: not a stage).

    >>> stage_group("rollouts-test-heavy"), stage_group("rollouts-test-heavy-R4")
    ('test rollouts', 'executed-actions (R) ablation: its rollouts')
    """
    if _R_ABLATION.match(name):
        return STAGE_GROUPS[6]
    if name == "demos":
        return STAGE_GROUPS[0]
    if name == "train":
        return STAGE_GROUPS[1]
    if name == "llmd" or name.startswith("llmd-"):
        return STAGE_GROUPS[2]
    if name == "acc-vmin":
        return STAGE_GROUPS[3]
    if name == "rollouts-calibration":
        return STAGE_GROUPS[4]
    if name.startswith("rollouts-test-"):
        return STAGE_GROUPS[5]
    if name.startswith("scores-"):
        return STAGE_GROUPS[7]
    if name in ("thresholds", "evaluate"):
        return STAGE_GROUPS[8]
    return None


def stage_seconds(task_dir: str | Path) -> dict[str, float]:
    """Recorded seconds of a task's finished stages, summed per :data:`STAGE_GROUPS` row.

    Rows with no finished stage are left out; stages whose record has no ``seconds`` count 0.

    Raises:
        ValueError: naming the file, if a ``stage.json`` is unreadable or malformed.
    """
    out: dict[str, float] = {}
    for d in sorted(Path(task_dir).iterdir()):
        group = stage_group(d.name) if d.is_dir() else None
        if group is None:
            continue
        doc = read_stage(d)
        if doc is None or not doc["done"]:
            continue
        seconds = doc.get("seconds", 0.0)
        if not isinstance(seconds, (int, float)) or seconds < 0:
            raise ValueError(
                f"{d / 'stage.json'}: 'seconds' must be a number >= 0, got {seconds!r}"
            )
        out[group] = out.get(group, 0.0) + float(seconds)
    return out


def _fmt(seconds: float) -> str:
    return f"{seconds:.0f}" if seconds < 600 else f"{seconds:.0f} ({seconds / 60:.0f} min)"


def stage_times_section(run_dir: str | Path, tasks: Sequence[str]) -> tuple[str, list[Any]] | None:
    """The report section "Stage wall times": a Markdown table, tasks as columns.

    Returns None when none of ``tasks`` has a finished stage under ``run_dir``.
    """
    per_task = {t: stage_seconds(Path(run_dir) / t) for t in tasks if (Path(run_dir) / t).is_dir()}
    per_task = {t: s for t, s in per_task.items() if s}
    if not per_task:
        return None
    names = list(per_task)
    rows = ["| stage | " + " | ".join(names) + " | all tasks |", "|---" * (len(names) + 2) + "|"]
    for group in STAGE_GROUPS:
        cells = [per_task[t].get(group) for t in names]
        if all(c is None for c in cells):
            continue
        total = sum(c for c in cells if c is not None)
        shown = ["-" if c is None else _fmt(c) for c in cells]
        rows.append(f"| {group} | " + " | ".join(shown) + f" | {_fmt(total)} |")
    totals = [sum(per_task[t].values()) for t in names]
    rows.append(
        "| **total** | "
        + " | ".join(f"**{_fmt(s)}**" for s in totals)
        + f" | **{_fmt(sum(totals))}** |"
    )
    note = (
        "Seconds each stage recorded when it ran (read from its `stage.json`, nothing re-timed). "
        "A stage reused from the cache shows the time of the run that computed it; one that was "
        "interrupted and resumed shows only its last run. Stages of several tasks or jobs that "
        "shared the CPU ran slower than they would alone."
    )
    return ("Stage wall times", [note, "\n".join(rows)])
