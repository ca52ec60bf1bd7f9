"""The benchmarks' policy: the default architecture with random weights, saved with LLMD
statistics bound to it (what a collection needs; the time does not depend on the weights)."""

from __future__ import annotations

from pathlib import Path

import torch

from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer, save_policy


def random_policy(obs_dim: int = 42, action_dim: int = 4) -> FlowPolicy:
    """PickCube-sized (42-d state, 4-d actions), seed 0, in eval mode."""
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=obs_dim, action_dim=action_dim)
    norm = Normalizer.fit(torch.randn(256, obs_dim), torch.randn(256, action_dim) * 0.3)
    return FlowPolicy(cfg, norm).eval()


def save_with_stats(policy: FlowPolicy, root: Path) -> tuple[Path, Path]:
    """Saves ``policy`` to ``root/ckpt`` and LLMD statistics of its features on random
    observations to ``root/stats.safetensors``; returns both paths."""
    fp = save_policy(policy, root / "ckpt")
    stats = LLMDStatistics.fit(
        [policy.last_layer_features(torch.randn(2048, policy.config.obs_dim))],
        checkpoint_fingerprint=fp,
        noise_seed=policy.config.noise_seed,
    )
    stats.save(root / "stats.safetensors")
    return root / "ckpt", root / "stats.safetensors"
