"""Weights & Biases dashboard of a pipeline run (offline by default).

One W&B run per pipeline run: the config; every metric as a summary scalar
(``<task>/<detector>/<metric>``); the main and threshold tables as ``wandb.Table``s; PR and
PDT curves as W&B line plots; the report's figures as images; and artifacts holding each
task's LLMD statistics and thresholds and the report itself. Compare runs in the W&B UI by
grouping on the ``preset`` and ``tasks`` config keys (see docs/results.md).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["log_to_wandb"]

logger = logging.getLogger(__name__)


def _clean(v: Any) -> float | None:
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def log_to_wandb(
    run_dir: Path,
    config: Mapping[str, Any],
    runs: Sequence[Mapping[str, Any]],
    report: Mapping[str, Path],
    mode: str = "offline",
) -> str | None:
    """Logs the pipeline's results; returns the ``wandb sync`` command for offline runs."""
    import wandb

    from vlafail_rl.detectors import rank_fusion
    from vlafail_rl.metrics.pdt import pdt_curve
    from vlafail_rl.metrics.pr import pr_curve
    from vlafail_rl.pipeline.stages import load_scores

    run = wandb.init(
        project="vlafail-rl",
        name=f"pipeline-{Path(run_dir).name}",
        dir=str(run_dir),
        mode=mode,
        config=json.loads(json.dumps(dict(config), default=str)),
        job_type="pipeline",
        settings=wandb.Settings(silent=True),
    )
    try:
        columns = ["task", "detector", "aucpr", "aucpr_ci", "aucpdt", "aucpdt_ci"]
        thr_cols = ["tpr", "precision", "accuracy", "wacc", "f1", "tnr"]
        main = wandb.Table(columns=columns + thr_cols)
        for r in runs:
            doc = json.loads(Path(r["metrics"]["path"]).read_text())
            task = doc["task"]
            for det, metrics in doc["summary"].items():
                for name, stat in metrics.items():
                    if _clean(stat["mean"]) is not None:
                        run.summary[f"{task}/{det}/{name}"] = stat["mean"]
                main.add_data(
                    task,
                    det,
                    _clean(metrics["aucpr"]["mean"]),
                    _clean(metrics["aucpr"]["half_width"]),
                    _clean(metrics["aucpdt"]["mean"]),
                    _clean(metrics["aucpdt"]["half_width"]),
                    *(_clean(metrics.get(c, {}).get("mean")) for c in thr_cols),
                )
            ts = load_scores(r["scores"][0]["path"])
            curves = {d: ts.test[d] for d in ("ace", "diff", "stac", "acc", "llmd") if d in ts.test}
            curves["fail"] = rank_fusion(ts.test["llmd"], ts.test["acc"])
            pr_rows, pdt_rows = [], []
            for det, s in curves.items():
                pr = pr_curve(s, ts.failed)
                pr_rows += [
                    [det, float(x), float(y)] for x, y in zip(pr.recall, pr.precision, strict=True)
                ]
                pdt = pdt_curve(s, ts.failed)
                pdt_rows += [
                    [det, float(x), float(y)] for x, y in zip(pdt.precision, pdt.pdt, strict=True)
                ]
            pr_table = wandb.Table(data=pr_rows, columns=["detector", "recall", "precision"])
            pdt_table = wandb.Table(data=pdt_rows, columns=["detector", "precision", "pdt"])
            run.log(
                {
                    f"{task}/pr_curve": wandb.plot.line(
                        pr_table, "recall", "precision", stroke="detector", title=f"{task} PR"
                    ),
                    f"{task}/pdt_curve": wandb.plot.line(
                        pdt_table, "precision", "pdt", stroke="detector", title=f"{task} PDT"
                    ),
                }
            )
            art = wandb.Artifact(f"{task}-detectors", type="detector")
            art.add_file(r["llmd"]["seed0"]["path"], name="llmd_stats.safetensors")
            art.add_file(r["thresholds"]["path"], name="thresholds.json")
            run.log_artifact(art)
        images = {
            f"figures/{p.stem}": wandb.Image(str(p))
            for p in sorted((Path(report["markdown"]).parent / "figures").glob("*.png"))
        }
        run.log({"results": main, **images})
        rep = wandb.Artifact("report", type="report")
        for key in ("markdown", "html", "metrics"):
            rep.add_file(str(report[key]))
        run.log_artifact(rep)
        run_path = Path(run.dir).parent
    finally:
        run.finish()
    if mode == "offline":
        return f"wandb sync {run_path}"
    return None
