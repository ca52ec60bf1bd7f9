"""``run_pipeline``: every task's stages, then the report and the W&B dashboard.

W&B (unless ``wandb_mode="disabled"``): the ``pipeline-<label>`` run is created when the
pipeline starts and logs each stage as it finishes or is skipped, and each task's results when
its ``evaluate`` stage is done; ``vlafail report`` logs a ``report-<label>`` run; both share the
group and tags of the training runs (see :mod:`vlafail_rl.report.wandb_runs`).

One writer per run folder: :func:`run_pipeline` and :func:`report_from_cache` hold an
:class:`~vlafail_rl._io.OutputLock` on it for their whole duration, so a second
``vlafail pipeline`` on the same run folder fails at once with
:class:`~vlafail_rl._io.OutputBusyError`.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

from vlafail_rl._io import (
    OutputLock,
    atomic_write_text,
    check_output_dir,
    file_digest,
    json_dumps,
    read_json,
)
from vlafail_rl.pipeline.cache import StageCache, digest, stage_hook, stage_result
from vlafail_rl.pipeline.config import PipelineConfig, preset_of
from vlafail_rl.pipeline.stages import run_task
from vlafail_rl.pipeline.timing import stage_seconds, stage_times_section

__all__ = ["load_task_results", "report_from_cache", "run_pipeline"]

logger = logging.getLogger(__name__)


def _overhead_section(path: Path) -> tuple[str, list[Any]] | None:
    """The overhead benchmark's table and plot, if ``benchmarks.bench_overhead`` wrote them."""
    if not path.is_file():
        return None
    doc = read_json(path, "overhead benchmark result")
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

    Raises:
        ValueError: if ``cfg.run_dir`` is (or lies below) an existing file, before any work.
        OutputBusyError: if another process is writing the same run folder.
    """
    check_output_dir(cfg.run_dir, "--run-dir")
    with OutputLock(cfg.run_dir, "vlafail pipeline"):
        return _run_pipeline(cfg)


def _run_pipeline(cfg: PipelineConfig) -> dict[str, Any]:
    config_text = json_dumps(cfg.to_dict()) + "\n"
    config_path = cfg.run_dir / "config.json"
    if not config_path.is_file() or config_path.read_text() != config_text:
        atomic_write_text(config_path, config_text)
    wb = None
    if cfg.wandb_mode != "disabled":
        from vlafail_rl.report.wandb_runs import WandbRun

        config = {**cfg.to_dict(), "preset": preset_of(cfg.run_dir)}
        wb = WandbRun(cfg.run_dir, config, cfg.tasks, "pipeline", cfg.wandb_mode)
    try:
        with stage_hook(None if wb is None else wb.on_stage):
            runs, report, events = _stages(cfg)
        if wb is not None:
            try:
                wb.log_report(report)
            except Exception:
                logger.exception("W&B: logging the report failed")
    except BaseException:
        if wb is not None:
            try:
                _write_sync(cfg.run_dir, wb.finish(exit_code=1))
            except Exception:
                logger.exception("W&B: finishing the failed pipeline's run failed")
        raise
    sync = None
    if wb is not None:
        sync = wb.finish()
        _write_sync(cfg.run_dir, sync)
    return {"runs": runs, "report": report, "events": events, "wandb_sync": sync}


def _write_sync(run_dir: Path, sync: str | None) -> None:
    """Writes ``wandb_sync.txt`` (the command uploading every run of the group) if it changed."""
    path = run_dir / "wandb_sync.txt"
    text = (sync or "") + "\n"
    if not path.is_file() or path.read_text() != text:
        atomic_write_text(path, text)
    if sync:
        logger.info("W&B (offline): %s", sync)


def report_code_digest() -> str:
    """A digest of the code that writes the report (``vlafail_rl/report`` and the stage-times
    section): part of the report stage's key, so a report written by other code is rebuilt
    (from the cached results; it takes seconds) instead of reused."""
    here = Path(__file__).resolve().parent
    files = [*sorted((here.parent / "report").glob("*.py")), here / "timing.py"]
    return digest({f.name: file_digest(f) for f in files})


def _stages(cfg: PipelineConfig) -> tuple[list[dict[str, Any]], dict[str, Any], list]:
    """Every task's stages, then the report stage: (per-task results, report, events)."""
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
        "alpha": cfg.calibration.cp_alpha,
        "overhead": overhead.read_text() if overhead.is_file() else None,
        "stage_seconds": {t: stage_seconds(cfg.run_dir / t) for t in cfg.tasks},
        "code": report_code_digest(),
    }

    def make(d: Path) -> dict[str, Any]:
        from vlafail_rl.report.build import build_report

        extra = [
            s
            for s in [_overhead_section(overhead), stage_times_section(cfg.run_dir, cfg.tasks)]
            if s is not None
        ]
        paths = build_report(d, runs, _report_config(cfg.to_dict()), cfg.figures, extra)
        return {k: str(v) for k, v in paths.items()}

    report = cache.run("report", inputs, make)
    events += cache.events
    return runs, report, events


def _report_config(config: dict[str, Any]) -> dict[str, Any]:
    """The run's config with the conformal level as ``alpha``, where the report reads it.

    The config nests it (``calibration.cp_alpha``); run folders written before the nesting
    hold ``alpha`` itself; 0.05 when neither is there.
    """
    calibration = config.get("calibration")
    nested = calibration.get("cp_alpha") if isinstance(calibration, dict) else None
    return {**config, "alpha": nested if nested is not None else config.get("alpha", 0.05)}


