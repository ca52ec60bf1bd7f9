"""Weights & Biases logging of a pipeline run folder: one group, logged live, with lineage.

Every W&B run made for one run folder shares a **group** (the folder's resolved path) and
**tags** (its tasks, and the preset's name when known), and is named after its kind and the
folder's *label* (the preset's name, else the folder's name): ``train-<task>-<label>`` (the
trainer's TorchRL ``WandbLogger`` run, which logs the ``<task>-checkpoint`` artifact),
``pipeline-<label>`` (created when the pipeline starts, logging each stage as it finishes and
each task's results once its ``evaluate`` stage is done), ``report-<label>`` (``vlafail
report``) and, for a checkpoint no training run of the folder logged, ``checkpoint-<task>-
<label>``. Every detector has the same summary keys (``<task>/<detector>/<metric>/mean`` and
``.../ci``; NaN and missing values are ``null``).

Offline (the default) every run lies under the run folder;
:mod:`vlafail_rl.report.wandb_offline` finds them, prints the sync command and reads them back
from their ``.wandb`` files. W&B refuses ``use_artifact`` offline, so a run records the
artifacts it uses in its config (``artifact_uses``) and in the report artifact's metadata
(``uses``). The runs, every key, and the dashboard are described in docs/dashboards.md.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlafail_rl.metrics.summary import THRESHOLD_COLUMNS
from vlafail_rl.report.wandb_offline import _has_artifact, sync_command

__all__ = [
    "METRICS",
    "PROJECT",
    "RunLabels",
    "WandbRun",
    "checkpoint_alias",
    "checkpoint_artifact",
    "checkpoint_ref",
    "log_checkpoint",
    "log_report_run",
    "run_labels",
    "suite_recall",
    "task_summary",
]

logger = logging.getLogger(__name__)

PROJECT = "vlafail-rl"
"""The W&B project every run logs to."""
METRICS = ("aucpr", "aucpdt", *THRESHOLD_COLUMNS)
"""Every detector's summary metrics, in this order (missing ones are written as null)."""
MAX_GROUP = 128
"""W&B's longest group name (its server refuses longer ones)."""
MAX_TAG = 64
"""W&B's longest tag."""


def _num(value: Any) -> float | None:
    """A finite float, or None (for None, NaN, inf and anything that is not a number)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


def _artifact_name(text: str) -> str:
    """``text`` with the characters W&B refuses in artifact names replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", text)


# --- names, group and tags ---------------------------------------------------------------


@dataclass(frozen=True)
class RunLabels:
    """Group, tags and name parts of the W&B runs of one run folder."""

    group: str
    """The run folder, resolved (past 128 characters: a digest of it and its end)."""
    label: str
    """The preset's name when known, else the run folder's name."""
    preset: str | None
    tags: tuple[str, ...]
    """The tasks, then the preset's name when known."""

    def name(self, kind: str, task: str | None = None) -> str:
        """A run's name, e.g. ``train-PickCube-quick`` or ``pipeline-quick``."""
        return "-".join(p for p in (kind, task, self.label) if p)


def run_labels(
    run_dir: str | Path, tasks: Sequence[str], config: Mapping[str, Any] | None = None
) -> RunLabels:
    """The labels of a run folder's W&B runs.

    The preset is ``config["preset"]`` when the caller knows it (the pipeline passes
    :func:`vlafail_rl.pipeline.config.preset_of`), else unknown; the label is then the folder's
    name.

    Example:
        >>> labels = run_labels("/runs/pipeline/quick", ["PickCube"], {"preset": "quick"})
        >>> labels.name("train", "PickCube"), labels.tags
        ('train-PickCube-quick', ('PickCube', 'quick'))
    """
    folder = Path(run_dir).resolve()
    preset = (config or {}).get("preset")
    if not isinstance(preset, str) or not preset:
        preset = None
    tags = tuple(dict.fromkeys(t[:MAX_TAG] for t in [*tasks, *([preset] if preset else [])]))
    return RunLabels(_group_of(folder), preset or folder.name, preset, tags)


