"""The GPU-batched path (physx_cuda): many envs in one process, partial resets by index.

Skipped without a CUDA device (see tests/conftest.py); run them on a CUDA machine with
``pytest -m gpu``.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from vlafail_rl.envs import ChunkConfig, ManiSkillEnv

pytestmark = [pytest.mark.gpu, pytest.mark.slow]


def make(num_envs: int = 8, **kw) -> ManiSkillEnv:
    return ManiSkillEnv(
        "PickCube",
        chunk=ChunkConfig(16, 8),
        num_envs=num_envs,
        sim_backend="physx_cuda",
        seed=0,
        **kw,
    )


def test_batched_env_passes_check_env_specs():
    env = make()
    assert env.batch_size == torch.Size([8])
    check_env_specs(env, seed=0)
    env.close()


def test_partial_reset_by_index_touches_only_the_masked_envs():
    env = make(4)
    td = env.reset()
    td["action"] = torch.zeros(4, 16, 4, device=env.device)
    td = env.step(td)["next"].clone()
    before = td["observation"].clone()
    td["_reset"] = torch.tensor([[True], [False], [False], [True]], device=env.device)
    after = env.reset(td)
    unchanged = torch.tensor([1, 2])
    torch.testing.assert_close(after["observation"][unchanged], before[unchanged], rtol=0, atol=0)
    assert not torch.equal(after["observation"][0], before[0])
    env.close()


def test_fixed_horizon_and_chunk_outputs_on_gpu():
    env = make(4, episode_length=16)
    td = env.rollout(3, break_when_any_done=False)
    assert td["next", "chunk_ee_pos"].shape == (4, 3, 16, 3)
    assert td["next", "done"][:, 1].all() and not td["next", "done"][:, 0].any()
    env.close()


def test_end_on_success_in_batched_envs_terminates_exactly_the_succeeding_envs():
    """Every env ends at its own first success (terminated) or at the horizon (truncated);
    TorchRL resets only the envs that are done, so the others keep their episodes."""
    env = make(8, episode_length=32, end_on_success=True)
    td = env.rollout(12, break_when_any_done=False)  # random chunks, 3 episodes' worth
    nxt = td["next"]
    torch.testing.assert_close(nxt["terminated"], nxt["success"], rtol=0, atol=0)
    assert not bool((nxt["terminated"] & nxt["truncated"]).any())
    torch.testing.assert_close(nxt["done"], nxt["terminated"] | nxt["truncated"], rtol=0, atol=0)
    # an env that is not done at query q keeps its episode seed at q + 1
    kept = ~nxt["done"][:, :-1, 0]
    seeds = td["episode_seed"][..., 0]
    assert bool((seeds[:, 1:][kept] == seeds[:, :-1][kept]).all())
    env.close()


def test_batched_rgb_envs_render_once_per_query_and_feed_an_image_policy():
    """GPU simulation with batched rendering: an image policy's chunks on num_envs envs; the
    once-per-query render gives the images and states of rendering every control step."""
    from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer, PolicyActor

    outs = []
    for every in (False, True):
        env = make(4, obs_mode="rgb", render_backend="gpu", observe_every_step=every)
        obs_dim = env.observation_spec["observation"].shape[-1]
        torch.manual_seed(0)
        cfg = FlowPolicyConfig(obs_dim=obs_dim, action_dim=4, width=32, depth=1, heads=2,
                               image_size=64)  # fmt: skip
        policy = FlowPolicy(cfg, Normalizer.fit(torch.randn(9, obs_dim), torch.rand(9, 4)))
        actor = PolicyActor(policy.eval().to(env.device), noise="fixed")
        outs.append(env.rollout(3, actor, break_when_any_done=False).cpu())
        env.close()
    fast, full = outs
    assert fast["next", "pixels"].shape[:2] == (4, 3) and fast["llmd_features"].shape[0] == 4
    for key in ("observation", "pixels", "ee_pos"):
        torch.testing.assert_close(fast["next", key], full["next", key], rtol=0, atol=0)
