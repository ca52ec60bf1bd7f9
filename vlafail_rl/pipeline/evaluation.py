"""The evaluate stage: every metric of every detector on a task, per seed and over seeds,
under each episode protocol.

Thresholds are calibrated (constant conformal band) on the successful ID calibration
episodes, for each calibration-set size in ``calibration_sizes`` (the first ``n``
successful episodes); the largest size gives the main thresholded table. The test set pools
the ID test rollouts and every OOD suite's. Each protocol (:mod:`vlafail_rl.pipeline.readings`)
labels, cuts and calibrates the same stored scores its own way; ``cfg.protocol`` gives the
headline tables, and every protocol's reading adds the Time control, the common-prefix
reading, recall per suite and the ACC ablation grid.
"""

from __future__ import annotations

import logging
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
from vlafail_rl.pipeline.readings import (
    ProtocolView,
    available_protocols,
    common_prefix,
    per_suite_recall,
    protocol_view,
    time_scores,
)
from vlafail_rl.pipeline.statistics import episode_statistics

__all__ = [
    "aggregate_seeds",
    "evaluate_executed",
    "evaluate_scores",
    "evaluate_stage",
    "evaluate_view",
]

logger = logging.getLogger(__name__)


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


def evaluate_view(
    view: ProtocolView, alpha: float, calibration_sizes: Sequence[int]
) -> dict[str, Any]:
    """:func:`evaluate_scores` of one protocol's reading, plus ``"time"`` (the Time control's
    AUCPR and AUCPDT), ``"prefix"`` (threshold-free metrics on the common prefix, with
    ``"prefix_length"``), ``"per_suite"`` (:func:`per_suite_recall` at the largest size's
    thresholds) and ``"acc_grid"`` (ACC alone and FAIL with that ACC, per grid entry)."""
    grid = [d for d in view.test if d.startswith("accgrid:")]
    base = {d: v for d, v in view.test.items() if d not in grid}
    out = evaluate_scores(view.calibration, base, view.failed, alpha, calibration_sizes)
    time = time_scores(view)
    out["time"] = evaluate_detectors({"time": time}, view.failed)["time"]
    main = _main_detectors(list(base))
    prefix, length = common_prefix({**{d: base[d] for d in main}, "time": time})
    out["prefix"] = evaluate_detectors(
        {d: prefix[d] for d in [*main, "time"]}, view.failed, fail_scores=fail_scores(prefix),
        fail_members=fail_members(),
    )  # fmt: skip
    out["prefix_length"] = length
    largest = str(max(calibration_sizes))
    out["per_suite"] = per_suite_recall(view, out["thresholds"][largest], fail_members())
    rows: dict[str, Any] = {}
    n = out["num_calibration"][largest]
    for g in grid:
        scores = {**{m: base[m] for m in fail_members()}, "acc": view.test[g]}
        cal = {
            **{m: view.calibration[m][:n] for m in fail_members()},
            "acc": view.calibration[g][:n],
        }
        ts = calibrate(cal, alpha, fail_members=fail_members())
        r = evaluate_detectors(
            scores, view.failed, {m: ts[m] for m in scores}, fail_scores(scores), fail_members()
        )
        rows[g] = {"acc": r["acc"], "fail": r["fail"]}
    out["acc_grid"] = rows
    return out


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