def load_task_results(run_dir: Path, task: str) -> dict[str, Any] | None:
    """A task's finished stage results as :func:`run_task` returns them (None if unfinished).

    Reads only ``stage.json`` files: nothing is computed. Paths are resolved against
    ``run_dir`` as it is now (a moved run folder is read at its new place). Run directories
    written before the LLMD fit was split into one stage per seed (a single ``llmd`` stage)
    are read too.

    Raises:
        ValueError: naming the file, if a ``stage.json`` is unreadable or malformed.
    """
    root = Path(run_dir) / task
    metrics = stage_result(root / "evaluate")
    if metrics is None:
        return None
    llmd: dict[str, Any] = {}
    for d in sorted(root.glob("llmd-*")):
        res = stage_result(d)
        if res is not None:
            llmd[d.name.removeprefix("llmd-")] = res
    if not llmd and (old := stage_result(root / "llmd")) is not None:
        llmd = {k: v for k, v in old.items() if isinstance(v, dict)}
    scores = []
    for k in range(len(list(root.glob("scores-seed*")))):
        res = stage_result(root / f"scores-seed{k}")
        if res is None:
            break
        scores.append(res)
    executed = {}  # the R ablations (ablation-R<r>), in the order of R
    for d in sorted(root.glob("ablation-R*"), key=lambda d: int(d.name.removeprefix("ablation-R"))):
        if (res := stage_result(d)) is not None:
            executed[d.name.removeprefix("ablation-R")] = res
    return {
        "task": task,
        "train": stage_result(root / "train") or {},
        "thresholds": stage_result(root / "thresholds"),
        "acc_vmin": stage_result(root / "acc-vmin"),
        "llmd": llmd,
        "tests": [  # the main R's test rollouts (the R ablation's end in -R<r>)
            r
            for d in sorted(root.glob("rollouts-test-*"))
            if not re.search(r"-R\d+$", d.name) and (r := stage_result(d))
        ],
        "scores": scores,
        "metrics": metrics,
        "executed_ablation": executed,
        "events": [],
    }


def report_from_cache(
    run_dir: Path,
    tasks: tuple[str, ...] | None,
    out: Path | None = None,
    figures: bool = True,
    wandb_mode: str | None = None,
) -> dict[str, Any]:
    """Rebuilds the report from the finished tasks of a run directory (computes nothing).

    ``tasks`` None means the tasks the run was started with (its ``config.json``). Each task
    keeps the seeds it was run with. Tasks without a finished ``evaluate`` stage are left out
    and named in the result. The rebuilt report is logged as a
    ``report-<label>`` W&B run in the run folder's group (``wandb_mode``: offline, online or
    disabled; None: the run's own ``wandb_mode``, offline if its config has none).

    Returns:
        ``{"runs", "report": {"markdown", "html", "metrics"}, "missing": tasks left out,
        "wandb_sync": command or None}``.

    Raises:
        FileNotFoundError: if ``run_dir`` is missing or holds no finished task.
        ValueError: if ``run_dir`` or ``out`` is an existing file, or a record is malformed.
        OutputBusyError: if another process is writing the run folder.
    """
    run_dir = check_output_dir(run_dir, "--run-dir")
    if not run_dir.is_dir():
        raise FileNotFoundError(f"no run folder {run_dir}")
    out = check_output_dir(out if out is not None else run_dir / "report", "--out")
    with OutputLock(run_dir, "vlafail pipeline report"):
        return _report_from_cache(run_dir, tasks, out, figures, wandb_mode)


def _report_from_cache(
    run_dir: Path, tasks: tuple[str, ...] | None, out: Path, figures: bool, wandb_mode: str | None
) -> dict[str, Any]:
    from vlafail_rl.report.build import build_report

    config_path = run_dir / "config.json"
    config = read_json(config_path, "run config") if config_path.is_file() else {}
    if tasks is None:  # the run's own tasks, else every task folder it holds
        recorded = config.get("tasks")
        if isinstance(recorded, list) and all(isinstance(t, str) for t in recorded):
            tasks = tuple(recorded)
        else:
            tasks = tuple(sorted(d.name for d in run_dir.iterdir() if (d / "evaluate").is_dir()))
    config = _report_config(config)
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
    found = [r["task"] for r in runs]
    extra = [
        s
        for s in [_overhead_section(run_dir / "overhead.json"), stage_times_section(run_dir, found)]
        if s is not None
    ]
    paths = build_report(out, runs, config, figures, extra)
    report = {k: str(v) for k, v in paths.items()}
    mode = wandb_mode or config.get("wandb_mode") or "offline"
    sync = None
    if mode != "disabled":
        from vlafail_rl.report.wandb_runs import log_report_run

        try:
            labelled = {**config, "preset": config.get("preset") or preset_of(run_dir)}
            sync = log_report_run(run_dir, labelled, runs, report, mode)
        except Exception:
            logger.exception("W&B: logging the rebuilt report failed")
        if sync:
            logger.info("W&B (offline): %s", sync)
    return {"runs": runs, "report": report, "missing": missing, "wandb_sync": sync}
