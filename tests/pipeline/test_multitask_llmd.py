"""A multi-task policy's LLMD fit over all its tasks runs once per run folder, and each task's
stage holds a copy (real stage caches and files; the fit itself is a stand-in that writes a
file, since what it computes is tested in tests/training/test_multitask.py)."""

from __future__ import annotations

from pathlib import Path

from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import PipelineConfig
from vlafail_rl.pipeline.stages.llmd import SHARED_FOLDER, _shared
from vlafail_rl.pipeline.stages.results import Trained


def test_the_shared_fit_runs_once_and_every_task_gets_its_bytes(tmp_path):
    cfg = PipelineConfig(run_dir=tmp_path / "run")
    calls: list[Path] = []

    def fit(d: Path) -> dict:
        calls.append(d)
        (d / "llmd_stats.safetensors").write_bytes(b"stats of every task")
        return {"path": str(d / "llmd_stats.safetensors"), "num_samples": 7}

    tasks = ["PickCube", "PushCube"]
    paths = []
    for task in tasks:
        trained = Trained.from_record(
            {"key": f"train-{task}", "checkpoint": "c", "fingerprint": "fp"}
        )
        cache = StageCache(cfg.run_dir / task)
        inputs = {"train": trained.key, "demos": f"demos-{task}", "lam": 1e-6, "noise_offset": 0}
        make = _shared(cfg, trained, tasks, "llmd-seed0", inputs, fit, cache)
        record = cache.run("llmd-seed0", inputs, make)
        paths.append(Path(record["path"]))
        assert record["num_samples"] == 7
    assert calls == [cfg.run_dir / SHARED_FOLDER / "llmd-seed0"]  # fitted once
    assert [p.parent.parent.name for p in paths] == tasks  # each task's own copy
    assert {p.read_bytes() for p in paths} == {b"stats of every task"}
    # another checkpoint is another fit
    other = Trained.from_record({"key": "t", "checkpoint": "c", "fingerprint": "fp2"})
    cache = StageCache(cfg.run_dir / "PullCube")
    make = _shared(cfg, other, tasks, "llmd-seed0", {"lam": 1e-6}, fit, cache)
    cache.run("llmd-seed0", {"lam": 1e-6, "fp": "fp2"}, make)
    assert len(calls) == 2
