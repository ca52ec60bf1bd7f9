"""The pipeline end to end on a tiny real setting (real demos, training, simulator, collectors),
its cache (a second run recomputes nothing; a changed input reruns only what depends on it),
and the benchmark script that publishes the report."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from vlafail_rl.calibration import ThresholdSet, calibrate
from vlafail_rl.data.rollouts import load_rollouts
from vlafail_rl.data.scores import load_scores
from vlafail_rl.pipeline import PipelineConfig, run_pipeline
from vlafail_rl.pipeline.config import (
    ACCSettings,
    BaselineSettings,
    CalibrationSettings,
    CollectSettings,
    DemoSettings,
    TrainSettings,
)
from vlafail_rl.training import PolicyArch

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]

# Small enough for CI, trained enough that the policy sometimes succeeds (so calibration has
# successful episodes and the test set holds both classes).
TINY = dict(
    tasks=("PushCube",),
    demos=DemoSettings(num=12),
    train=TrainSettings(
        steps=1500, batch_size=64, eval_episodes=2, arch=PolicyArch(width=64, depth=2)
    ),
    collect=CollectSettings(
        calibration_rollouts=10, test_episodes=4, suites=("id", "heavy"), ablation_executed=(4,)
    ),
    # a finite conformal threshold from 1 successful episode on (cp_alpha 0.05 would need 19,
    # which the pipeline refuses as too few)
    calibration=CalibrationSettings(cp_alpha=0.5, sizes=(2, 5)),
    baselines=BaselineSettings(samples=4),
    acc=ACCSettings(overlaps=(2,)),
    seeds=2,
    wandb_mode="offline",
)


def _flags(flag: str, value: object) -> list[str]:
    """Command-line flags that set ``value`` (nested configs field by field)."""
    if dataclasses.is_dataclass(value):
        return [
            a
            for f in dataclasses.fields(value)
            for a in _flags(f"{flag}.{f.name.replace('_', '-')}", getattr(value, f.name))
        ]
    if isinstance(value, bool):
        head, _, name = flag.rpartition(".")
        return [flag if value else f"{head}.no-{name}"]
    if isinstance(value, tuple):
        return [flag, *map(str, value)] if value else []
    return [] if value is None else [flag, str(value)]


def _files(root: Path) -> dict[str, int]:
    return {
        str(p.relative_to(root)): p.stat().st_mtime_ns
        for p in root.rglob("*")
        if p.is_file() and "wandb" not in p.parts
    }


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    cfg = PipelineConfig(run_dir=tmp_path_factory.mktemp("pipeline") / "run", **TINY)
    return cfg, run_pipeline(cfg)


def test_every_stage_runs_and_the_report_holds_real_results(first):
    cfg, result = first
    assert result["events"] and all(ev == "ran" for _, ev in result["events"])
    names = [n for n, _ in result["events"]]
    for stage in (
        "demos",
        "train",
        "llmd-seed0",
        "llmd-seed1",
        "llmd-global",
        "rollouts-calibration",
        "thresholds",
        "rollouts-test-id",
        "rollouts-test-heavy",
        "scores-seed0",
        "scores-seed1",
        "evaluate",
        "acc-vmin",
        "rollouts-calibration-R4",
        "rollouts-test-heavy-R4",
        "ablation-R4",
    ):
        assert f"PushCube/{stage}" in names
    md = Path(result["report"]["markdown"]).read_text()
    for heading in (
        "Table 1 analogue",
        "Threshold-dependent",
        "Ablations",
        "Test rollouts",
        "Episode protocols",
        "Which detector catches which failure",
        "ACC settings",
        "Actions executed per query (R)",
        "Time (control)",
        "Statistics over episodes",
        "paired episode bootstrap",
        "FAIL's false alarms on successful ID test episodes",
        "Sampling: fixed: actions from a0*",
    ):
        assert heading in md, heading
    r4 = load_rollouts(Path(result["runs"][0]["tests"][0]["path"]).parent / "rollouts-test-id-R4")
    assert r4[0].steps["chunk"].shape[0] == 24 and json.loads(r4[0].meta["acc"])["executed"] == 4
    html = Path(result["report"]["html"]).read_text()
    assert html.count("data:image/png;base64,") == 3  # curves, traces, suites, inlined
    figs = Path(result["report"]["markdown"]).parent / "figures"
    for name in ("PushCube_curves.png", "PushCube_traces.png", "PushCube_suites.png"):
        assert (figs / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads(Path(result["runs"][0]["metrics"]["path"]).read_text())
    assert doc["num_test"] == 8 and len(doc["seeds"]) == 2
    assert list(doc["summary"]) == ["ace", "diff", "stac", "acc", "llmd", "fail"]
    assert {"llmd_global", "acc_novnorm", "acc_O2"} <= set(doc["ablations"])
    stats = doc["episode_stats"]
    assert doc["sampling"] == "fixed" and stats["settings"]["seeds_averaged"] == 2
    for d in doc["summary"]:  # the bootstrap's estimate is the seed mean of the summary
        for m in ("aucpr", "aucpdt"):
            assert stats["bootstrap"][d][m]["estimate"] == pytest.approx(
                doc["summary"][d][m]["mean"], abs=1e-12
            )
    assert stats["false_alarm"]["bound"] == 2 * cfg.calibration.cp_alpha
    assert set(stats["benign_ood"]) == {"heavy"}
    _check_wandb_runs(cfg, result)


def _check_wandb_runs(cfg, result):
    """The real run's W&B runs, read back from their offline files: one group, live stages."""
    import shlex

    from vlafail_rl.report.wandb_offline import group_runs, wandb_dirs
    from vlafail_rl.report.wandb_runs import checkpoint_ref

    runs = group_runs(cfg.run_dir, wait=60)  # W&B writes the files after finish returns
    assert {r.job_type for r in runs} == {"train", "pipeline"}  # no checkpoint run needed
    for r in runs:
        assert r.group == str(cfg.run_dir.resolve()) and r.tags == ("PushCube",)
    train = next(r for r in runs if r.job_type == "train")
    pipe = next(r for r in runs if r.job_type == "pipeline")
    assert train.name == "train-PushCube-run" and pipe.name == "pipeline-run"
    assert len([h for h in train.history if "train/loss" in h]) == 1500 // 50 + 1
    fingerprint = result["runs"][0]["train"]["fingerprint"]
    ref = checkpoint_ref("PushCube", fingerprint)
    assert any(
        a["type"] == "model" and f"fp-{fingerprint}" in a["aliases"] for a in train.artifacts
    )
    # every stage logged as it finished, with the task's metrics before the report stage
    assert [h["stage/done"] for h in pipe.history if "stage/done" in h] == list(
        range(1, len(result["events"]) + 1)
    )
    s = pipe.summary
    keys = {
        d: {k.removeprefix(f"PushCube/{d}/") for k in s if k.startswith(f"PushCube/{d}/")}
        for d in ("ace", "diff", "stac", "acc", "llmd", "fail")
    }
    assert len({frozenset(k) for k in keys.values()}) == 1, keys
    assert {"aucpdt/mean", "aucpdt/ci", "detection_time/mean", "detection_time/ci"} <= keys["ace"]
    assert isinstance(s["PushCube/fail/aucpdt/ci"], (int, float))  # two seeds: a CI
    assert "PushCube/suites/heavy/fail/recall" in s and "PushCube/ablations/acc_O2/aucpdt" in s
    arts = {a["name"]: a for a in pipe.artifacts if a["type"] != "run_table"}
    assert set(arts) == {"PushCube-llmd", "PushCube-thresholds", "report-run"}
    assert arts["report-run"]["metadata"]["uses"] == [ref] == pipe.config["artifact_uses"]
    args = shlex.split(result["wandb_sync"])
    assert args[:2] == ["wandb", "sync"] and [Path(a) for a in args[2:]] == wandb_dirs(cfg.run_dir)


