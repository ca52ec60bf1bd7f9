"""A task's stages in order: :func:`run_task`, and the R ablation's stage ``ablation-R<r>``
(:func:`_executed_ablation`)."""

from __future__ import annotations

from typing import Any

from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import PipelineConfig
from vlafail_rl.pipeline.stages.acc import _vmin_stage
from vlafail_rl.pipeline.stages.collect import _Rollouts
from vlafail_rl.pipeline.stages.demos import _demos_stage
from vlafail_rl.pipeline.stages.llmd import _llmd_stage
from vlafail_rl.pipeline.stages.scores import _scores_stage
from vlafail_rl.pipeline.stages.thresholds import _thresholds_stage
from vlafail_rl.pipeline.stages.train import _train_stage

__all__ = ["_executed_ablation", "run_task"]


def run_task(cfg: PipelineConfig, task: str) -> dict[str, Any]:
    """Runs (or skips, when cached) every stage of one task; returns their results (each
    stage's record, the layout the run record, the report and the dashboard read)."""
    from vlafail_rl.pipeline.evaluation import evaluate_stage

    cache = StageCache(cfg.run_dir / task)
    demos = _demos_stage(cfg, task, cache)
    trained = _train_stage(cfg, task, demos, cache)
    llmd = _llmd_stage(cfg, demos, trained, cache)
    vmin = _vmin_stage(cfg, demos, trained, cache)
    rollouts = _Rollouts(cfg, task, trained, llmd, vmin, cache)
    calib = rollouts.calibration()
    thresholds = _thresholds_stage(cfg, calib, cache)
    tests = rollouts.tests(thresholds)
    scores = [
        _scores_stage(cfg, s, trained, llmd, calib, tests, vmin, cache) for s in range(cfg.seeds)
    ]
    metrics = evaluate_stage(cfg, task, [s.as_record() for s in scores], cache)
    executed = _executed_ablation(cfg, task, rollouts, cache)
    return {
        "task": task,
        "train": trained.as_record(),
        "thresholds": thresholds.as_record(),
        "acc_vmin": vmin.as_record(),
        "llmd": llmd.as_record(),
        "tests": [t.as_record() for t in tests],
        "scores": [s.as_record() for s in scores],
        "metrics": metrics,
        "executed_ablation": executed,
        "events": list(cache.events),
    }


def _executed_ablation(
    cfg: PipelineConfig, task: str, rollouts: _Rollouts, cache: StageCache
) -> dict[str, Any]:
    """For each R in ``collect.ablation_executed``: the same checkpoint executing R actions
    per query (a longer or shorter overlap H - R), its own calibration and test rollouts
    (same seeds as the main ones) and the live detectors' metrics under both protocols
    (cached ``ablation-R<r>``)."""
    from vlafail_rl.pipeline.evaluation import evaluate_executed

    out: dict[str, Any] = {}
    for r in cfg.collect.ablation_executed:
        calib = rollouts.calibration(executed=r).as_record()
        tests = [t.as_record() for t in rollouts.tests(executed=r)]
        out[str(r)] = evaluate_executed(cfg, task, r, calib, tests, cache)
    return out
