"""Stage ``acc-vmin``: :func:`_vmin_stage` (ACC's v_min from the demonstrations); and ACC's
ablations of the scores stage (:func:`acc_grid`, :func:`_acc_variants`)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import PipelineConfig
from vlafail_rl.pipeline.stages.results import AccVmin, Demos, Trained

if TYPE_CHECKING:
    import torch

    from vlafail_rl.detectors import ACCConfig

__all__ = ["_acc_variants", "_vmin_stage", "acc_grid"]

logger = logging.getLogger(__name__)


def _vmin_stage(cfg: PipelineConfig, demos: Demos, trained: Trained, cache: StageCache) -> AccVmin:
    """ACC's ``v_min`` of every setting that names the demonstration rule: computed once per
    task from the training demonstrations only (cached, recorded with the rule's name)."""
    if not cfg.acc.needs_demos_rule():
        return AccVmin.from_record({"rule": "fixed", "v_min": None})
    inputs = {"demos": demos.key, "train": trained.key, "rule": "median-moving-span"}

    def make(d: Path) -> dict[str, Any]:
        from vlafail_rl.data.demos import vmin_from_dataset
        from vlafail_rl.policies import load_chunked_policy

        policy, _ = load_chunked_policy(trained.checkpoint)
        value = vmin_from_dataset(demos.path, policy.chunk_length, policy.executed)
        logger.info("ACC v_min from the demonstrations: %.4g m", value)
        return {"rule": "demos: median span of the moving overlap windows", "v_min": value}

    return AccVmin.from_record(cache.run("acc-vmin", inputs, make))


def _demos_v_min(vmin: AccVmin | dict[str, Any]) -> float | None:
    return vmin.v_min if isinstance(vmin, AccVmin) else vmin["v_min"]


def acc_grid(cfg: PipelineConfig, vmin: AccVmin | dict[str, Any]) -> list[dict[str, Any]]:
    """The ACC ablation grid: every ``acc.ablation_v_min`` x ``acc.ablation_ema`` x start,
    each with the name its scores are stored under."""
    from vlafail_rl.data.config import ACC_STARTS
    from vlafail_rl.pipeline.config import VMIN_RULE

    grid = []
    for v in cfg.acc.ablation_v_min:
        label = "demos" if v == VMIN_RULE else f"{float(v):g}"
        for a in cfg.acc.ablation_ema:
            for start in ACC_STARTS:
                grid.append(
                    {
                        "name": f"accgrid:v={label};ema={a:g};start={start}",
                        "v_min_label": label,
                        "v_min": cfg.acc.metres(v, _demos_v_min(vmin)),
                        "ema": float(a),
                        "start": start,
                    }
                )
    return grid


def _acc_variants(
    cfg: PipelineConfig, chunk_ee_pos: torch.Tensor, acc: ACCConfig, grid: list[dict[str, Any]]
) -> dict:
    """ACC's ablations of one episode around the run's settings ``acc``: without velocity
    normalisation (the EMA starting at zero), at each smaller overlap of ``acc.overlaps``,
    and at every setting of the ``grid``."""
    from dataclasses import replace

    from vlafail_rl.detectors import ACCConfig

    pos = chunk_ee_pos.double()
    horizon = pos.shape[-2]
    variants = {"acc_novnorm": ACCConfig(acc.executed, ema=acc.ema, velocity_norm=False)}
    for o in sorted(set(cfg.acc.overlaps)):
        if o < horizon - acc.executed:
            variants[f"acc_O{o}"] = replace(acc, overlap=o)
    for g in grid:
        variants[g["name"]] = replace(acc, v_min=g["v_min"], ema=g["ema"], start=g["start"])
    return {name: _acc_of(pos, c) for name, c in variants.items()}


def _acc_of(pos: torch.Tensor, c: ACCConfig) -> torch.Tensor:
    from vlafail_rl.detectors import acc_scores

    return acc_scores(pos, c.executed, c.overlap, c.v_min, c.ema, c.velocity_norm, c.start)
