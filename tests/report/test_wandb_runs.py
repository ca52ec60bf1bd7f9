"""W&B runs of a pipeline run folder, read back from the offline ``.wandb`` files.

A fake pipeline (real stage cache, stage hook, train stage, evaluate stage, report and W&B
logging; fake checkpoint, LLMD statistics and scores instead of demos, training and rollouts)
runs in seconds; the tests read what W&B wrote offline and check the group, tags and names,
the stage-by-stage logging, the summary keys, the tables, the artifacts and their lineage, and
the sync command.
"""

from __future__ import annotations

import json
import math
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from vlafail_rl.pipeline import PipelineConfig, run_pipeline
from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import CalibrationSettings, CollectSettings
from vlafail_rl.report.wandb_offline import group_runs, read_offline_run, wandb_dirs
from vlafail_rl.report.wandb_runs import METRICS, WandbRun, checkpoint_ref

TASK = "PushCube"
DETECTORS = ["ace", "diff", "stac", "acc", "llmd", "fail"]
FINGERPRINT = "0123456789abcdef"
STEPS = 10
WAIT = 60.0
"""Seconds to wait for W&B to write the run files (it writes them after finish returns)."""
# (suite, failed) of the test episodes: both classes in the pool, no failure in suite "easy"
TESTS = [("id", f) for f in (0, 0, 0, 0, 1, 1)] + [("heavy", f) for f in (0, 0, 1, 1, 1, 1)]


def _episode(rng: np.random.Generator, failed: bool, seed: int, ablations: bool) -> dict:
    drift = np.where(np.arange(STEPS) >= 4, 3.0, 0.0) if failed else np.zeros(STEPS)
    s = {
        "llmd": rng.normal(0, 0.3, STEPS) + drift + 0.01 * seed,
        "acc": rng.normal(0, 0.3, STEPS) + drift,
        "ace": rng.uniform(0, 1, STEPS),  # below its calibrated threshold: never alarms
        "diff": rng.normal(0, 1, STEPS) + 0.5 * drift,
        "stac": rng.normal(0, 1, STEPS),
    }
    if ablations:
        s.update(llmd_global=s["llmd"] * 0.9, acc_novnorm=s["acc"] + 0.1, acc_O2=s["acc"] * 1.1)
    return s


