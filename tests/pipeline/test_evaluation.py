"""The evaluate stage's math against brute force: thresholds, metrics, CIs, ACC ablations;
the thresholds stage refuses a calibration set too small for alpha."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from vlafail_rl.calibration import ThresholdSet
from vlafail_rl.detectors import rank_fusion
from vlafail_rl.metrics.summary import evaluate_detectors
from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import (
    ACCSettings,
    CalibrationSettings,
    CollectSettings,
    PipelineConfig,
)
from vlafail_rl.pipeline.evaluation import aggregate_seeds, evaluate_scores
from vlafail_rl.pipeline.stages import _acc_variants, _thresholds_stage, acc_grid

COLLECT30 = CollectSettings(calibration_rollouts=30)


def _episodes(rng, n, shift=0.0):
    return [rng.normal(shift, 1.0, size=rng.integers(3, 9)) for _ in range(n)]


def _brute_threshold(episodes, alpha):
    maxima = sorted(float(e.max()) for e in episodes)
    k = math.ceil((len(maxima) + 1) * (1 - alpha))
    return math.inf if k > len(maxima) else maxima[k - 1]


def test_evaluate_scores_matches_direct_calibration_and_metrics():
    rng = np.random.default_rng(0)
    dets = ("ace", "acc", "llmd")
    calibration = {d: _episodes(rng, 30) for d in dets}
    failed = np.array([True] * 10 + [False] * 15)
    test = {}
    for d in dets:
        eps = _episodes(rng, 25)
        test[d] = [e + (1.5 if f else 0.0) for e, f in zip(eps, failed, strict=True)]
    lengths = [e.size for e in test["llmd"]]
    test["acc"] = [rng.normal(size=n) + 1.0 * f for n, f in zip(lengths, failed, strict=True)]
    test["ace"] = [rng.normal(size=n) for n in lengths]
    calibration["acc"] = [rng.normal(size=e.size) for e in calibration["llmd"]]
    calibration["ace"] = [rng.normal(size=e.size) for e in calibration["llmd"]]
    test["acc_O1"] = [np.abs(e) for e in test["acc"]]
    out = evaluate_scores(calibration, test, failed, alpha=0.1, calibration_sizes=(5, 30))
    for n in (5, 30):
        for d in dets:
            assert out["thresholds"][str(n)][d] == _brute_threshold(calibration[d][:n], 0.1)
    assert out["num_calibration"] == {"5": 5, "30": 30}
    assert math.isinf(out["thresholds"]["5"]["llmd"])  # 5 episodes cannot reach alpha 0.1
    taus = out["thresholds"]["30"]
    main = {d: test[d] for d in ("ace", "acc", "llmd")}
    direct = evaluate_detectors(main, failed, taus, rank_fusion(test["llmd"], test["acc"]))
    assert out["rows"] == direct
    assert list(out["rows"]) == ["ace", "acc", "llmd", "fail"]
    assert set(out["ablations"]) == {"llmd", "acc", "acc_O1"}


def test_evaluate_scores_uses_what_calibration_there_is():
    rng = np.random.default_rng(1)
    calibration = {d: _episodes(rng, 4) for d in ("acc", "llmd")}
    calibration["acc"] = [rng.normal(size=e.size) for e in calibration["llmd"]]
    test = {"llmd": _episodes(rng, 6)}
    test["acc"] = [rng.normal(size=e.size) for e in test["llmd"]]
    out = evaluate_scores(calibration, test, np.array([1, 0, 1, 0, 1, 0], bool), 0.5, (20,))
    assert out["num_calibration"] == {"20": 4}
    with pytest.raises(ValueError, match=r"lack FAIL's members \['acc'\]"):
        evaluate_scores(calibration, {"llmd": test["llmd"]}, np.ones(6, bool), 0.5, (2,))


def test_aggregate_seeds_is_the_student_t_interval():
    rows = [{"fail": {"aucpdt": v, "aucpr": None}} for v in (0.2, 0.3, 0.4)]
    agg = aggregate_seeds(rows)["fail"]
    sd = float(np.std([0.2, 0.3, 0.4], ddof=1))
    assert agg["aucpdt"]["mean"] == pytest.approx(0.3)
    assert agg["aucpdt"]["half_width"] == pytest.approx(4.302652729911275 * sd / math.sqrt(3))
    assert math.isnan(agg["aucpr"]["mean"])  # undefined on every seed
    one = aggregate_seeds(rows[:1])["fail"]["aucpdt"]
    assert one["mean"] == pytest.approx(0.2) and math.isnan(one["half_width"])


def _brute_acc(chunks, r, overlap, v_min, alpha, vnorm):
    t, _, d = chunks.shape
    s, out = 0.0, []
    for k in range(t):
        raw = 0.0
        if k > 0:
            for j in range(d):
                head = chunks[k, :overlap, j]
                v = max(float(head.max() - head.min()), v_min) if vnorm else 1.0
                err = sum(
                    abs(float(chunks[k - 1, r + i, j] - chunks[k, i, j])) for i in range(overlap)
                )
                raw += err / overlap / v
            raw /= d
        s = alpha * s + (1 - alpha) * raw if k > 0 else 0.0
        out.append(s)
    return out


def test_acc_ablation_variants_follow_the_definition():
    acc = ACCSettings(overlaps=(1, 3, 8), ema=0.8, v_min=1e-2, ablation_v_min=(3e-3, "demos"),
                      ablation_ema=(0.0, 0.5))  # fmt: skip
    cfg = PipelineConfig(acc=acc)
    chunks = torch.randn(6, 16, 3, generator=torch.Generator().manual_seed(0)).double().cumsum(1)
    grid = acc_grid(cfg, {"v_min": 0.02})  # 0.02: what the demonstration rule gave
    out = _acc_variants(cfg, chunks, cfg.acc.config(8, 0.02), grid)
    names = {g["name"] for g in grid}
    assert len(names) == 2 * 2 * 2  # v_min x EMA factor x start
    # O = 8 = H - R is the default ACC
    assert set(out) == {"acc_novnorm", "acc_O1", "acc_O3"} | names
    for g in grid:
        want = np.array(_brute_acc(chunks, 8, 8, g["v_min"], g["ema"], True))
        if g["start"] == "debiased":  # s^k / (1 - alpha^k), 0 at k = 0
            k = np.arange(len(want))
            want = np.where(k > 0, want / np.where(k > 0, 1 - g["ema"] ** k, 1.0), 0.0)
        np.testing.assert_allclose(out[g["name"]].numpy(), want, rtol=1e-9, err_msg=g["name"])
    assert {g["v_min"] for g in grid} == {3e-3, 0.02}
    np.testing.assert_allclose(
        out["acc_novnorm"].numpy(), _brute_acc(chunks, 8, 8, 1e-2, 0.8, False), rtol=1e-9
    )
    for o in (1, 3):
        np.testing.assert_allclose(
            out[f"acc_O{o}"].numpy(), _brute_acc(chunks, 8, o, 1e-2, 0.8, True), rtol=1e-9
        )


_META = {
    "suite": "id",
    "fingerprint": "ckpt-fp",
    "llmd_stats": "stats-fp",
    "acc": json.dumps({"ema": 0.9}),
}


def _fake_calibration(monkeypatch, successes: int, failures: int) -> list:
    """Stand-in calibration episodes (random scores, the metadata thresholds are bound to):
    the thresholds stage is tested here, not collection, which runs for real elsewhere."""
    rng = np.random.default_rng(2)
    eps = [
        SimpleNamespace(
            success=k < successes,
            steps={d: torch.as_tensor(rng.random(rng.integers(3, 9))) for d in ("llmd", "acc")},
            meta=dict(_META),
        )
        for k in range(successes + failures)
    ]
    monkeypatch.setattr("vlafail_rl.data.rollouts.load_rollouts", lambda path: eps)
    return eps


def test_calibration_set_too_small_for_alpha_fails_the_thresholds_stage(tmp_path, monkeypatch):
    eps = _fake_calibration(monkeypatch, successes=15, failures=15)
    cfg = PipelineConfig(
        run_dir=tmp_path, collect=COLLECT30, calibration=CalibrationSettings(sizes=(20,))
    )
    cache = StageCache(tmp_path / "PickCube")
    calib = {"key": "c", "path": str(tmp_path / "PickCube" / "rollouts-calibration")}
    with pytest.raises(RuntimeError, match=r"15 successful .* cp_alpha=0\.05 need at least 19"):
        _thresholds_stage(cfg, calib, cache)
    assert not (tmp_path / "PickCube" / "thresholds" / "thresholds.json").exists()
    # at alpha 0.1 (9 needed) the same 15 episodes give finite thresholds
    out = _thresholds_stage(replace(cfg, calibration=CalibrationSettings(0.1, (20,))), calib, cache)
    ts = ThresholdSet.load(out.path)
    good = [e for e in eps if e.success]
    for d in ("llmd", "acc"):
        assert ts[d] == _brute_threshold([e.steps[d].numpy() for e in good], 0.1)
    assert out.num_calibration == 15
    assert ts.bound_to == {"checkpoint": "ckpt-fp", "llmd_stats": "stats-fp", "acc": {"ema": 0.9}}


def test_no_successful_calibration_episode_fails_the_thresholds_stage(tmp_path, monkeypatch):
    _fake_calibration(monkeypatch, successes=0, failures=30)
    cfg = PipelineConfig(
        run_dir=tmp_path, collect=COLLECT30, calibration=CalibrationSettings(sizes=(20,))
    )
    calib = {"key": "c", "path": str(tmp_path / "rollouts-calibration")}
    with pytest.raises(RuntimeError, match=r"0 successful .* never succeeds"):
        _thresholds_stage(cfg, calib, StageCache(tmp_path))


@pytest.mark.parametrize(
    ("field", "overrides"),
    [
        ("calibration.sizes", {"calibration": CalibrationSettings(sizes=(5, 18))}),
        ("collect.calibration_rollouts", {"collect": CollectSettings(calibration_rollouts=10)}),
        ("calibration.sizes", {"calibration": CalibrationSettings(0.01, (20,))}),
    ],
)
def test_config_whose_calibration_cannot_reach_alpha_is_refused_before_any_work(field, overrides):
    with pytest.raises(ValueError, match=f"raise {field} or calibration.cp_alpha"):
        PipelineConfig(**overrides)
    PipelineConfig(calibration=CalibrationSettings(sizes=(5, 19)))  # 19 reach alpha 0.05
