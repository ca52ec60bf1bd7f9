"""The W&B dashboard of a pipeline run: a saved report built from the keys its runs logged.

Per task: a detector-comparison bar chart (AUCPDT and AUCPR means), the PR and PDT curves
(the ``wandb.plot.line`` tables the pipeline logged), and the per-suite recall table. The
definition is read from the run folder's offline W&B files, so it is written without network;
saving it as a W&B report needs the network, a W&B login and the ``wandb-workspaces`` package.

Usage::

    # offline: writes the definition to <run_dir>/wandb_dashboard.json
    .venv/bin/python scripts/wandb_dashboard.py runs/pipeline/quick
    # after `wandb sync ...` (the command the pipeline printed):
    .venv/bin/python scripts/wandb_dashboard.py runs/pipeline/quick --link   # artifact lineage
    .venv/bin/python scripts/wandb_dashboard.py runs/pipeline/quick --save --entity ME

``--link`` resumes each synced pipeline / report run and calls ``use_artifact`` on the
checkpoint artifacts it recorded in ``artifact_uses`` (W&B refuses ``use_artifact`` offline),
so the lineage checkpoint -> pipeline run -> report shows in the W&B UI. See
docs/dashboards.md.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tyro

from vlafail_rl.report.wandb_offline import OfflineRun, group_runs
from vlafail_rl.report.wandb_runs import PROJECT

logger = logging.getLogger(__name__)

SPEC_VERSION = 1


@dataclass
class Args:
    run_dir: tyro.conf.Positional[Path]
    """The pipeline's run folder (its W&B runs are read from <run_dir>/wandb, offline)."""
    out: Path | None = None
    """Where the definition is written (default: <run_dir>/wandb_dashboard.json)."""
    save: bool = False
    """Also save it as a W&B report (network, W&B login and wandb-workspaces needed)."""
    link: bool = False
    """Record the artifact use of the synced offline runs (network and W&B login needed)."""
    entity: str | None = None
    """W&B entity (default: the logged-in user's)."""
    project: str = PROJECT


def _results_run(runs: Sequence[OfflineRun]) -> OfflineRun:
    """The newest pipeline or report run of the group that logged task metrics."""
    with_metrics = [
        r
        for r in runs
        if r.job_type in ("pipeline", "report")
        and any(k.endswith("/aucpdt/mean") for k in r.summary)
    ]
    if not with_metrics:
        raise FileNotFoundError("no pipeline or report run with metrics in the run folder")
    return with_metrics[-1]


def dashboard_spec(
    runs: Sequence[OfflineRun], project: str = PROJECT, entity: str | None = None
) -> dict[str, Any]:
    """The dashboard's definition, from the summary keys the group's runs logged.

    Args:
        runs: the run folder's W&B runs (:func:`vlafail_rl.report.wandb_offline.group_runs`).

    Returns:
        ``{"version", "title", "project", "entity", "group", "runset", "sections"}``: one
        section per task, each with ``bar``, ``line`` and ``table`` panels that name only
        keys present in the newest pipeline (or report) run.

    Raises:
        FileNotFoundError: if no pipeline or report run logged metrics.
    """
    run = _results_run(runs)
    pattern = re.compile(r"^([^/]+)/([^/]+)/aucpdt/mean$")
    detectors: dict[str, list[str]] = {}
    for key in run.summary:
        if m := pattern.match(key):
            detectors.setdefault(m[1], []).append(m[2])
    sections = []
    for task, dets in detectors.items():
        panels: list[dict[str, Any]] = []
        for metric, title in (("aucpdt", "AUCPDT (lower is better)"), ("aucpr", "AUCPR")):
            keys = [f"{task}/{d}/{metric}/mean" for d in dets]
            panels.append({"kind": "bar", "title": f"{task}: {title}", "metrics": keys})
        for name, x, y, title in (
            ("pr_curve", "recall", "precision", "PR curves (seed 0)"),
            ("pdt_curve", "precision", "pdt", "PDT curves (seed 0)"),
        ):
            if f"{task}/{name}_table" in run.summary:
                panels.append(
                    {
                        "kind": "line",
                        "title": f"{task}: {title}",
                        "table": f"{task}/{name}_table",
                        "x": x,
                        "y": y,
                        "stroke": "detector",
                    }
                )
        for name, title in (
            ("suite_recall", "recall per test suite (seed 0, main threshold)"),
            ("detectors", "every metric, mean and CI over seeds"),
        ):
            if f"{task}/{name}" in run.summary:
                panels.append(
                    {"kind": "table", "title": f"{task}: {title}", "table": f"{task}/{name}"}
                )
        sections.append({"task": task, "detectors": dets, "panels": panels})
    label = run.config.get("label") or run.name
    return {
        "version": SPEC_VERSION,
        "title": f"vlafail-rl: {label}",
        "project": project,
        "entity": entity,
        "group": run.group,
        "runset": {"group": run.group, "job_type": run.job_type},
        "sections": sections,
    }