def test_scores_are_the_live_ones_and_seeds_change_only_seeded_detectors(first):
    cfg, result = first
    run = result["runs"][0]
    s0 = load_scores(run["scores"][0]["path"])
    s1 = load_scores(run["scores"][1]["path"])
    live = [e for t in run["tests"] for e in load_rollouts(t["path"])]
    assert [(m["suite"], m["index"]) for m in s0.test_meta] == [
        (e.meta["suite"], e.index) for e in live
    ]
    for k, e in enumerate(live):
        np.testing.assert_array_equal(s0.test["llmd"][k], e.steps["llmd"].reshape(-1).double())
        np.testing.assert_array_equal(s0.test["acc"][k], s1.test["acc"][k])  # ACC: no seed
    assert not np.allclose(np.concatenate(s0.test["llmd"]), np.concatenate(s1.test["llmd"]))
    assert not np.allclose(np.concatenate(s0.test["diff"]), np.concatenate(s1.test["diff"]))
    # the online thresholds are the conformal band of the successful calibration episodes
    calib = [
        e
        for e in load_rollouts(Path(run["tests"][0]["path"]).parent / "rollouts-calibration")
        if e.success
    ]
    assert calib, "the tiny policy never succeeded; TINY needs more training"
    ts = ThresholdSet.load(run["thresholds"]["path"])
    want = calibrate(
        {k: [e.steps[k].reshape(-1) for e in calib[:5]] for k in ("llmd", "acc")},
        cfg.calibration.cp_alpha,
    )
    assert ts["llmd"] == want["llmd"] and ts["acc"] == want["acc"]
    assert len(s0.calibration["llmd"]) == min(5, len(calib))


