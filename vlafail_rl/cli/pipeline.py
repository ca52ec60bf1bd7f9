"""``vlafail pipeline <preset>``: the whole fine-tune-then-fit-then-evaluate run.

Presets: ``quick`` (``make demo``: PickCube in minutes), ``default`` (paper-style settings,
one task), ``full`` (the six-task benchmark of docs/results.md). Any field can be overridden,
e.g. ``vlafail pipeline quick --tasks PushCube --seeds 3``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from vlafail_rl.pipeline.config import PRESET_DESCRIPTIONS, PRESETS, PipelineConfig

PipelineCommand = Annotated[
    tyro.extras.subcommand_type_from_defaults(PRESETS, PRESET_DESCRIPTIONS, prefix_names=False),
    tyro.conf.subcommand("pipeline", description=__doc__.split("\n")[0].split(": ", 1)[1]),
]


def main(cmd: PipelineConfig) -> None:
    from vlafail_rl.pipeline.run import run_pipeline

    result = run_pipeline(cmd)
    _print_tables(result)
    ran = [name for name, ev in result["events"] if ev == "ran"]
    print(f"Stages run: {len(ran)} of {len(result['events'])} (the rest were cached).")
    print(f"Report: {result['report']['markdown']}\n        {result['report']['html']}")
    if result["wandb_sync"]:
        print(f"W&B (offline): {result['wandb_sync']}")


def _print_tables(result: dict) -> None:
    """The headline tables (with the Time control), both protocols, and any Time warning."""
    import json

    from vlafail_rl.report.readings import protocol_tables, time_warnings
    from vlafail_rl.report.tables import main_tables

    docs = [json.loads(Path(r["metrics"]["path"]).read_text()) for r in result["runs"]]
    for table in [*main_tables(docs), *protocol_tables(docs)]:
        print(table.to_markdown() + "\n")
    for line in time_warnings(docs):
        print(line)


@dataclass
class Report:
    """Rebuild the report of a pipeline run from its finished stages (computes nothing)."""

    run_dir: Path
    """The pipeline's run directory."""
    tasks: tuple[str, ...] | None = None
    """Tasks to include (those not finished are named and left out); default: the tasks the
    run was started with."""
    out: Path | None = None
    """Report directory (default: <run_dir>/report)."""
    figures: bool = True


def main_report(cmd: Report) -> None:

    from vlafail_rl.pipeline.run import report_from_cache

    result = report_from_cache(cmd.run_dir, cmd.tasks, cmd.out, cmd.figures)
    _print_tables(result)
    if result["missing"]:
        print(f"Not finished (left out): {', '.join(result['missing'])}")
    print(f"Report: {result['report']['markdown']}\n        {result['report']['html']}")
    if result.get("wandb_sync"):
        print(f"W&B (offline): {result['wandb_sync']}")
