"""Smoke test of scripts/fine_tune_then_fit.py on a tiny real run (demos, training, rollouts)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from vlafail_rl.calibration import ThresholdSet
from vlafail_rl.data.rollouts import load_rollouts
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.policies import checkpoint_fingerprint

pytestmark = pytest.mark.slow
SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "fine_tune_then_fit.py"


def test_fine_tune_then_fit_writes_policy_stats_and_thresholds(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("fine_tune_then_fit", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module's annotations
    spec.loader.exec_module(module)
    out = tmp_path / "run"
    result = module.main(
        [
            "--task",
            "PickCube",
            "--out",
            str(out),
            "--demos",
            "2",
            "--steps",
            "20",
            "--batch-size",
            "16",
            "--arch.width",
            "32",
            "--arch.depth",
            "1",
            "--eval-episodes",
            "1",
            "--calibration-episodes",
            "2",
            "--cp-alpha",
            "0.5",
            "--wandb-mode",
            "disabled",
        ]
    )
    ckpt = Path(result["checkpoint"])
    assert json.loads((out / "demos" / "dataset.json").read_text())["num_episodes"] == 2
    stats = LLMDStatistics.load(result["stats"], expected_fingerprint=checkpoint_fingerprint(ckpt))
    assert stats.num_samples == 2 * 96  # every step of both demos, one pass
    episodes = load_rollouts(out / "calibration")
    assert len(episodes) == 2 and result["calibration_successes"] == sum(
        e.success for e in episodes
    )
    if result["calibration_successes"]:
        ts = ThresholdSet.load(result["thresholds"], require=["llmd", "acc"])
        assert ts.bound_to["checkpoint"] == checkpoint_fingerprint(ckpt)
        assert ts.detectors["llmd"].num_calibration == result["calibration_successes"]
    else:  # a 20-step policy usually never succeeds: the script says so instead of guessing
        assert result["thresholds"] is None
        assert "needs at least 1 for a finite threshold" in capsys.readouterr().err