GROUP_FILE = "wandb_group.txt"
"""Where a run folder keeps its W&B group: named once, after the folder's first path, so that
runs logged after the folder was moved or copied join the group of the runs before."""


def _group_of(folder: Path) -> str:
    """The folder's recorded W&B group; for a folder without one, its path (recorded when the
    folder exists)."""
    record = folder / GROUP_FILE
    if record.is_file():
        try:
            name = record.read_text().strip()
        except (OSError, UnicodeDecodeError):
            name = ""
        if name and len(name) <= MAX_GROUP and "\n" not in name:
            return name
        logger.warning("%s does not hold a W&B group name; using the folder's path", record)
    name = _group_name(str(folder))
    if folder.is_dir():
        from vlafail_rl._io import atomic_write_text

        try:
            atomic_write_text(record, name + "\n")
        except OSError as err:
            logger.warning("cannot record the W&B group in %s: %s", record, err)
    return name


def _group_name(path: str) -> str:
    """``path``, or (over W&B's 128 characters) a digest of it and its last characters.

    Example:
        >>> g = _group_name("/" + "a" * 200)
        >>> len(g), g[8:10]
        (128, '-…')
    """
    if len(path) <= MAX_GROUP:
        return path
    head = hashlib.sha256(path.encode()).hexdigest()[:8] + "-…"
    return head + path[len(path) - (MAX_GROUP - len(head)) :]


def checkpoint_alias(fingerprint: str) -> str:
    """The alias naming one checkpoint version: ``fp-<fingerprint>``."""
    return f"fp-{fingerprint}"


def checkpoint_ref(task: str, fingerprint: str) -> str:
    """``<task>-checkpoint:fp-<fingerprint>``: the checkpoint artifact version of a policy."""
    return f"{_artifact_name(task)}-checkpoint:{checkpoint_alias(fingerprint)}"


def checkpoint_artifact(
    task: str, checkpoint: str | Path, fingerprint: str, metadata: Mapping[str, Any] | None = None
) -> Any:
    """A ``wandb.Artifact`` (type ``model``) holding a checkpoint folder's files."""
    import wandb

    meta = {"task": task, "fingerprint": fingerprint, **_jsonable(dict(metadata or {}))}
    art = wandb.Artifact(f"{_artifact_name(task)}-checkpoint", type="model", metadata=meta)
    art.add_dir(str(checkpoint), name="checkpoint")
    return art


_LOGGED_HERE: set[tuple[str, str]] = set()
"""(W&B folder, checkpoint reference) logged by this process: its run files may not be written
yet when a later run of the process looks for the artifact."""


def log_checkpoint(
    run: Any,
    task: str,
    checkpoint: str | Path,
    fingerprint: str,
    metadata: Mapping[str, Any] | None = None,
) -> str:
    """Logs a checkpoint folder to ``run`` as ``<task>-checkpoint:fp-<fingerprint>``.

    Returns:
        The reference (:func:`checkpoint_ref`).
    """
    art = checkpoint_artifact(task, checkpoint, fingerprint, metadata)
    run.log_artifact(art, aliases=["latest", checkpoint_alias(fingerprint)])
    ref = checkpoint_ref(task, fingerprint)
    _LOGGED_HERE.add((str(Path(run.dir).resolve().parents[1]), ref))
    return ref


# --- what is logged: pure functions of metrics.json and the scores -------------------------


def _metric_names(rows: Mapping[str, Mapping[str, Any]], canonical: Sequence[str]) -> list[str]:
    extra = sorted({m for row in rows.values() for m in row} - set(canonical))
    return [*canonical, *extra]


