"""scripts/second_policy.py on a tiny real run: a policy that is not FlowPolicy (the MLP
flow policy, its own checkpoint format) goes through demos -> train -> fit-llmd -> collect ->
calibrate -> score -> evaluate -> report with nothing but its checkpoint path."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from vlafail_rl.calibration import ThresholdSet
from vlafail_rl.data.rollouts import load_rollouts
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.policies import MLPFlowPolicy, load_chunked_policy

pytestmark = pytest.mark.slow
SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "second_policy.py"

# 12 demos and 400 steps give a PushCube policy that succeeds often in distribution (so
# calibration has successes) but not always under the heavy-object suite (so the test set
# holds failures); cp_alpha 0.5 needs a single successful calibration episode.
TINY = [
    "--task", "PushCube",
    "--demos", "12",
    "--steps", "400",
    "--batch-size", "128",
    "--hidden", "256",
    "--eval-episodes", "2",
    "--collect.calibration-rollouts", "6",
    "--collect.test-episodes", "3",
    "--collect.suites", "id", "heavy",
    "--calibration.sizes", "2", "5",
    "--calibration.cp-alpha", "0.5",
    "--baselines.samples", "4",
    "--acc.overlaps", "2",
    "--seeds", "2",
    "--wandb-mode", "disabled",
]  # fmt: skip


def _script():
    spec = importlib.util.spec_from_file_location("second_policy", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module's annotations
    spec.loader.exec_module(module)
    return module


def test_the_mlp_flow_policy_goes_through_every_stage_to_the_report(tmp_path):
    out = tmp_path / "run"
    result = _script().main([*TINY, "--out", str(out)])
    ckpt = out / "policies" / "PushCube" / "checkpoint"
    policy, meta = load_chunked_policy(ckpt)
    assert isinstance(policy, MLPFlowPolicy)
    assert json.loads((ckpt / "config.json").read_text())["format"] == "vlafail-mlp-flow"
    summary = json.loads((ckpt.parent / "summary.json").read_text())
    assert summary["fingerprint"] == meta["fingerprint"] and summary["eval_episodes"] == 2
    assert not any(ev == "skipped" for _, ev in result["events"])

    # every detector input is bound to the foreign checkpoint
    run = out / "pipeline" / "PushCube"
    for seed in (0, 1):
        stats = LLMDStatistics.load(
            run / f"llmd-seed{seed}" / "llmd_stats.safetensors",
            expected_fingerprint=meta["fingerprint"],
            expected_shape=(policy.chunk_length, policy.feature_dim),
            expected_noise_seed=policy.noise_seed + seed,
        )
        assert stats.num_samples == 12 * 96  # every step of every demo
    calib = load_rollouts(run / "rollouts-calibration")
    assert len(calib) == 6 and any(e.success for e in calib), "the tiny policy never succeeded"
    assert {e.meta["fingerprint"] for e in calib} == {meta["fingerprint"]}
    ts = ThresholdSet.load(run / "thresholds" / "thresholds.json", require=["llmd", "acc"])
    assert ts.bound_to["checkpoint"] == meta["fingerprint"]

    # the report holds the detectors' rows and the baselines
    doc = json.loads(Path(result["metrics"]).read_text())
    assert doc["num_test"] == 6 and len(doc["seeds"]) == 2
    assert set(doc["summary"]) == {"ace", "diff", "stac", "acc", "llmd", "fail"}
    md = Path(result["report"]["markdown"]).read_text()
    for heading in ("Table 1 analogue", "Threshold-dependent", "Ablations", "Test rollouts"):
        assert heading in md
    table = md[md.index("AUCPR") :]
    header = next(line for line in table.splitlines() if line.startswith("| Task"))
    assert [c.strip() for c in header.strip("|").split("|")][1:] == [
        "ACE", "Diff", "STAC", "ACC", "LLMD", "FAIL", "Time (control)",
    ]  # fmt: skip
    assert next(line for line in table.splitlines() if line.startswith("| PushCube"))
    assert f"| PushCube | {summary['id_success']:.0%} | 6 (" in md  # train-eval ID success

    # a second run reuses the policy and every stage
    again = _script().main([*TINY, "--out", str(out)])
    assert again["summary"]["fingerprint"] == meta["fingerprint"]
    assert all(ev == "skipped" for _, ev in again["events"])