def test_end_on_success_collection_is_the_fixed_horizon_one_cut_after_its_first_success(
    first, tmp_path
):
    """The benchmark reads end-on-success from its fixed-horizon rollouts: on real rollouts
    of the trained policy, collecting with protocol end-on-success (two workers, episodes of
    different lengths) stores exactly the cut fixed-horizon episodes, every tensor."""
    from vlafail_rl.data.protocols import end_on_success_view, first_success
    from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts

    cfg, result = first
    run = result["runs"][0]
    calib = load_rollouts(cfg.run_dir / "PushCube" / "rollouts-calibration")
    acc = json.loads(calib[0].meta["acc"])
    collected = {}
    for protocol in ("fixed-horizon", "end-on-success"):
        # both on the same 2 workers (each episode in the same worker, after episodes whose
        # lengths differ between the protocols)
        collect_rollouts(
            CollectConfig(
                ckpt=Path(run["train"]["checkpoint"]),
                stats=Path(run["llmd"]["seed0"]["path"]),
                task="PushCube",
                episodes=len(calib),
                out=tmp_path / protocol,
                workers=2,
                seed=int(calib[0].meta["base_seed"]),
                v_min=acc["v_min"],
                acc_ema=acc["ema"],
                acc_start=acc["start"],
                protocol=protocol,
            ),
            progress=False,
        )
        collected[protocol] = load_rollouts(tmp_path / protocol)
    fixed, ends = collected["fixed-horizon"], collected["end-on-success"]
    firsts = [first_success(e.steps["success"]) for e in fixed]
    assert any(k is not None for k in firsts), "the tiny policy never succeeded"
    assert any(k is None for k in firsts), "the tiny policy always succeeded"
    queries = int(fixed[0].meta["horizon_queries"])
    for f, e in zip(fixed, ends, strict=True):
        view = end_on_success_view(f)
        assert e.meta["protocol"] == "end-on-success" and e.seed == f.seed
        assert e.success == view.success == (first_success(f.steps["success"]) is not None)
        assert e.steps.keys() == view.steps.keys()
        for key in e.steps:
            assert torch.equal(e.steps[key], view.steps[key]), (e.index, key)
        k = firsts[e.index]
        assert e.steps["chunk"].shape[0] == (queries if k is None else k + 1)


def test_second_run_recomputes_nothing(first):
    cfg, _ = first
    before = _files(cfg.run_dir)
    again = run_pipeline(cfg)
    assert again["events"] and all(ev == "skipped" for _, ev in again["events"])
    after = _files(cfg.run_dir)
    changed = sorted(k for k in before if after.get(k) != before[k])
    assert changed == []


