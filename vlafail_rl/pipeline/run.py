"""``run_pipeline``: every task's stages, then the report and the W&B dashboard."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from vlafail_rl.cli.common import json_dumps
from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import PipelineConfig
from vlafail_rl.pipeline.stages import run_task

__all__ = ["load_task_results", "report_from_cache", "run_pipeline"]

logger = logging.getLogger(__name__)


def _overhead_section(path: Path) -> tuple[str, list[Any]] | None:
    """The overhead benchmark's table and plot, if ``benchmarks.bench_overhead`` wrote them."""
    if not path.is_file():
        return None
    doc = json.loads(path.read_text())
    items: list[Any] = [
        "Per-query wall time as a ratio to raw sampling, measured side by side in one run "
        f"(torch threads: {doc.get('torch_threads', '?')}).",
        doc.get("markdown", ""),
    ]
    ratios = doc.get("ratios", {})
    if ratios:
        fail = {k: r["FAIL"] for k, r in ratios.items() if "FAIL" in r}
        base = {
            k: min(v for m, v in r.items() if m.split()[0] in ("ACE", "STAC", "Diff"))
            for k, r in ratios.items()
        }
        items.append(
            "- FAIL per query: "
            + ", ".join(f"{v:.3f}x raw at {k}" for k, v in fail.items())
            + f" (aim: <= 1.05x): {'met' if all(v <= 1.05 for v in fail.values()) else 'not met'}."
            + "\n- Cheapest 32-sample baseline: "
            + ", ".join(f"{v:.2f}x raw at {k}" for k, v in base.items())
            + f" (aim: >= 10x): {'met' if all(v >= 10 for v in base.values()) else 'not met'}."
        )
    png = path.with_suffix(".png")
    if png.is_file():
        items.append(("Per-query cost relative to raw sampling (log scale)", png))
    return ("Per-query overhead (benchmarks/bench_overhead.py)", items)


def run_pipeline(cfg: PipelineConfig) -> dict[str, Any]:
    """Runs the pipeline (cached stages are skipped); returns paths and every stage's event.

    Returns:
        ``{"runs": per-task results, "report": {"markdown", "html", "metrics"},
        "events": [(stage, "ran" | "skipped"), ...], "wandb_sync": command or None}``.
    """
    cfg.run_dir.mkdir(parents=True, exist_ok=True)
    config_text = json_dumps(cfg.to_dict()) + "\n"
    config_path = cfg.run_dir / "config.json"
    if not config_path.is_file() or config_path.read_text() != config_text:
        config_path.write_text(config_text)
    runs = []
    events: list[tuple[str, str]] = []
    for task in cfg.tasks:
        logger.info("task %s", task)
        result = run_task(cfg, task)
        runs.append(result)
        events += [(f"{task}/{name}", ev) for name, ev in result["events"]]
    cache = StageCache(cfg.run_dir)
    overhead = cfg.run_dir / "overhead.json"
    inputs = {
        "metrics": [r["metrics"]["key"] for r in runs],
        "figures": cfg.figures,
        "alpha": cfg.alpha,
        "overhead": overhead.read_text() if overhead.is_file() else None,
    }

    def make(d: Path) -> dict[str, Any]:
        from vlafail_rl.report.build import build_report

        extra = [s for s in [_overhead_section(overhead)] if s is not None]
        paths = build_report(d, runs, cfg.to_dict(), cfg.figures, extra)
        return {k: str(v) for k, v in paths.items()}

    report = cache.run("report", inputs, make)
    events += cache.events
    sync = None
    if cache.events[-1][1] == "ran" and cfg.wandb_mode != "disabled":
        from vlafail_rl.report.dashboard import log_to_wandb

        sync = log_to_wandb(
            cfg.run_dir,
            cfg.to_dict(),
            runs,
            {k: Path(v) for k, v in report.items()},
            cfg.wandb_mode,
        )
        (cfg.run_dir / "wandb_sync.txt").write_text((sync or "") + "\n")
    elif (cfg.run_dir / "wandb_sync.txt").is_file():
        sync = (cfg.run_dir / "wandb_sync.txt").read_text().strip() or None
    return {"runs": runs, "report": report, "events": events, "wandb_sync": sync}


def _stage_result(d: Path) -> dict[str, Any] | None:
    marker = d / "stage.json"
    if not marker.is_file():
        return None
    doc = json.loads(marker.read_text())
    return doc["result"] if doc.get("done") else None


def load_task_results(run_dir: Path, task: str) -> dict[str, Any] | None:
    """A task's finished stage results as :func:`run_task` returns them (None if unfinished).

    Reads only ``stage.json`` files: nothing is computed. Run directories written before the
    LLMD fit was split into one stage per seed (a single ``llmd`` stage) are read too.
    """
    root = Path(run_dir) / task
    metrics = _stage_result(root / "evaluate")
    if metrics is None:
        return None
    llmd: dict[str, Any] = {}
    for d in sorted(root.glob("llmd-*")):
        res = _stage_result(d)
        if res is not None:
            llmd[d.name.removeprefix("llmd-")] = res
    if not llmd and (old := _stage_result(root / "llmd")) is not None:
        llmd = {k: v for k, v in old.items() if isinstance(v, dict)}
    scores = []
    for k in range(len(list(root.glob("scores-seed*")))):
        res = _stage_result(root / f"scores-seed{k}")
        if res is None:
            break
        scores.append(res)
    return {
        "task": task,
        "train": _stage_result(root / "train") or {},
        "thresholds": _stage_result(root / "thresholds"),
        "llmd": llmd,
        "tests": [r for d in sorted(root.glob("rollouts-test-*")) if (r := _stage_result(d))],
        "scores": scores,
        "metrics": metrics,
        "events": [],
    }


def report_from_cache(
    run_dir: Path,
    tasks: tuple[str, ...],
    out: Path | None = None,
    figures: bool = True,
) -> dict[str, Any]:
    """Rebuilds the report from the finished tasks of a run directory (computes nothing).

    Each task keeps the seeds it was run with. Tasks without a finished ``evaluate`` stage
    are left out and named in the result.
    """
    from vlafail_rl.report.build import build_report

    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    config = json.loads(config_path.read_text()) if config_path.is_file() else {"alpha": 0.05}
    runs, missing = [], []
    for task in tasks:
        r = load_task_results(run_dir, task)
        (runs if r is not None else missing).append(r if r is not None else task)
    if not runs:
        raise FileNotFoundError(f"no finished task in {run_dir} (looked for {', '.join(tasks)})")
    config = {
        **config,
        "tasks": [r["task"] for r in runs],
        "seeds_per_task": {r["task"]: len(r["scores"]) for r in runs},
    }
    extra = [s for s in [_overhead_section(run_dir / "overhead.json")] if s is not None]
    paths = build_report(out or run_dir / "report", runs, config, figures, extra)
    return {"runs": runs, "report": {k: str(v) for k, v in paths.items()}, "missing": missing}
