"""Smoke test of scripts/collect_scored.py: a user's collector, the transforms, a reaction."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from vlafail_rl.calibration import calibrate
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.policies import ChunkedFlowPolicy, FlowPolicyConfig, Normalizer, save_policy

pytestmark = pytest.mark.slow
SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "collect_scored.py"


def load_script():
    spec = importlib.util.spec_from_file_location("collect_scored", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_collect_scored_holds_position_after_an_alarm(tmp_path):
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=42, action_dim=4, width=32, depth=1, heads=2)
    policy = ChunkedFlowPolicy(cfg, Normalizer.fit(torch.randn(64, 42), torch.randn(64, 4) * 0.3))
    fp = save_policy(policy, tmp_path / "ckpt")
    LLMDStatistics.fit(
        [policy.last_layer_features(torch.randn(256, 42))], checkpoint_fingerprint=fp
    ).save(tmp_path / "stats.safetensors")
    # Thresholds at 0: every step alarms (LLMD > 0), so the reaction must engage from the second
    # query.
    calibrate({"llmd": [[0.0]], "acc": [[0.0]]}, alpha=0.5).save(tmp_path / "t.json")
    script = load_script()
    summary = script.main(
        [
            "--ckpt",
            str(tmp_path / "ckpt"),
            "--stats",
            str(tmp_path / "stats.safetensors"),
            "--thresholds",
            str(tmp_path / "t.json"),
            "--queries",
            "6",
        ]
    )
    assert summary["queries"] == 6 and summary["alarm_rate"] == 1.0
    # HoldOnAlarm replaces the chunk by a stationary one once the alarm is latched.
    from tensordict import TensorDict

    from vlafail_rl.policies import FlowPolicyActor

    hold = script.HoldOnAlarm(FlowPolicyActor(policy))
    td = TensorDict(
        {"observation": torch.randn(2, 42), "fail_alarm_latched": torch.tensor([[True], [False]])},
        [2],
    )
    out = hold(td)
    assert torch.count_nonzero(out["action"][0, :, :3]) == 0
    assert torch.count_nonzero(out["action"][1, :, :3]) > 0