def build_report(spec: dict[str, Any]) -> Any:
    """The ``wandb_workspaces`` report of a definition (not saved; ``.save()`` needs network).

    Raises:
        ImportError: if ``wandb-workspaces`` is not installed.
    """
    try:
        import wandb_workspaces.expr as expr
        import wandb_workspaces.reports.v2 as wr
    except ImportError as err:
        raise ImportError(
            "saving the dashboard needs the wandb-workspaces package (pip install "
            "wandb-workspaces); the definition itself is written without it"
        ) from err
    runset = wr.Runset(
        entity=spec["entity"] or "",
        project=spec["project"],
        name=spec["runset"]["group"][-64:],
        filters=[
            expr.Metric("Group") == spec["runset"]["group"],
            expr.Metric("JobType") == spec["runset"]["job_type"],
        ],
    )
    blocks: list[Any] = [
        wr.H1(spec["title"]),
        wr.P(f"W&B group {spec['group']}: every run of this pipeline run folder."),
    ]
    for section in spec["sections"]:
        panels = []
        for p in section["panels"]:
            if p["kind"] == "bar":
                panels.append(wr.BarPlot(title=p["title"], metrics=p["metrics"], orientation="v"))
            elif p["kind"] == "line":
                panels.append(
                    wr.CustomChart(
                        query={"summaryTable": {"tableKey": p["table"]}},
                        chart_name="wandb/line/v0",
                        chart_fields={"x": p["x"], "y": p["y"], "stroke": p["stroke"]},
                        chart_strings={"title": p["title"]},
                    )
                )
            elif p["kind"] == "table":
                panels.append(wr.WeavePanelSummaryTable(table_name=p["table"]))
        blocks += [wr.H2(section["task"]), wr.PanelGrid(runsets=[runset], panels=panels)]
    kwargs = {"entity": spec["entity"]} if spec["entity"] else {}
    return wr.Report(project=spec["project"], title=spec["title"], blocks=blocks, **kwargs)


def link_lineage(runs: Sequence[OfflineRun], entity: str | None = None) -> int:
    """Resumes each synced run that recorded ``artifact_uses`` and uses those artifacts.

    Returns:
        How many artifact uses were recorded.
    """
    import wandb

    n = 0
    for run in runs:
        uses = run.config.get("artifact_uses") or []
        if not uses:
            continue
        live = wandb.init(
            project=run.project,
            entity=entity,
            id=run.id,
            resume="must",
            reinit="create_new",
            settings=wandb.Settings(silent=True),
        )
        try:
            for ref in uses:
                live.use_artifact(ref)
                n += 1
        finally:
            live.finish()
    return n


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = tyro.cli(Args, args=argv)
    runs = group_runs(args.run_dir)
    spec = dashboard_spec(runs, args.project, args.entity)
    out = args.out or args.run_dir / "wandb_dashboard.json"
    out.write_text(json.dumps(spec, indent=2) + "\n")
    print(f"Dashboard definition: {out}")
    if args.link:
        print(f"Artifact uses recorded: {link_lineage(runs, args.entity)}")
    if args.save:
        report = build_report(spec)
        report.save()
        print(f"W&B report: {report.url}")
    return spec


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    main()