def _strings(value):
    if isinstance(value, dict):
        for v in value.values():
            yield from _strings(v)
    elif isinstance(value, list):
        for v in value:
            yield from _strings(v)
    elif isinstance(value, str):
        yield value


def test_copied_run_folder_recomputes_nothing_and_reads_only_the_copy(first, tmp_path):
    cfg, _ = first
    doc = json.loads((cfg.run_dir / "PushCube" / "train" / "stage.json").read_text())
    assert doc["result"]["checkpoint"] == "train/checkpoint"  # stored relative
    # a state policy's key has no image-only settings: state runs cached before they existed
    # stay cached
    assert "encoder_steps" not in doc["inputs"]
    demos = json.loads((cfg.run_dir / "PushCube" / "demos" / "stage.json").read_text())
    assert "camera" not in demos["inputs"]
    copy = tmp_path / "copied-run"
    shutil.copytree(cfg.run_dir, copy)
    again = run_pipeline(replace(cfg, run_dir=copy))
    assert again["events"] and all(ev == "skipped" for _, ev in again["events"])
    paths = [s for s in _strings([again["runs"], again["report"]]) if "/" in s]
    assert paths and all(Path(s).is_relative_to(copy) for s in paths), paths
    assert all(Path(s).exists() for s in paths)


def test_a_report_written_by_other_code_is_rebuilt_and_nothing_else(first, tmp_path, monkeypatch):
    """The report stage's key holds a digest of the report's code: after an edit of it (here
    the digest is patched to stand in for one: editing the installed package is not an
    option) the report is rebuilt from the cached results, and no other stage reruns."""
    import vlafail_rl.pipeline.run as pipeline_run

    cfg, _ = first
    copy = tmp_path / "report-code"
    shutil.copytree(cfg.run_dir, copy)
    record = json.loads((copy / "report" / "stage.json").read_text())
    assert record["inputs"]["code"] == pipeline_run.report_code_digest()
    monkeypatch.setattr(pipeline_run, "report_code_digest", lambda: "0123456789abcdef")
    again = run_pipeline(replace(cfg, run_dir=copy))
    assert {n.split("/")[-1] for n, ev in again["events"] if ev == "ran"} == {"report"}


def test_changed_sampling_reruns_only_the_stages_that_depend_on_it(first):
    cfg, _ = first
    result = run_pipeline(replace(cfg, baselines=replace(cfg.baselines, samples=3)))
    ran = {n.split("/")[-1] for n, ev in result["events"] if ev == "ran"}
    assert ran == {"scores-seed0", "scores-seed1", "evaluate", "report"}
    back = run_pipeline(cfg)  # the original inputs again: recomputed, cache keys restored
    assert {n.split("/")[-1] for n, ev in back["events"] if ev == "ran"} == ran


def test_scores_replayed_in_worker_processes_equal_the_in_process_ones(first, tmp_path):
    from safetensors import safe_open
    from safetensors.torch import load_file

    cfg, _ = first
    copy = tmp_path / "workers"
    shutil.copytree(cfg.run_dir, copy)
    two = replace(cfg, run_dir=copy, baselines=replace(cfg.baselines, workers=2))
    # how many processes replay is not an input of any stage: nothing recomputes
    assert all(ev == "skipped" for _, ev in run_pipeline(two)["events"])
    for k in range(cfg.seeds):
        shutil.rmtree(copy / "PushCube" / f"scores-seed{k}")
    result = run_pipeline(two)
    ran = {n.split("/")[-1] for n, ev in result["events"] if ev == "ran"}
    # the same key, so the evaluation that read them stays cached
    assert ran == {"scores-seed0", "scores-seed1", "report"}
    for k in range(cfg.seeds):
        files = [root / "PushCube" / f"scores-seed{k}" / "scores.safetensors" for root in
                 (cfg.run_dir, copy)]  # fmt: skip
        alone, pooled = (load_file(str(f)) for f in files)
        assert alone.keys() == pooled.keys() and any("/ace" in key for key in alone)
        for key in alone:
            assert torch.equal(alone[key], pooled[key]), (k, key)
        metas = []
        for f in files:
            with safe_open(str(f), framework="pt") as fh:
                metas.append(fh.metadata())
        assert metas[0] == metas[1]