def task_summary(doc: Mapping[str, Any]) -> dict[str, float | None]:
    """The summary values of one task's ``metrics.json`` (evaluate stage).

    Every detector gets the same keys: ``<task>/<detector>/<metric>/mean`` and ``.../ci`` for
    each metric of :data:`METRICS` (and any other the file holds), None where the value is
    missing or NaN.

    Example:
        >>> doc = {"task": "T", "num_seeds": 1, "summary": {
        ...     "ace": {"aucpr": {"mean": 0.5, "half_width": float("nan")}},
        ...     "fail": {"aucpr": {"mean": 0.9, "half_width": float("nan")},
        ...              "detection_time": {"mean": 0.3, "half_width": float("nan")}}}}
        >>> s = task_summary(doc)
        >>> s["T/ace/detection_time/mean"], s["T/fail/detection_time/mean"], s["T/ace/aucpr/ci"]
        (None, 0.3, None)
    """
    task = doc["task"]
    out: dict[str, float | None] = {
        f"{task}/{k}": _num(doc.get(k)) for k in ("num_seeds", "num_test", "num_failed")
    }
    rows = doc["summary"]
    for det, row in rows.items():
        for m in _metric_names(rows, METRICS):
            stat = row.get(m) or {}
            out[f"{task}/{det}/{m}/mean"] = _num(stat.get("mean"))
            out[f"{task}/{det}/{m}/ci"] = _num(stat.get("half_width"))
    ablations = doc.get("ablations") or {}
    for variant, row in ablations.items():
        for m in _metric_names(ablations, ("aucpr", "aucpdt")):
            out[f"{task}/ablations/{variant}/{m}"] = _num(row.get(m))
    for suite, row in (doc.get("suites") or {}).items():
        for k in ("episodes", "success_rate"):
            out[f"{task}/suites/{suite}/{k}"] = _num(row.get(k))
    return out


