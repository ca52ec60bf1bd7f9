"""FlowPolicyActor drives the real ManiSkill env inside TorchRL's collector."""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.collectors import Collector

from vlafail_rl.envs import ChunkConfig, ManiSkillEnv
from vlafail_rl.policies import FlowPolicy, FlowPolicyActor, FlowPolicyConfig, Normalizer

pytestmark = pytest.mark.slow


def test_collector_rollouts_carry_chunks_and_features():
    make = functools.partial(ManiSkillEnv, "PickCube", chunk=ChunkConfig(16, 8), seed=0)
    env = make()
    obs_dim = env.observation_spec["observation"].shape[-1]
    env.close()
    cfg = FlowPolicyConfig(obs_dim=obs_dim, action_dim=4, width=32, depth=1, heads=2)
    policy = FlowPolicy(cfg, Normalizer.fit(torch.randn(64, obs_dim), torch.rand(64, 4) * 0.2))
    actor = FlowPolicyActor(policy, noise="fixed")
    collector = Collector(make, actor, frames_per_batch=6, total_frames=12)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    td = batches[0]
    assert td["action"].shape == (6, 16, 4) and td["llmd_features"].shape == (6, 16, 32)
    # the features written are the policy's LLMD features of the observation it acted on
    torch.testing.assert_close(td["llmd_features"], policy.last_layer_features(td["observation"]))
