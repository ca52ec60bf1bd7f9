"""The evaluate stage: every metric of every detector on a task, per seed and over seeds.

Thresholds are calibrated (constant conformal band) on the successful ID calibration
episodes, for each calibration-set size in ``calibration_sizes`` (the first ``n``
successful episodes); the largest size gives the main thresholded table. The test set pools
the ID test rollouts and every OOD suite's; an episode's label is failure at the horizon.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vlafail_rl._io import atomic_write_text, json_dumps
from vlafail_rl.calibration import calibrate
from vlafail_rl.detectors import detectors, fail_members, fail_scores
from vlafail_rl.metrics.confidence import seed_confidence_interval
from vlafail_rl.metrics.summary import evaluate_detectors
from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import PipelineConfig

__all__ = ["aggregate_seeds", "evaluate_scores", "evaluate_stage"]


def _main_detectors(available: Sequence[str]) -> list[str]:
    """The registered, scored detectors present in ``available``, in table order."""
    return [d.name for d in detectors(("live", "replay")) if d.name in available]


def evaluate_scores(
    calibration: dict[str, list[np.ndarray]],
    test: dict[str, list[np.ndarray]],
    failed: np.ndarray,
    alpha: float,
    calibration_sizes: Sequence[int],
) -> dict[str, Any]:
    """Metrics of one seed.

    Returns:
        ``{"rows": main table rows (at the largest calibration size), "by_size": {n: rows},
        "thresholds": {n: {detector: tau}}, "num_calibration": {n: used}, "ablations": rows}``.
    """
    main = _main_detectors(list(test))
    fused = fail_scores(test)
    n_good = len(calibration[fail_members()[0]])
    by_size: dict[str, Any] = {}
    thresholds: dict[str, Any] = {}
    used: dict[str, int] = {}
    for n in sorted(set(calibration_sizes)):
        k = min(n, n_good)
        ts = calibrate({d: calibration[d][:k] for d in main}, alpha, fail_members=fail_members())
        taus = {d: ts[d] for d in main}
        thresholds[str(n)] = taus
        used[str(n)] = k
        by_size[str(n)] = evaluate_detectors(
            {d: test[d] for d in main}, failed, taus, fused, fail_members()
        )
    largest = str(max(calibration_sizes))
    ablation_names = [d for d in test if d.startswith(("llmd_global", "acc_"))]
    ablations = {}
    if ablation_names:
        names = [*fail_members(), *ablation_names]
        ablations = evaluate_detectors({d: test[d] for d in names}, failed)
    return {
        "rows": by_size[largest],
        "by_size": by_size,
        "thresholds": thresholds,
        "num_calibration": used,
        "ablations": ablations,
    }


def _value(v: Any) -> float:
    return math.nan if v is None else float(v)


def aggregate_seeds(per_seed: Sequence[dict[str, dict[str, float]]]) -> dict[str, Any]:
    """Mean and 95% CI half-width (Student t; NaN with one seed) of every metric over seeds."""
    out: dict[str, Any] = {}
    for det in per_seed[0]:
        out[det] = {}
        for metric in per_seed[0][det]:
            values = [_value(r[det].get(metric)) for r in per_seed]
            finite = [v for v in values if math.isfinite(v)]
            if len(finite) >= 2 and len(finite) == len(values):
                ci = seed_confidence_interval(finite)
                out[det][metric] = {"mean": ci.mean, "half_width": ci.half_width}
            else:
                mean = float(np.mean(finite)) if finite else math.nan
                out[det][metric] = {"mean": mean, "half_width": math.nan}
    return out


def evaluate_stage(
    cfg: PipelineConfig, task: str, scores: list[dict[str, Any]], cache: StageCache
) -> dict[str, Any]:
    """Cached: evaluates every seed's scores and writes ``metrics.json``."""
    from vlafail_rl.data.scores import load_scores

    inputs = {
        "scores": [s["key"] for s in scores],
        "alpha": cfg.calibration.cp_alpha,
        "calibration_sizes": list(cfg.calibration.sizes),
    }

    def make(d: Path) -> dict[str, Any]:
        seeds = []
        test_meta: list[dict[str, Any]] = []
        for s in scores:
            ts = load_scores(s["path"])
            test_meta = ts.test_meta
            if ts.failed.all() or not ts.failed.any():
                raise RuntimeError(
                    f"{task}: the {ts.failed.size} test episodes are all "
                    f"{'failures' if ts.failed.all() else 'successes'}; failure-detection "
                    "metrics need both (more test episodes or harder suites)"
                )
            seeds.append(
                evaluate_scores(
                    ts.calibration,
                    ts.test,
                    ts.failed,
                    cfg.calibration.cp_alpha,
                    cfg.calibration.sizes,
                )
            )
        suites: dict[str, dict[str, float]] = {}
        for m in test_meta:
            row = suites.setdefault(m["suite"], {"episodes": 0, "success_rate": 0.0})
            row["episodes"] += 1
            row["success_rate"] += float(m["success"])
        for row in suites.values():
            row["success_rate"] /= row["episodes"]
        doc = {
            "task": task,
            "num_seeds": len(seeds),
            "num_test": len(test_meta),
            "num_failed": int(sum(not m["success"] for m in test_meta)),
            "suites": suites,
            "num_calibration": seeds[0]["num_calibration"],
            "thresholds": seeds[0]["thresholds"],
            "summary": aggregate_seeds([s["rows"] for s in seeds]),
            "by_size": {
                n: aggregate_seeds([s["by_size"][n] for s in seeds]) for n in seeds[0]["by_size"]
            },
            "ablations": seeds[0]["ablations"],
            "seeds": seeds,
        }
        path = d / "metrics.json"
        atomic_write_text(path, json_dumps(doc) + "\n")
        return {"path": str(path)}

    return cache.run("evaluate", inputs, make)
