"""scripts/collect_scored.py: a user's collector, the transforms built from the thresholds,
a reaction to the alarm."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import pytest
import torch

from vlafail_rl.calibration import ThresholdSet, calibrate
from vlafail_rl.data.rollouts import (
    CollectConfig,
    collect_rollouts,
    load_rollouts,
    threshold_binding,
)

pytestmark = pytest.mark.slow
SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "collect_scored.py"
V_MIN = 0.01096  # the quick run's v_min from the demonstrations


def load_script():
    spec = importlib.util.spec_from_file_location("collect_scored", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def calibrated(ckpt, tmp_path_factory):
    """Thresholds calibrated as `vlafail calibrate` does, on 19 ID episodes collected with
    v_min = 10.96 mm. The tiny untrained policy never succeeds, so its ID episodes stand in
    for the successful ones (`calibrate_rollouts` would keep only successes)."""
    path, stats = ckpt
    root = tmp_path_factory.mktemp("calib")
    out = collect_rollouts(
        CollectConfig(ckpt=path, stats=stats, episodes=19, out=root / "id", v_min=V_MIN, seed=5),
        progress=False,
    )
    episodes = load_rollouts(out)
    scores = {k: [e.steps[k].reshape(-1) for e in episodes] for k in ("llmd", "acc")}
    ts = calibrate(scores, alpha=0.1)
    ts = dataclasses.replace(ts, bound_to=threshold_binding(episodes[0].meta))
    return path, stats, ts.save(root / "thresholds.json")


def test_collect_scored_alarms_at_about_the_calibrated_rate_on_the_id_suite(calibrated):
    """The failure prevented: the script stacked ACCScore's default v_min of 1 mm beside
    thresholds calibrated with v_min from the demonstrations, and FAIL alarmed on most
    successful steps. Built from the thresholds, it alarms on new ID episodes at about the
    calibrated rate (10% of episodes)."""
    path, stats, thresholds = calibrated
    summary = load_script().main(
        [
            *("--ckpt", str(path), "--stats", str(stats), "--thresholds", str(thresholds)),
            *("--queries", "240", "--seed", "11"),
        ]
    )
    assert summary["queries"] == 240 and summary["episodes"] == 20
    assert summary["episodes_alarmed"] <= 5, summary  # binomial(20, <= 0.1): P(> 5) < 1%
    assert summary["alarm_rate"] < 0.2, summary


def test_collect_scored_refuses_thresholds_of_another_checkpoint_or_task(calibrated, tmp_path):
    path, stats, thresholds = calibrated
    ts = ThresholdSet.load(thresholds)
    other = dataclasses.replace(ts, bound_to={**ts.bound_to, "task": "PushCube"})
    other.save(tmp_path / "t.json")
    with pytest.raises(ValueError, match="task='PushCube', not 'PickCube'"):
        load_script().main(
            ["--ckpt", str(path), "--stats", str(stats), "--thresholds", str(tmp_path / "t.json")]
        )


def test_hold_on_alarm_replaces_the_chunk_once_latched(ckpt):
    from tensordict import TensorDict

    from vlafail_rl.policies import FlowPolicyActor, load_policy

    policy, _ = load_policy(ckpt[0])
    hold = load_script().HoldOnAlarm(FlowPolicyActor(policy))
    td = TensorDict(
        {"observation": torch.randn(2, 42), "fail_alarm_latched": torch.tensor([[True], [False]])},
        [2],
    )
    out = hold(td)
    assert torch.count_nonzero(out["action"][0, :, :3]) == 0
    assert torch.count_nonzero(out["action"][1, :, :3]) > 0