def suite_recall(doc: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Per test suite: episodes, failures, success rate and each detector's recall.

    Read from the evaluation document (``metrics.json``), which computes recall per suite
    once (:func:`vlafail_rl.pipeline.readings.per_suite_recall`): the share of the suite's
    failed episodes on which the detector alarms at the main calibrated threshold (the
    largest calibration size), on seed 0's scores read under the run's headline protocol;
    FAIL alarms when one of its members does. None where the suite has no failure or the
    detector no threshold.
    """
    seeds = doc.get("seeds") or [{}]
    per_suite: Mapping[str, Any] = seeds[0].get("per_suite") or {}
    rows = []
    for suite, info in (doc.get("suites") or {}).items():
        recalls = per_suite.get(suite) or {}
        counts = [int(r["failures"]) for r in recalls.values() if "failures" in r]
        episodes = int(info["episodes"])
        row: dict[str, Any] = {
            "suite": suite,
            "episodes": episodes,
            "failures": counts[0] if counts else round(episodes * (1.0 - info["success_rate"])),
            "success_rate": _num(info.get("success_rate")),
        }
        for det in doc["summary"]:
            row[det] = _num((recalls.get(det) or {}).get("recall"))
        rows.append(row)
    return rows


def _curves(scores: Any) -> dict[str, Any]:
    """Per-episode scores of every detector with scores, and FAIL's fused score."""
    from vlafail_rl.detectors import detector_names, fail_scores

    curves = {d: scores.test[d] for d in detector_names(("live", "replay")) if d in scores.test}
    curves["fail"] = fail_scores(scores.test)
    return curves


# --- the runs ---------------------------------------------------------------------------


class WandbRun:
    """One ``pipeline-<label>`` or ``report-<label>`` W&B run of a run folder.

    Use :meth:`on_stage` as the stage hook (:func:`vlafail_rl.pipeline.cache.stage_hook`),
    :meth:`log_task` and :meth:`log_report` for what it does not see, then :meth:`finish`.
    Failures while logging a stage are logged as errors and do not stop the pipeline.
    """

    def __init__(
        self,
        run_dir: str | Path,
        config: Mapping[str, Any],
        tasks: Sequence[str],
        kind: str = "pipeline",
        mode: str = "offline",
    ) -> None:
        import wandb

        self.run_dir = Path(run_dir).resolve()
        self.kind = kind
        self.mode = mode
        self.labels = run_labels(self.run_dir, tasks, config)
        self.ran_any = False
        self._stages: list[list[Any]] = []
        self._results: dict[str, dict[str, dict[str, Any]]] = {}
        self._uses: dict[str, str] = {}
        self._docs: list[dict[str, Any]] = []
        self.run = self._init(kind, None)
        labels = {"preset": self.labels.preset, "label": self.labels.label}
        self.run.config.update({**_jsonable(dict(config)), **labels}, allow_val_change=True)
        self._wandb = wandb

    def _init(self, kind: str, task: str | None) -> Any:
        import wandb

        return wandb.init(
            project=PROJECT,
            name=self.labels.name(kind, task),
            group=self.labels.group,
            tags=list(self.labels.tags),
            job_type=kind,
            dir=str(self.run_dir),
            mode=self.mode,
            reinit="create_new",
            settings=wandb.Settings(silent=True),
        )

    # stages

    def on_stage(self, event: Any) -> None:
        """The stage hook: logs the stage, and a task's results once its evaluation is done."""
        root = Path(event.root).resolve()
        task = root.name if root.parent == self.run_dir else None
        try:
            self.ran_any |= event.event == "ran"
            where = f"{task}/{event.name}" if task else event.name
            self._stages.append([task or "", event.name, event.event, event.seconds])
            self.run.summary.update(
                {f"stages/{where}/seconds": event.seconds, f"stages/{where}/event": event.event}
            )
            self.run.log(
                {
                    "stage/seconds": event.seconds,
                    "stage/ran": int(event.event == "ran"),
                    "stage/done": len(self._stages),
                }
            )
            if task is None:
                return
            results = self._results.setdefault(task, {})
            results[event.name] = event.result
            if event.name == "train":
                self.use_checkpoint(task, event.result)
            elif event.name == "evaluate":
                self.log_task(self._task_result(task))
        except Exception:
            logger.exception("W&B: logging stage %s of %s failed", event.name, root)

    def _task_result(self, task: str) -> dict[str, Any]:
        """A task's stage results in :func:`~vlafail_rl.pipeline.stages.run_task`'s layout."""
        r = self._results[task]
        scores = []
        while f"scores-seed{len(scores)}" in r:
            scores.append(r[f"scores-seed{len(scores)}"])
        return {
            "task": task,
            "train": r.get("train") or {},
            "thresholds": r.get("thresholds"),
            "llmd": {k.removeprefix("llmd-"): v for k, v in r.items() if k.startswith("llmd-")},
            "scores": scores,
            "metrics": r["evaluate"],
        }

    # the checkpoint

    def use_checkpoint(self, task: str, train: Mapping[str, Any]) -> None:
        """Records that this run uses the task's checkpoint artifact (logging it if needed).

        The artifact is the one a training run under the run folder logged; for a checkpoint
        trained elsewhere (or without W&B) a ``checkpoint-<task>-<label>`` run logs it. Online
        the run calls ``use_artifact``; offline (refused by W&B) the use is recorded in the
        config's ``artifact_uses``.
        """
        fingerprint, ckpt = train.get("fingerprint"), train.get("checkpoint")
        if not fingerprint or not ckpt:
            return
        ref = checkpoint_ref(task, fingerprint)
        name, alias = ref.split(":")
        train_dir = Path(ckpt).resolve().parent
        folders = [self.run_dir / "wandb"]  # where checkpoint runs log it
        if train_dir.is_relative_to(self.run_dir):
            folders.insert(0, train_dir / "wandb")
        if not any((str(f), ref) in _LOGGED_HERE or _has_artifact(f, name, alias) for f in folders):
            run = self._init("checkpoint", task)
            try:
                meta = {k: train.get(k) for k in ("id_success", "train_seconds")}
                log_checkpoint(run, task, ckpt, fingerprint, meta)
            finally:
                run.finish()
        self._uses[task] = ref
        self.run.config.update(
            {"artifact_uses": sorted(set(self._uses.values()))}, allow_val_change=True
        )
        if self.mode == "online":
            try:
                self.run.use_artifact(ref)
            except Exception as err:  # e.g. the training run was offline and is not synced
                logger.warning("W&B: could not use artifact %s: %s", ref, err)

    # a task's results

    def log_task(self, result: Mapping[str, Any]) -> None:
        """Logs a task's metrics, tables, curves (and, for a pipeline run, its artifacts).

        Args:
            result: the task's stage results as :func:`~vlafail_rl.pipeline.stages.run_task`
                returns them (``metrics``, ``scores``, ``train``, ``llmd``, ``thresholds``).
        """
        from vlafail_rl.data.scores import load_scores
        from vlafail_rl.metrics.pdt import pdt_curve
        from vlafail_rl.metrics.pr import pr_curve

        wandb = self._wandb
        doc = json.loads(Path(result["metrics"]["path"]).read_text())
        task = doc["task"]
        self._docs.append(doc)
        values = task_summary(doc)
        values[f"{task}/id_success"] = _num((result.get("train") or {}).get("id_success"))
        metrics = _metric_names(doc["summary"], METRICS)
        cols = ["detector", *(f"{m}{s}" for m in metrics for s in ("", "_ci"))]
        logged: dict[str, Any] = {
            f"{task}/detectors": wandb.Table(
                columns=cols,
                data=[[d, *_row_stats(row, metrics)] for d, row in doc["summary"].items()],
            )
        }
        by_size = [
            [int(n), d, *_row_stats(row, metrics)]
            for n, rows in doc.get("by_size", {}).items()
            for d, row in rows.items()
        ]
        logged[f"{task}/by_size"] = wandb.Table(columns=["n", *cols], data=by_size)
        ablations = doc.get("ablations") or {}
        if ablations:
            names = _metric_names(ablations, ("aucpr", "aucpdt"))
            logged[f"{task}/ablations"] = wandb.Table(
                columns=["variant", *names],
                data=[[v, *(_num(row.get(m)) for m in names)] for v, row in ablations.items()],
            )
        if result.get("scores"):
            ts = load_scores(result["scores"][0]["path"])
            suites = suite_recall(doc)
            for row in suites:
                values[f"{task}/suites/{row['suite']}/failures"] = row["failures"]
                for det in doc["summary"]:
                    values[f"{task}/suites/{row['suite']}/{det}/recall"] = row[det]
            suite_cols = ["suite", "episodes", "failures", "success_rate", *doc["summary"]]
            logged[f"{task}/suite_recall"] = wandb.Table(
                columns=suite_cols, data=[[row[c] for c in suite_cols] for row in suites]
            )
            pr_rows, pdt_rows = [], []
            for det, s in _curves(ts).items():
                pr = pr_curve(s, ts.failed)
                pr_rows += [
                    [det, float(x), float(y)] for x, y in zip(pr.recall, pr.precision, strict=True)
                ]
                pdt = pdt_curve(s, ts.failed)
                pdt_rows += [
                    [det, float(x), float(y)] for x, y in zip(pdt.precision, pdt.pdt, strict=True)
                ]
            pr_t = wandb.Table(data=pr_rows, columns=["detector", "recall", "precision"])
            pdt_t = wandb.Table(data=pdt_rows, columns=["detector", "precision", "pdt"])
            logged[f"{task}/pr_curve"] = wandb.plot.line(
                pr_t, "recall", "precision", stroke="detector", title=f"{task}: PR (seed 0)"
            )
            logged[f"{task}/pdt_curve"] = wandb.plot.line(
                pdt_t, "precision", "pdt", stroke="detector", title=f"{task}: PDT (seed 0)"
            )
        self.run.summary.update(values)
        self.run.log(logged)
        if self.kind == "pipeline":
            self._log_detector_artifacts(task, result)

    def _log_detector_artifacts(self, task: str, result: Mapping[str, Any]) -> None:
        wandb = self._wandb
        meta = {"task": task, "checkpoint": self._uses.get(task)}
        llmd = result.get("llmd") or {}
        if llmd:
            art = wandb.Artifact(
                f"{_artifact_name(task)}-llmd",
                type="llmd-statistics",
                metadata={**meta, "fits": sorted(llmd)},
            )
            for name, r in sorted(llmd.items()):
                art.add_file(r["path"], name=f"llmd_stats_{name}.safetensors")
            key = (llmd.get("seed0") or {}).get("key")
            self.run.log_artifact(art, aliases=["latest", *([f"key-{key}"] if key else [])])
        thresholds = result.get("thresholds")
        if thresholds:
            art = wandb.Artifact(
                f"{_artifact_name(task)}-thresholds",
                type="thresholds",
                metadata={**meta, "num_calibration": thresholds.get("num_calibration")},
            )
            art.add_file(thresholds["path"], name="thresholds.json")
            key = thresholds.get("key")
            self.run.log_artifact(art, aliases=["latest", *([f"key-{key}"] if key else [])])

    # the report

    def log_report(self, report: Mapping[str, str | Path]) -> None:
        """Logs the results table, the report's figures and the ``report-<label>`` artifact.

        The artifact's metadata lists the checkpoint artifacts it was made from (``uses``).
        """
        wandb = self._wandb
        figures = sorted((Path(report["markdown"]).parent / "figures").glob("*.png"))
        cols = ["task", "detector", *(f"{m}{s}" for m in METRICS for s in ("", "_ci"))]
        rows = [
            [doc["task"], d, *_row_stats(row, METRICS)]
            for doc in self._docs
            for d, row in doc["summary"].items()
        ]
        self.run.log(
            {
                "results": wandb.Table(columns=cols, data=rows),
                **{f"figures/{p.stem}": wandb.Image(str(p)) for p in figures},
            }
        )
        uses = sorted(set(self._uses.values()))
        art = wandb.Artifact(
            f"report-{_artifact_name(self.labels.label)}",
            type="report",
            metadata={"tasks": [d["task"] for d in self._docs], "uses": uses},
        )
        for key in ("markdown", "html", "metrics"):
            art.add_file(str(report[key]))
        for p in figures:
            art.add_file(str(p), name=f"figures/{p.name}")
        self.run.log_artifact(art)

    def finish(self, exit_code: int = 0) -> str | None:
        """Finishes the run; returns the ``wandb sync`` command when offline.

        An offline pipeline run in which no stage ran (everything was cached) holds nothing
        new: its folder is removed.
        """
        folder = Path(self.run.dir).parent
        if self._stages:
            cols = ["task", "stage", "event", "seconds"]
            self.run.log({"stages": self._wandb.Table(columns=cols, data=self._stages)})
        self.run.finish(exit_code=exit_code)
        if self.kind == "pipeline" and not self.ran_any and not exit_code:
            if self.mode == "offline":
                shutil.rmtree(folder, ignore_errors=True)
                for link in folder.parent.iterdir():  # latest-run, debug.log: now dangling
                    if link.is_symlink() and not link.exists():
                        link.unlink()
                logger.info("W&B: every stage was cached; the run was not kept")
        return sync_command(self.run_dir) if self.mode == "offline" else None


def _points(det: str, xs: Any, ys: Any) -> list[list[Any]]:
    return [[det, float(x), float(y)] for x, y in zip(xs, ys, strict=True)]


def _row_stats(row: Mapping[str, Any], metrics: Sequence[str]) -> list[float | None]:
    out: list[float | None] = []
    for m in metrics:
        stat = row.get(m) or {}
        out += [_num(stat.get("mean")), _num(stat.get("half_width"))]
    return out


def log_report_run(
    run_dir: str | Path,
    config: Mapping[str, Any],
    runs: Sequence[Mapping[str, Any]],
    report: Mapping[str, str | Path],
    mode: str = "offline",
) -> str | None:
    """Logs a rebuilt report (``vlafail report``) as a ``report-<label>`` run of the group.

    Returns:
        The ``wandb sync`` command when offline, else None.
    """
    wb = WandbRun(run_dir, config, [r["task"] for r in runs], "report", mode)
    try:
        for r in runs:
            wb.use_checkpoint(r["task"], r.get("train") or {})
            wb.log_task(r)
        wb.log_report(report)
    except BaseException:
        wb.finish(exit_code=1)
        raise
    return wb.finish()