def _aggregate_nested(per_seed: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """:func:`aggregate_seeds` one level down (``group -> detector -> metric``)."""
    return {g: aggregate_seeds([s[g] for s in per_seed]) for g in per_seed[0]}


def _reading(view: ProtocolView, seeds: list[dict[str, Any]]) -> dict[str, Any]:
    """One protocol's part of ``metrics.json``: every seed's metrics and their aggregates."""
    suites: dict[str, dict[str, float]] = {}
    for suite, failed in zip(view.suites, view.failed, strict=True):
        row = suites.setdefault(suite, {"episodes": 0, "success_rate": 0.0})
        row["episodes"] += 1
        row["success_rate"] += float(not failed)
    for row in suites.values():
        row["success_rate"] /= row["episodes"]
    return {
        "num_failed": int(view.failed.sum()),
        "suites": suites,
        "num_calibration": seeds[0]["num_calibration"],
        "thresholds": seeds[0]["thresholds"],
        "summary": aggregate_seeds([s["rows"] for s in seeds]),
        "by_size": {
            n: aggregate_seeds([s["by_size"][n] for s in seeds]) for n in seeds[0]["by_size"]
        },
        "ablations": seeds[0]["ablations"],
        "time": aggregate_seeds([{"time": s["time"]} for s in seeds])["time"],
        "prefix": aggregate_seeds([s["prefix"] for s in seeds]),
        "prefix_length": seeds[0]["prefix_length"],
        "per_suite": _aggregate_nested([s["per_suite"] for s in seeds]),
        # the grid is scored on seed 0's rollouts only (ACC has no seed; its FAIL uses LLMD
        # under seed 0's a0*)
        "acc_grid": _aggregate_nested([s["acc_grid"] for s in seeds if s["acc_grid"]])
        if seeds[0]["acc_grid"]
        else {},
        "seeds": seeds,
    }


def _protocol_readings(
    cfg: PipelineConfig, task: str, loaded: Sequence[Any]
) -> tuple[dict[str, Any], dict[str, str]]:
    """Every seed's scores read under each protocol the episodes allow: the readings, and why
    a protocol other than the headline one was left out (its test episodes one class only)."""
    metas = [*loaded[0].calibration_meta, *loaded[0].test_meta]
    protocols = available_protocols(metas)
    if cfg.protocol not in protocols:
        raise RuntimeError(
            f"{task}: the stored scores cannot be read under protocol {cfg.protocol!r} "
            "(they lack per-step success); rerun the collection stages with this version"
        )
    readings: dict[str, Any] = {}
    skipped: dict[str, str] = {}
    for protocol in protocols:
        seeds, views = [], []
        for ts in loaded:
            view = protocol_view(
                ts.calibration, ts.calibration_meta, ts.test, ts.test_meta, protocol
            )
            if view.failed.all() or not view.failed.any():
                why = (
                    f"{task} ({protocol}): the {view.failed.size} test episodes are all "
                    f"{'failures' if view.failed.all() else 'successes'}; failure-detection "
                    "metrics need both (more test episodes or harder suites)"
                )
                if protocol == cfg.protocol:
                    raise RuntimeError(why)
                logger.warning("%s: this reading is left out", why)
                skipped[protocol] = why
                break
            seeds.append(evaluate_view(view, cfg.calibration.cp_alpha, cfg.calibration.sizes))
            views.append(view)
        if protocol not in skipped:
            readings[protocol] = _reading(view, seeds)
            largest = str(max(cfg.calibration.sizes))
            readings[protocol]["episode_stats"] = episode_statistics(
                views,
                [s["thresholds"][largest] for s in seeds],
                _main_detectors(list(views[0].test)),
                fail_members(),
                cfg.calibration.cp_alpha,
                n_resamples=cfg.bootstrap_resamples,
            )
    return readings, skipped


def evaluate_stage(
    cfg: PipelineConfig, task: str, scores: list[dict[str, Any]], cache: StageCache
) -> dict[str, Any]:
    """Cached: evaluates every seed's scores and writes ``metrics.json``."""
    from vlafail_rl.data.scores import load_scores

    inputs = {
        "scores": [s["key"] for s in scores],
        "alpha": cfg.calibration.cp_alpha,
        "calibration_sizes": list(cfg.calibration.sizes),
        "protocol": cfg.protocol,
        "readings": 3,  # the version of what this stage computes
        "bootstrap_resamples": cfg.bootstrap_resamples,
        "sampling": cfg.collect.noise,
    }

    def make(d: Path) -> dict[str, Any]:
        loaded = [load_scores(s["path"]) for s in scores]
        readings, skipped = _protocol_readings(cfg, task, loaded)
        head = readings[cfg.protocol]
        doc = {
            "task": task,
            "protocol": cfg.protocol,
            "sampling": cfg.collect.noise,
            "protocols": list(readings),
            "skipped_protocols": skipped,
            "num_seeds": len(loaded),
            "num_test": len(loaded[0].test_meta),
            **{k: head[k] for k in ("num_failed", "suites", "num_calibration", "thresholds")},
            "summary": head["summary"],
            "by_size": head["by_size"],
            "ablations": head["ablations"],
            "episode_stats": head["episode_stats"],
            "acc_vmin": scores[0].get("vmin"),
            "seeds": head["seeds"],
            "readings": readings,
        }
        path = d / "metrics.json"
        atomic_write_text(path, json_dumps(doc) + "\n")
        return {"path": str(path)}

    return cache.run("evaluate", inputs, make)


def episode_scores(episodes: Sequence[Any], split: str) -> tuple[dict, list[dict[str, Any]]]:
    """The live detectors' stored scores of rollouts and the metadata the protocol readings
    need (as the scores stage stores them)."""
    from vlafail_rl.data.protocols import first_success

    live = [d.name for d in detectors("live")]
    scores: dict[str, list[np.ndarray]] = {d: [] for d in live}
    meta = []
    for e in episodes:
        for d in live:
            scores[d].append(e.steps[d].reshape(-1).double().numpy())
        meta.append(
            {
                "split": split,
                "suite": e.meta.get("suite"),
                "index": e.index,
                "success": bool(e.success),
                "length": int(e.steps["chunk"].shape[0]),
                "horizon_queries": int(e.meta["horizon_queries"]),
                "first_success": first_success(e.steps["success"]),
            }
        )
    return scores, meta


def evaluate_executed(
    cfg: PipelineConfig,
    task: str,
    executed: int,
    calib: dict[str, Any],
    tests: Sequence[dict[str, Any]],
    cache: StageCache,
) -> dict[str, Any]:
    """Cached: the live detectors' metrics (LLMD, ACC, FAIL, the Time control, recall per
    suite) on rollouts executing ``executed`` actions per query, under every protocol."""
    from vlafail_rl.data.rollouts import load_rollouts

    inputs = {
        "calibration": calib["key"],
        "tests": [t["key"] for t in tests],
        "alpha": cfg.calibration.cp_alpha,
        "calibration_sizes": list(cfg.calibration.sizes),
    }

    def make(d: Path) -> dict[str, Any]:
        cal, cal_meta = episode_scores(load_rollouts(calib["path"]), "calibration")
        test_eps = [e for t in tests for e in load_rollouts(t["path"])]
        test, test_meta = episode_scores(test_eps, "test")
        doc: dict[str, Any] = {"task": task, "executed": executed, "readings": {}}
        for protocol in available_protocols([*cal_meta, *test_meta]):
            view = protocol_view(cal, cal_meta, test, test_meta, protocol)
            if view.failed.all() or not view.failed.any() or not len(view.calibration["llmd"]):
                doc["readings"][protocol] = None  # one class only, or nothing to calibrate on
                continue
            res = evaluate_view(view, cfg.calibration.cp_alpha, cfg.calibration.sizes)
            doc["readings"][protocol] = {  # one seed: mean and an undefined half-width
                "summary": aggregate_seeds([res["rows"]]),
                "time": aggregate_seeds([{"time": res["time"]}])["time"],
                "num_failed": int(view.failed.sum()),
                "num_test": int(view.failed.size),
                "num_calibration": res["num_calibration"],
            }
        path = d / "metrics.json"
        atomic_write_text(path, json_dumps(doc) + "\n")
        return {"path": str(path)}

    return cache.run(f"ablation-R{executed}", inputs, make)