def test_benchmark_script_publishes_the_cached_report(first, tmp_path):
    cfg, _ = first
    spec = importlib.util.spec_from_file_location(
        "run_benchmark", ROOT / "scripts" / "run_benchmark.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module's annotations
    spec.loader.exec_module(module)
    docs = tmp_path / "docs" / "results.md"
    args = ["--pipeline.run-dir", str(cfg.run_dir), "--no-overhead", "--docs", str(docs)]
    for key, value in TINY.items():
        args += _flags("--pipeline." + key.replace("_", "-"), value)
    out = module.main(args)
    assert all(ev == "skipped" for _, ev in out["events"])
    text = docs.read_text()
    assert text.startswith("<!-- generated by scripts/run_benchmark.py")
    assert "](results/figures/PushCube_curves.png)" in text
    assert (tmp_path / "docs" / "results" / "figures" / "PushCube_curves.png").is_file()


def test_more_seeds_add_only_the_new_seed_stages_and_the_report_rebuilds_from_cache(first):
    cfg, _ = first
    result = run_pipeline(replace(cfg, seeds=3))
    ran = {n.split("/")[-1] for n, ev in result["events"] if ev == "ran"}
    assert ran == {"llmd-seed2", "scores-seed2", "evaluate", "report"}
    doc = json.loads(Path(result["runs"][0]["metrics"]["path"]).read_text())
    assert doc["num_seeds"] == 3
    from vlafail_rl.pipeline.run import report_from_cache

    rebuilt = report_from_cache(cfg.run_dir, ("PushCube", "PickCube"), cfg.run_dir / "again")
    assert rebuilt["missing"] == ["PickCube"] and len(rebuilt["runs"][0]["scores"]) == 3
    text = Path(rebuilt["report"]["markdown"]).read_text()
    assert "Table 1 analogue" in text
    # the stage-time table's total is every stage record's seconds of the task (none left out)
    recorded = sum(
        json.loads(f.read_text())["seconds"]
        for f in (cfg.run_dir / "PushCube").glob("*/stage.json")
    )
    total_row = next(line for line in text.splitlines() if line.startswith("| **total** |"))
    assert total_row.split(" | ")[1].strip("*").split(" (")[0] == f"{recorded:.0f}"


def test_vmin_comes_from_the_demonstrations_only(first):
    """acc.v_min = "demos": the rule on the training demonstrations, and other test rollouts
    (more of them) leave it, and the calibration, untouched."""
    from vlafail_rl.data.demos import load_dataset
    from vlafail_rl.detectors import vmin_from_demos

    cfg, result = first
    run = result["runs"][0]
    data, _ = load_dataset(cfg.run_dir / "PushCube" / "demos" / "dataset")
    want = vmin_from_demos(data["ee_pos"], 16, 8, lengths=data["demo_length"])
    assert run["acc_vmin"]["v_min"] == want and "demos" in run["acc_vmin"]["rule"]
    stored = json.loads(load_rollouts(run["tests"][0]["path"])[0].meta["acc"])
    assert stored["v_min"] == want  # what collection used
    more = run_pipeline(replace(cfg, collect=replace(cfg.collect, test_episodes=5)))
    events = dict(more["events"])
    assert events["PushCube/rollouts-test-id"] == "ran"
    for stage in ("acc-vmin", "rollouts-calibration", "thresholds"):
        assert events[f"PushCube/{stage}"] == "skipped", stage
    assert more["runs"][0]["acc_vmin"]["v_min"] == want
    doc = json.loads(Path(more["runs"][0]["metrics"]["path"]).read_text())
    assert doc["acc_vmin"]["v_min"] == want
    # Last in this module: the run folder now holds 5 test episodes, not the fixture's 4.