def _write_scores(path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    tensors, meta = {}, []
    episodes = [("calibration", "id", False)] * 5 + [("test", s, bool(f)) for s, f in TESTS]
    for k, (split, suite, failed) in enumerate(episodes):
        scores = _episode(rng, failed, seed, ablations=seed == 0)
        if split == "calibration":
            scores["ace"] = scores["ace"] + 10.0
        for name, v in scores.items():
            tensors[f"{k}/{name}"] = torch.as_tensor(v, dtype=torch.float64)
        meta.append({"split": split, "suite": suite, "index": k, "seed": k, "success": not failed})
    save_file(tensors, str(path), metadata={"episodes": json.dumps(meta)})


def _fake_train(cfg, progress: bool = True) -> dict:
    """The trainer with its W&B logging but no data: TorchRL loggers, a fake checkpoint."""
    from vlafail_rl.training import trainer

    ckpt = Path(cfg.out) / "checkpoint"
    ckpt.mkdir(parents=True)
    (ckpt / "config.json").write_text("{}")
    (ckpt / "model.safetensors").write_bytes(b"weights")
    loggers = trainer._make_loggers(cfg)
    for step, loss in enumerate((1.0, 0.5)):
        trainer._log(loggers, {"train/loss": loss, "train/lr": 1e-3}, step)
    summary = {
        "task": cfg.task,
        "data": str(cfg.data),
        "checkpoint": str(ckpt),
        "fingerprint": FINGERPRINT,
        "id_success": 0.5,
        "train_seconds": 1.0,
        "first_loss": 1.0,
        "last_loss": 0.5,
    }
    trainer._finish_loggers(loggers, cfg, summary)
    return summary


def _fake_run_task(cfg: PipelineConfig, task: str) -> dict:
    """``run_task``'s stages through the real cache (so the stage hook sees them)."""
    from vlafail_rl.pipeline.evaluation import evaluate_stage
    from vlafail_rl.pipeline.stages import _train_stage

    cache = StageCache(cfg.run_dir / task)

    def write(name: str, content: bytes):
        def make(d: Path) -> dict:
            (d / name).write_bytes(content)
            return {"path": str(d / name)}

        return make

    demos = cache.run("demos", {"task": task}, lambda d: {"path": str(d)})
    trained = _train_stage(cfg, task, demos, cache).as_record()
    llmd = {
        f"seed{s}": cache.run(f"llmd-seed{s}", {"s": s}, write("llmd_stats.safetensors", b"s"))
        for s in range(cfg.seeds)
    }
    llmd["global"] = cache.run("llmd-global", {}, write("llmd_stats.safetensors", b"g"))
    thresholds = cache.run("thresholds", {}, write("thresholds.json", b"{}"))
    tests = [
        cache.run(f"rollouts-test-{s}", {"s": s}, lambda d: {"path": str(d)})
        for s in ("id", "heavy")
    ]

    def scores_stage(seed: int) -> dict:
        def make(d: Path) -> dict:
            _write_scores(d / "scores.safetensors", seed)
            return {"path": str(d / "scores.safetensors")}

        return cache.run(f"scores-seed{seed}", {"seed": seed}, make)

    scores = [scores_stage(s) for s in range(cfg.seeds)]
    metrics = evaluate_stage(cfg, task, scores, cache)
    return {
        "task": task,
        "train": trained,
        "thresholds": thresholds,
        "llmd": llmd,
        "tests": tests,
        "scores": scores,
        "metrics": metrics,
        "events": list(cache.events),
    }


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wandb")
    with pytest.MonkeyPatch.context() as mp:
        # artifact staging copies and W&B's settings stay in the test's folder
        mp.setenv("WANDB_DATA_DIR", str(tmp / "wandb-data"))
        mp.setenv("WANDB_CACHE_DIR", str(tmp / "wandb-cache"))
        mp.setenv("WANDB_CONFIG_DIR", str(tmp / "wandb-config"))
        mp.delenv("WANDB_MODE", raising=False)
        mp.setattr("vlafail_rl.training.train", _fake_train)
        mp.setattr("vlafail_rl.pipeline.run.run_task", _fake_run_task)
        cfg = PipelineConfig(
            tasks=(TASK,),
            run_dir=tmp / "quick",  # named after a preset: the runs are labelled "quick"
            collect=CollectSettings(calibration_rollouts=10),
            calibration=CalibrationSettings(cp_alpha=0.5, sizes=(2, 5)),
            seeds=2,
            figures=True,
            wandb_mode="offline",
        )
        result = run_pipeline(cfg)
        yield cfg, result, mp


def _runs(cfg, job_type: str) -> list:
    return [r for r in group_runs(cfg.run_dir, wait=WAIT) if r.job_type == job_type]


def test_every_run_shares_the_group_and_tags_and_is_named_after_task_and_preset(pipeline):
    cfg, _, _ = pipeline
    runs = group_runs(cfg.run_dir, wait=WAIT)
    assert {r.name for r in runs} >= {"train-PushCube-quick", "pipeline-quick"}
    for r in runs:
        assert r.group == str(cfg.run_dir.resolve())
        assert r.tags == (TASK, "quick")
        assert r.project == "vlafail-rl"
    (train,) = _runs(cfg, "train")
    assert train.name == "train-PushCube-quick"
    # TorchRL's WandbLogger: the loss curve, and the training run's W&B folder in the run folder
    assert [h["train/loss"] for h in train.history if "train/loss" in h] == [1.0, 0.5]
    assert train.path.is_relative_to(cfg.run_dir.resolve() / TASK / "train")
    assert train.summary["id_success"] == 0.5
    (pipe,) = _runs(cfg, "pipeline")
    assert pipe.config["preset"] == "quick" and pipe.config["tasks"] == [TASK]


def test_the_pipeline_run_logs_each_stage_as_it_finishes(pipeline):
    cfg, result, _ = pipeline
    (pipe,) = _runs(cfg, "pipeline")
    done = [h["stage/done"] for h in pipe.history if "stage/done" in h]
    assert done == list(range(1, len(result["events"]) + 1))
    for stage in ("demos", "train", "llmd-seed0", "scores-seed1", "evaluate"):
        assert pipe.summary[f"stages/{TASK}/{stage}/event"] == "ran"
        assert pipe.summary[f"stages/{TASK}/{stage}/seconds"] >= 0
    assert pipe.summary["stages/report/event"] == "ran"
    # the task's metrics come with its evaluate stage, before the report stage finished
    keys = [set(h) for h in pipe.history]
    metrics_row = next(i for i, k in enumerate(keys) if f"{TASK}/detectors" in k)
    report_row = len(keys) - 1 - [("stage/done" in k) for k in keys][::-1].index(True)
    assert metrics_row < report_row
    _, stages = pipe.table("stages")
    assert [row[:3] for row in stages][-1] == ["", "report", "ran"]


def test_every_detector_has_the_same_summary_keys_with_means_and_cis(pipeline):
    cfg, _, _ = pipeline
    (pipe,) = _runs(cfg, "pipeline")
    s = pipe.summary
    per_detector = {
        d: {k.removeprefix(f"{TASK}/{d}/") for k in s if k.startswith(f"{TASK}/{d}/")}
        for d in DETECTORS
    }
    want = {f"{m}/{stat}" for m in METRICS for stat in ("mean", "ci")}
    assert all(keys == want for keys in per_detector.values()), per_detector
    # ACE never alarms: no detection time (NaN), written as null like any missing value
    assert s[f"{TASK}/ace/detection_time/mean"] is None
    assert s[f"{TASK}/ace/detection_time/ci"] is None
    assert s[f"{TASK}/ace/tpr/mean"] == 0.0
    # two seeds: CI half-widths where the metric varies, 0 where it does not
    doc = json.loads(Path(pipeline[1]["runs"][0]["metrics"]["path"]).read_text())
    for d in DETECTORS:
        stat = doc["summary"][d]["aucpdt"]
        assert s[f"{TASK}/{d}/aucpdt/mean"] == pytest.approx(stat["mean"])
        assert s[f"{TASK}/{d}/aucpdt/ci"] == pytest.approx(stat["half_width"])
    assert s[f"{TASK}/llmd/aucpdt/ci"] is not None
    for variant in ("llmd", "acc", "llmd_global", "acc_novnorm", "acc_O2"):
        for m in ("aucpr", "aucpdt"):
            assert isinstance(s[f"{TASK}/ablations/{variant}/{m}"], float)
    assert s[f"{TASK}/num_test"] == len(TESTS) and s[f"{TASK}/num_seeds"] == 2


def _brute_recall(scores, failed, tau) -> float:
    flagged = [max(e) > tau for e, f in zip(scores, failed, strict=True) if f]
    return sum(flagged) / len(flagged)


def test_tables_per_suite_recall_ablations_and_curves(pipeline):
    cfg, result, _ = pipeline
    from vlafail_rl.data.scores import load_scores

    (pipe,) = _runs(cfg, "pipeline")
    doc = json.loads(Path(result["runs"][0]["metrics"]["path"]).read_text())
    ts = load_scores(result["runs"][0]["scores"][0]["path"])
    taus = doc["thresholds"]["5"]
    cols, rows = pipe.table(f"{TASK}/suite_recall")
    assert cols == ["suite", "episodes", "failures", "success_rate", *DETECTORS]
    by_suite = {r[0]: dict(zip(cols, r, strict=True)) for r in rows}
    assert set(by_suite) == {"id", "heavy"}
    for suite, row in by_suite.items():
        idx = [i for i, m in enumerate(ts.test_meta) if m["suite"] == suite]
        failed = [bool(ts.failed[i]) for i in idx]
        assert row["episodes"] == len(idx) and row["failures"] == sum(failed)
        for d in ("ace", "diff", "stac", "acc", "llmd"):
            want = _brute_recall([ts.test[d][i] for i in idx], failed, taus[d])
            assert row[d] == pytest.approx(want)
            assert pipe.summary[f"{TASK}/suites/{suite}/{d}/recall"] == pytest.approx(want)
        fail = [
            max(a > taus["llmd"] or b > taus["acc"] for a, b in zip(ll, ac, strict=True))
            for ll, ac, f in zip(
                [ts.test["llmd"][i] for i in idx],
                [ts.test["acc"][i] for i in idx],
                failed,
                strict=True,
            )
            if f
        ]
        assert row["fail"] == pytest.approx(sum(fail) / len(fail))
    cols, rows = pipe.table(f"{TASK}/ablations")
    assert cols == ["variant", "aucpr", "aucpdt"]
    assert {r[0] for r in rows} == {"llmd", "acc", "llmd_global", "acc_novnorm", "acc_O2"}
    cols, rows = pipe.table(f"{TASK}/pr_curve_table")
    assert cols == ["detector", "recall", "precision"] and {r[0] for r in rows} == set(DETECTORS)
    cols, rows = pipe.table(f"{TASK}/pdt_curve_table")
    assert cols == ["detector", "precision", "pdt"] and {r[0] for r in rows} == set(DETECTORS)
    cols, rows = pipe.table(f"{TASK}/detectors")
    assert [r[0] for r in rows] == DETECTORS and len(cols) == 1 + 2 * len(METRICS)
    assert all(v is None or math.isfinite(v) for r in rows for v in r[1:])  # no NaN in tables
    assert any(k.startswith("figures/") for k in pipe.summary)  # the report's PNG figures


def test_artifacts_checkpoint_statistics_thresholds_report_with_lineage(pipeline):
    cfg, result, _ = pipeline
    ref = checkpoint_ref(TASK, FINGERPRINT)
    (train,) = _runs(cfg, "train")
    (ckpt,) = [a for a in train.artifacts if a["type"] == "model"]
    assert f"{ckpt['name']}:fp-{FINGERPRINT}" == ref and "fp-" + FINGERPRINT in ckpt["aliases"]
    assert set(ckpt["files"]) == {"checkpoint/config.json", "checkpoint/model.safetensors"}
    assert ckpt["metadata"]["fingerprint"] == FINGERPRINT
    (pipe,) = _runs(cfg, "pipeline")
    assert pipe.config["artifact_uses"] == [ref]  # use_artifact is refused offline
    arts = {a["name"]: a for a in pipe.artifacts if a["type"] != "run_table"}  # tables are too
    assert set(arts) == {f"{TASK}-llmd", f"{TASK}-thresholds", "report-quick"}
    llmd = arts[f"{TASK}-llmd"]
    assert set(llmd["files"]) == {
        "llmd_stats_seed0.safetensors",
        "llmd_stats_seed1.safetensors",
        "llmd_stats_global.safetensors",
    }
    assert llmd["metadata"]["checkpoint"] == ref
    assert arts[f"{TASK}-thresholds"]["metadata"]["checkpoint"] == ref
    key = result["runs"][0]["thresholds"]["key"]
    assert f"key-{key}" in arts[f"{TASK}-thresholds"]["aliases"]
    report = arts["report-quick"]
    assert report["metadata"]["uses"] == [ref] and report["metadata"]["tasks"] == [TASK]
    assert {"report.md", "report.html", "metrics.json"} <= set(report["files"])
    assert f"figures/{TASK}_curves.png" in report["files"]
    # no checkpoint run: the training run of the folder logged the checkpoint
    assert not _runs(cfg, "checkpoint")


def _wandb_sync_dry_run(command: str) -> str:
    """What W&B would upload for ``command``: ``wandb sync --dry-run``, or, from wandb 0.29
    on (where ``wandb sync`` reroutes to ``wandb beta sync`` and lost ``--dry-run``), the
    same with ``wandb beta sync``."""
    args = shlex.split(command)
    assert args[:2] == ["wandb", "sync"]
    exe = str(Path(sys.executable).parent / "wandb")
    out = subprocess.run([exe, "sync", "--dry-run", *args[2:]], capture_output=True, text=True)
    if out.returncode != 0 and "No such option" in out.stderr:
        out = subprocess.run(
            [exe, "beta", "sync", "--dry-run", *args[2:]], capture_output=True, text=True
        )
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout + out.stderr


def test_the_sync_command_uploads_every_run_of_the_group(pipeline):
    cfg, result, _ = pipeline
    assert result["wandb_sync"] == (cfg.run_dir / "wandb_sync.txt").read_text().strip()
    dirs = [Path(p) for p in shlex.split(result["wandb_sync"])[2:]]
    assert dirs == wandb_dirs(cfg.run_dir)
    assert cfg.run_dir.resolve() / TASK / "train" / "wandb" in dirs
    out = _wandb_sync_dry_run(result["wandb_sync"])
    assert f"Would sync {len(group_runs(cfg.run_dir, wait=WAIT))} run(s)" in out, out


def test_a_fully_cached_rerun_keeps_no_new_run_and_the_same_sync_file(pipeline, tmp_path):
    cfg, _, _ = pipeline
    before = [r.path for r in group_runs(cfg.run_dir, wait=WAIT)]
    sync_file = cfg.run_dir / "wandb_sync.txt"
    mtime = sync_file.stat().st_mtime_ns
    again = run_pipeline(cfg)
    assert all(ev == "skipped" for _, ev in again["events"])
    assert [r.path for r in group_runs(cfg.run_dir, wait=WAIT)] == before
    assert sync_file.stat().st_mtime_ns == mtime
    assert again["wandb_sync"] == sync_file.read_text().strip()
    # no link left pointing at the removed run: the folder can be copied
    assert not [p for p in (cfg.run_dir / "wandb").iterdir() if p.is_symlink() and not p.exists()]
    shutil.copytree(cfg.run_dir, tmp_path / "copy")


def test_a_rebuilt_report_is_a_run_of_the_same_group(pipeline):
    cfg, _, _ = pipeline
    from vlafail_rl.pipeline.run import report_from_cache

    out = report_from_cache(cfg.run_dir, (TASK,), cfg.run_dir / "again", figures=False)
    (report,) = _runs(cfg, "report")
    assert report.name == "report-quick" and report.tags == (TASK, "quick")
    assert report.group == str(cfg.run_dir.resolve())
    (pipe,) = _runs(cfg, "pipeline")
    metric_keys = {k for k in pipe.summary if k.startswith(f"{TASK}/")}
    assert metric_keys <= set(report.summary)
    ref = checkpoint_ref(TASK, FINGERPRINT)
    assert report.config["artifact_uses"] == [ref]
    (art,) = [a for a in report.artifacts if a["type"] == "report"]
    assert art["name"] == "report-quick" and art["metadata"]["uses"] == [ref]
    assert f"Would sync {len(group_runs(cfg.run_dir, wait=WAIT))} run(s)" in _wandb_sync_dry_run(
        out["wandb_sync"]
    )


def test_a_report_rebuilt_in_a_moved_run_folder_joins_the_runs_group(pipeline, tmp_path):
    """The failure prevented: after the run folder was moved, `vlafail report` logged to a new
    W&B group (the folder's new path) while the training and pipeline runs kept the old one."""
    cfg, _, _ = pipeline
    from vlafail_rl.pipeline.run import report_from_cache

    moved = tmp_path / "moved" / cfg.run_dir.name
    shutil.copytree(cfg.run_dir, moved)
    result = report_from_cache(moved, None, moved / "again", figures=False)
    assert result["missing"] == []  # the run's own tasks, not every task of the package
    groups = {r.group for r in group_runs(moved, wait=WAIT)}
    assert groups == {str(cfg.run_dir.resolve())}, groups
    jobs = [r.job_type for r in group_runs(moved, wait=WAIT)]
    assert "pipeline" in jobs and "report" in jobs


def test_a_checkpoint_from_outside_the_run_folder_is_logged_by_a_checkpoint_run(pipeline, tmp_path):
    cfg, _, _ = pipeline
    ckpt = tmp_path / "elsewhere" / "checkpoint"
    ckpt.mkdir(parents=True)
    (ckpt / "config.json").write_text("{}")
    # a pipeline run in which no stage ran is not kept: only the checkpoint run is added
    for _ in range(2):  # the second time, the checkpoint run's artifact is found
        wb = WandbRun(cfg.run_dir, cfg.to_dict(), cfg.tasks, "pipeline", "offline")
        wb.use_checkpoint(TASK, {"checkpoint": str(ckpt), "fingerprint": "f" * 16})
        wb.finish()
    (run,) = _runs(cfg, "checkpoint")
    assert run.name == "checkpoint-PushCube-quick" and run.group == str(cfg.run_dir.resolve())
    (art,) = [a for a in run.artifacts if a["type"] == "model"]
    assert art["name"] == f"{TASK}-checkpoint" and "fp-" + "f" * 16 in art["aliases"]


def test_a_corrupt_run_file_is_refused_naming_it(pipeline, tmp_path):
    cfg, _, _ = pipeline
    (train,) = _runs(cfg, "train")
    (src,) = train.path.glob("*.wandb")
    data = bytearray(src.read_bytes())
    first = int.from_bytes(data[11:13], "little")  # the first record's length
    data[14 + first // 2] ^= 0xFF  # a byte of its data
    bad = tmp_path / "run-x.wandb"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"run-x\.wandb"):
        read_offline_run(bad)
    bad.write_bytes(b"not a run")
    with pytest.raises(ValueError, match="not a W&B run file"):
        read_offline_run(bad)


def _script():
    import importlib.util

    path = Path(__file__).resolve().parents[2] / "scripts" / "wandb_dashboard.py"
    spec = importlib.util.spec_from_file_location("wandb_dashboard", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module's annotations
    spec.loader.exec_module(module)
    return module


def test_the_dashboard_definition_names_only_logged_keys(pipeline, tmp_path):
    cfg, _, _ = pipeline
    out = tmp_path / "dashboard.json"
    spec = _script().main([str(cfg.run_dir), "--out", str(out)])
    assert json.loads(out.read_text()) == spec
    assert spec["group"] == str(cfg.run_dir.resolve()) and spec["project"] == "vlafail-rl"
    (section,) = spec["sections"]
    assert section["task"] == TASK and section["detectors"] == DETECTORS
    (pipe,) = _runs(cfg, "pipeline")
    bars = [p for p in section["panels"] if p["kind"] == "bar"]
    assert [p["metrics"] for p in bars] == [
        [f"{TASK}/{d}/{m}/mean" for d in DETECTORS] for m in ("aucpdt", "aucpr")
    ]
    assert all(k in pipe.summary for p in bars for k in p["metrics"])
    lines = [p for p in section["panels"] if p["kind"] == "line"]
    assert [p["table"] for p in lines] == [f"{TASK}/pr_curve_table", f"{TASK}/pdt_curve_table"]
    for p in lines:
        cols, _ = pipe.table(p["table"])
        assert {p["x"], p["y"], p["stroke"]} <= set(cols)
    tables = [p["table"] for p in section["panels"] if p["kind"] == "table"]
    assert tables == [f"{TASK}/suite_recall", f"{TASK}/detectors"]


class _Call:
    """Stands in for a wandb_workspaces class: records its arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs

    def __eq__(self, other):  # expr.Metric(...) == value: a filter
        return ("==", self.args[0], other)

    __hash__ = None


def test_the_report_builder_maps_each_panel_to_a_wandb_workspaces_panel(pipeline, monkeypatch):
    import types

    cfg, _, _ = pipeline
    spec = _script().dashboard_spec(group_runs(cfg.run_dir, wait=WAIT))
    names = ("Runset", "H1", "H2", "P", "PanelGrid", "BarPlot", "CustomChart", "Report")
    wr = types.SimpleNamespace(**{n: type(n, (_Call,), {}) for n in names})
    wr.WeavePanelSummaryTable = type("WeavePanelSummaryTable", (_Call,), {})
    expr = types.SimpleNamespace(Metric=_Call)
    root = types.ModuleType("wandb_workspaces")
    reports = types.ModuleType("wandb_workspaces.reports")
    root.reports, reports.v2, root.expr = reports, wr, expr
    for name, mod in (
        ("wandb_workspaces", root),
        ("wandb_workspaces.reports", reports),
        ("wandb_workspaces.reports.v2", wr),
        ("wandb_workspaces.expr", expr),
    ):
        monkeypatch.setitem(sys.modules, name, mod)
    report = _script().build_report(spec)
    assert report.kwargs["project"] == "vlafail-rl" and report.kwargs["title"] == spec["title"]
    h2, grid = report.kwargs["blocks"][2:4]
    assert h2.args == (TASK,)
    (runset,) = grid.kwargs["runsets"]
    assert ("==", "Group", str(cfg.run_dir.resolve())) in runset.kwargs["filters"]
    kinds = [type(p).__name__ for p in grid.kwargs["panels"]]
    assert kinds == [
        "BarPlot",
        "BarPlot",
        "CustomChart",
        "CustomChart",
        *["WeavePanelSummaryTable"] * 2,
    ]
    chart = grid.kwargs["panels"][2]
    assert chart.kwargs["query"] == {"summaryTable": {"tableKey": f"{TASK}/pr_curve_table"}}
    assert chart.kwargs["chart_name"] == "wandb/line/v0"


def test_the_dashboards_doc_example_runs_on_a_run_folder(pipeline, capsys):
    """docs/dashboards.md's example, on this test's run folder and task in place of the
    quick run's ``runs/pipeline/quick`` and PickCube."""
    import re

    cfg, _, _ = pipeline
    doc = Path(__file__).resolve().parents[2] / "docs" / "dashboards.md"
    (block,) = re.findall(r"```python\n(.*?)```", doc.read_text(), flags=re.S)
    code = block.replace("runs/pipeline/quick", str(cfg.run_dir)).replace("PickCube", TASK)
    scope: dict = {}
    exec(compile(code, str(doc), "exec"), scope)
    printed = capsys.readouterr().out
    assert str(cfg.run_dir.resolve()) in printed and "quick" in printed
    assert "suite" in scope["columns"] and scope["rows"]


def test_the_old_module_name_still_works_with_a_deprecation_warning():
    import vlafail_rl.report.dashboard as old
    from vlafail_rl.report import wandb_offline, wandb_runs

    with pytest.warns(DeprecationWarning, match="wandb_offline"):
        assert old.group_runs is wandb_offline.group_runs
    with pytest.warns(DeprecationWarning, match="wandb_runs"):
        assert old.WandbRun is wandb_runs.WandbRun
    with pytest.raises(AttributeError, match="no_such_name"):
        old.no_such_name  # noqa: B018
