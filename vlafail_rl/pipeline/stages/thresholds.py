"""Stage ``thresholds``: :func:`_thresholds_stage` (conformal thresholds of every live
detector from the successful calibration rollouts)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import PipelineConfig
from vlafail_rl.pipeline.stages.results import Collection, Thresholds, coerce

__all__ = ["_calibration_episodes", "_thresholds_stage"]


def _calibration_episodes(cfg: PipelineConfig, path: str | Path) -> list[Any]:
    from vlafail_rl.data.rollouts import load_rollouts

    good = [e for e in load_rollouts(path) if e.success]
    return good[: max(cfg.calibration.sizes)]


def _thresholds_stage(
    cfg: PipelineConfig, calib: Collection | dict[str, Any], cache: StageCache
) -> Thresholds:
    """Cached: conformal thresholds of every live detector at ``calibration.cp_alpha``.

    Raises:
        RuntimeError: if the successful calibration episodes are too few for a finite
            threshold at that level (FAIL would never alarm), giving how many were found and
            how many are needed.
    """
    from vlafail_rl.calibration import min_calibration_size
    from vlafail_rl.data.rollouts import calibrate_rollouts

    calib = coerce(Collection, calib)
    inputs = {
        "calibration": calib.key,
        "alpha": cfg.calibration.cp_alpha,
        "n": max(cfg.calibration.sizes),
    }

    def make(d: Path) -> dict[str, Any]:
        good = _calibration_episodes(cfg, calib.path)
        need = min_calibration_size(cfg.calibration.cp_alpha)
        if len(good) < need:
            why = (
                "the policy never succeeds in distribution (train longer?)"
                if not good
                else "with fewer, the thresholds are infinite and FAIL never alarms"
            )
            raise RuntimeError(
                f"{len(good)} successful calibration rollouts in {calib.path} (of "
                f"collect.calibration_rollouts={cfg.collect.calibration_rollouts}); conformal "
                f"thresholds at cp_alpha={cfg.calibration.cp_alpha} need at least {need}: {why}. "
                "Raise collect.calibration_rollouts (or calibration.cp_alpha)"
            )
        # every live detector, bound to the checkpoint, LLMD statistics and ACC settings
        ts = calibrate_rollouts(good, cfg.calibration.cp_alpha, source=calib.path)
        path = ts.save(d / "thresholds.json")
        return {"path": str(path), "num_calibration": len(good)}

    return Thresholds.from_record(cache.run("thresholds", inputs, make))
