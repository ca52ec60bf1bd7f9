"""The pipeline's sampling setting (``collect.noise``): validated, passed to every collection
stage, part of their cache keys (a changed mode never reuses the other mode's rollouts, and
fixed keeps the keys of runs made before the setting), and thresholds of one mode refused
for the other's collection."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from vlafail_rl.pipeline.cache import StageCache, stage_hook
from vlafail_rl.pipeline.config import CollectSettings, PipelineConfig
from vlafail_rl.pipeline.stages.collect import _Collect, _collect_stage, _Rollouts
from vlafail_rl.pipeline.stages.results import AccVmin, LLMDFit, LLMDFits, Thresholds, Trained


def _cfg(run_dir: Path, noise: str) -> PipelineConfig:
    return PipelineConfig(
        run_dir=run_dir,
        wandb_mode="disabled",
        collect=CollectSettings(
            calibration_rollouts=20, test_episodes=1, suites=("id", "heavy"), noise=noise
        ),
    )


def _upstream(ckpt: str = "ckpt", stats: str = "stats") -> tuple[Trained, LLMDFits, AccVmin]:
    return (
        Trained.from_record({"key": "trained", "checkpoint": ckpt}),
        LLMDFits((LLMDFit.from_record({"key": "llmd0", "path": stats}),)),
        AccVmin.from_record({"key": "vmin", "v_min": 0.01}),
    )


def test_collect_noise_defaults_to_fixed_and_is_validated():
    assert CollectSettings().noise == "fixed"
    assert PipelineConfig().collect.noise == "fixed"
    with pytest.raises(ValueError, match=r"collect.noise must be .*got 'random'") as err:
        CollectSettings(noise="random")
    assert "\n" not in str(err.value)


def test_every_collection_gets_the_mode_and_a_changed_mode_reuses_nothing(tmp_path, monkeypatch):
    seen: list[tuple[str, str]] = []
    inputs: dict[tuple[str, str], dict] = {}

    def fake_collect(cfgs, **_):  # no simulator: what each collection was asked for
        for cfg in cfgs:
            seen.append((cfg.suite, cfg.noise))
            cfg.out.mkdir(parents=True, exist_ok=True)
            (cfg.out / "episodes.txt").write_text(f"{cfg.suite} {cfg.noise}")
        return [cfg.out for cfg in cfgs]

    monkeypatch.setattr("vlafail_rl.data.rollouts.collect_suites", fake_collect)
    original = StageCache._open

    def recording_open(self, name, stage_inputs):
        inputs[(name, mode)] = dict(stage_inputs)
        return original(self, name, stage_inputs)

    monkeypatch.setattr(StageCache, "_open", recording_open)
    trained, llmd, vmin = _upstream()
    events: list[tuple[str, str]] = []
    keys: dict[str, list[str]] = {}
    with stage_hook(lambda ev: events.append((ev.name, ev.event))):
        for mode in ("fixed", "fixed", "parallel", "fixed"):
            cache = StageCache(tmp_path / "run" / "PickCube")
            rollouts = _Rollouts(_cfg(tmp_path / "run", mode), "PickCube", trained, llmd, vmin,
                                 cache)  # fmt: skip
            cal = rollouts.calibration(executed=8)
            tests = rollouts.tests(executed=8)
            keys.setdefault(mode, []).append(str([cal.key, *(t.key for t in tests)]))
    names = ["rollouts-calibration-R8", "rollouts-test-id-R8", "rollouts-test-heavy-R8"]
    # fixed ran, fixed again was cached, parallel recollected everything, fixed again too
    assert [e for _, e in events] == ["ran"] * 3 + ["skipped"] * 3 + ["ran"] * 6
    assert [n for n, _ in events[:3]] == names
    assert seen == [("id", "fixed"), ("id", "fixed"), ("heavy", "fixed"),
                    ("id", "parallel"), ("id", "parallel"), ("heavy", "parallel"),
                    ("id", "fixed"), ("id", "fixed"), ("heavy", "fixed")]  # fmt: skip
    assert keys["fixed"][0] == keys["fixed"][1] != keys["parallel"][0]
    for name in names:
        fixed, parallel = inputs[(name, "fixed")], inputs[(name, "parallel")]
        assert "noise" not in fixed  # the keys of runs from before the setting stay
        assert parallel == {**fixed, "noise": "parallel"}


def _bound_thresholds(collection: str, out: Path) -> Path:
    """Thresholds bound to a collection's episodes (the untrained policy never succeeds, so
    all of them stand in for successes)."""
    from vlafail_rl.calibration import calibrate
    from vlafail_rl.data.rollouts import load_rollouts, threshold_binding

    episodes = load_rollouts(collection)
    scores = {k: [e.steps[k].reshape(-1) for e in episodes] for k in ("llmd", "acc")}
    ts = dataclasses.replace(
        calibrate(scores, alpha=0.5), bound_to=threshold_binding(episodes[0].meta)
    )
    return ts.save(out / "thresholds.json")


def test_test_rollouts_refuse_thresholds_calibrated_under_the_other_mode(ckpt, tmp_path):
    path, stats = ckpt
    trained, llmd, vmin = _upstream(str(path), str(stats))
    fixed, parallel = _cfg(tmp_path / "run", "fixed"), _cfg(tmp_path / "run", "parallel")
    cache = StageCache(tmp_path / "run" / "PickCube")
    calib = _collect_stage(
        fixed, "PickCube", _Collect("rollouts-calibration", "id", 2, 0), trained, llmd, vmin,
        cache,
    )  # fmt: skip
    from vlafail_rl.data.rollouts import load_rollouts

    assert {e.meta["noise"] for e in load_rollouts(calib.path)} == {"fixed"}
    taus = Thresholds.from_record(
        {"key": "th", "path": str(_bound_thresholds(calib.path, tmp_path)), "num_calibration": 2}
    )
    what = _Collect("rollouts-test-id", "id", 1, 5, taus)
    ok = _collect_stage(fixed, "PickCube", what, trained, llmd, vmin, cache)
    assert len(load_rollouts(ok.path)) == 1
    with pytest.raises(ValueError, match="noise='fixed', not 'parallel'"):
        _collect_stage(parallel, "PickCube", what, trained, llmd, vmin, cache)
