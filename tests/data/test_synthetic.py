"""The synthetic rollout generator: deterministic, shaped, and with the promised structure."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlafail_rl.data.synthetic import SyntheticConfig, SyntheticPolicyWorld
from vlafail_rl.detectors import LLMDStatistics, acc_scores


def test_deterministic_for_a_seed():
    a = SyntheticPolicyWorld(SyntheticConfig(steps=6)).rollouts(5, generator_seed=3)
    b = SyntheticPolicyWorld(SyntheticConfig(steps=6)).rollouts(5, generator_seed=3)
    for x, y in zip(a.features + a.chunks, b.features + b.chunks, strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    assert a.mode == b.mode


def test_failure_modes_move_the_signal_they_claim():
    cfg = SyntheticConfig(steps=30, failure_rate=0.5)
    world = SyntheticPolicyWorld(cfg)
    stats = LLMDStatistics.fit(world.training_features(5000))
    roll = world.rollouts(120, generator_seed=0)
    late_llmd = {m: [] for m in ("success", "shift", "erratic", "both")}
    late_acc = {m: [] for m in late_llmd}
    for f, c, m in zip(roll.features, roll.chunks, roll.mode, strict=True):
        late_llmd[m].append(float(stats.score(f[-5:]).mean()))
        late_acc[m].append(float(acc_scores(c.double(), cfg.executed)[-5:].mean()))
    med = {k: (np.median(late_llmd[k]), np.median(late_acc[k])) for k in late_llmd}
    assert med["shift"][0] > 3 * med["success"][0]  # LLMD sees shifted features
    assert med["erratic"][1] > 3 * med["success"][1]  # ACC sees inconsistent chunks
    assert med["erratic"][0] < 2 * med["success"][0]  # erratic features stay in distribution


def test_config_validation():
    with pytest.raises(ValueError, match="executed < chunk_length"):
        SyntheticConfig(executed=16, chunk_length=16)
    with pytest.raises(ValueError, match="failure_rate"):
        SyntheticConfig(failure_rate=1.0)
