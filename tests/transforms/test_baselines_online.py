"""The online baseline transforms on the real simulator: equal to replay, per-env state, specs."""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from vlafail_rl.data.replay import replay_scores
from vlafail_rl.data.rollouts import Episode
from vlafail_rl.detectors import ace_cell_size, sample_diff_inputs, stac_scores
from vlafail_rl.envs import ChunkConfig, ManiSkillEnv
from vlafail_rl.policies import FlowPolicy, FlowPolicyActor, FlowPolicyConfig, Normalizer
from vlafail_rl.transforms import ACEScore, DiffScore, STACScore, baseline_generator_seed

pytestmark = pytest.mark.slow

MAKE = functools.partial(ManiSkillEnv, "PickCube", chunk=ChunkConfig(16, 8), episode_length=48)
SAMPLES = 4
CELL = torch.tensor([0.05, 0.05, 0.05, 0.2])


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=42, action_dim=4, width=32, depth=1, heads=2)
    gen = torch.Generator().manual_seed(0)
    norm = Normalizer.fit(
        torch.randn(64, 42, generator=gen), torch.randn(64, 4, generator=gen) * 0.3
    )
    return FlowPolicy(cfg, norm).eval()


def baselines(policy, seed=0):
    return Compose(
        ACEScore(policy, CELL, samples=SAMPLES, seed=seed),
        STACScore(policy, samples=SAMPLES, seed=seed),
        DiffScore(policy, samples=SAMPLES, seed=seed + 1),
    )


def test_online_scores_equal_replay_and_the_pure_functions(policy):
    env = TransformedEnv(MAKE(seed=0), baselines(policy))
    td = env.rollout(6, FlowPolicyActor(policy, noise="fixed", features=False))
    env.close()
    nxt = td["next"]
    episode_seed = int(td["episode_seed"][0])
    assert (td["episode_seed"] == episode_seed).all()  # one episode
    episode = Episode(
        index=0,
        seed=episode_seed,
        success=bool(nxt["success"][-1]),
        steps={"observation": td["observation"], "chunk": td["action"]},
        meta={},
    )
    # ACE and STAC: replay with the transforms' generator seed reproduces them
    replay = replay_scores(
        policy,
        episode,
        ("ace", "stac"),
        SAMPLES,
        CELL,
        seed=baseline_generator_seed(0, episode_seed),
    )
    torch.testing.assert_close(nxt["ace_score"], replay["ace"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(nxt["stac_score"], replay["stac"], rtol=1e-4, atol=1e-6)
    assert nxt["stac_score"][0] == 0 and bool((nxt["stac_score"][1:] != 0).all())
    assert bool((nxt["ace_score"] > 0).any())  # a non-trivial entropy somewhere
    # and the pure function on samples drawn step by step with that generator
    gen = torch.Generator().manual_seed(baseline_generator_seed(0, episode_seed))
    steps = torch.cat(
        [policy.sample_chunks(o[None], SAMPLES, generator=gen) for o in td["observation"]]
    )
    torch.testing.assert_close(
        nxt["stac_score"].squeeze(-1), stac_scores(steps, executed=8).float(), rtol=1e-4, atol=1e-6
    )
    # Diff: flow_loss on (t, noise) drawn step by step from its own generator (seed 1)
    gen = torch.Generator().manual_seed(baseline_generator_seed(1, episode_seed))
    expected = []
    for obs, chunk in zip(td["observation"], td["action"], strict=True):
        t, eps = sample_diff_inputs(1, SAMPLES, 16, 4, generator=gen)
        with torch.no_grad():
            expected.append(policy.flow_loss(obs[None], chunk[None], t, eps))
    torch.testing.assert_close(nxt["diff_score"].squeeze(-1), torch.cat(expected))
    assert bool((nxt["diff_score"] > 0).all())


def test_same_seed_same_scores_and_reset_reseeds(policy):
    actor = FlowPolicyActor(policy, noise="fixed", features=False)
    runs = []
    for _ in range(2):
        env = TransformedEnv(MAKE(seed=3, episode_length=16), baselines(policy))
        runs.append(env.rollout(6, actor, break_when_any_done=False)["next"])  # 3 episodes
        env.close()
    for key in ("ace_score", "stac_score", "diff_score"):
        torch.testing.assert_close(runs[0][key], runs[1][key], rtol=0, atol=0)
    stac = runs[0]["stac_score"].squeeze(-1)
    assert stac[0] == 0 and stac[2] == 0 and stac[4] == 0  # no previous samples after a reset
    assert stac[1] > 0 and stac[3] > 0 and stac[5] > 0
    # another seed draws other samples
    env = TransformedEnv(
        MAKE(seed=3, episode_length=16), DiffScore(policy, samples=SAMPLES, seed=7)
    )
    other = env.rollout(2, actor)["next"]
    env.close()
    assert not torch.equal(other["diff_score"], runs[0]["diff_score"][:2])


def test_cumulative_stac_is_the_running_sum(policy):
    actor = FlowPolicyActor(policy, noise="fixed", features=False)
    scores = {}
    for cumulative in (False, True):
        t = STACScore(policy, samples=SAMPLES, cumulative=cumulative)
        env = TransformedEnv(MAKE(seed=4), t)
        scores[cumulative] = env.rollout(4, actor)["next", "stac_score"].squeeze(-1)
        env.close()
    torch.testing.assert_close(scores[True], scores[False].cumsum(0))


def test_partial_reset_clears_only_the_reset_env(policy):
    env = TransformedEnv(
        SerialEnv(2, functools.partial(MAKE, episode_length=48)), baselines(policy)
    )
    env.set_seed(0)
    actor = FlowPolicyActor(policy, features=False)
    td = env.reset()
    for _ in range(3):
        td = env.step(actor(td))["next"].clone()
    ace, stac, diff = env.transform[0], env.transform[1], env.transform[2]
    prev_before = stac._prev.clone()
    states_before = [[g.get_state() for g in t._generators] for t in (ace, stac, diff)]
    td["_reset"] = torch.tensor([[True], [False]])
    out = env.reset(td)
    new_seed = int(out["episode_seed"][0])
    assert not stac._has_prev[0] and stac._has_prev[1]
    assert torch.equal(stac._prev[1], prev_before[1])  # env 1's previous samples are kept
    assert bool((stac._prev[0] == 0).all())
    for t, before in zip((ace, stac, diff), states_before, strict=True):
        # env 0's generator restarts from the new episode's seed; env 1's is untouched
        fresh = torch.Generator().manual_seed(baseline_generator_seed(t.seed, new_seed))
        assert torch.equal(t._generators[0].get_state(), fresh.get_state())
        assert torch.equal(t._generators[1].get_state(), before[1])
    nxt = env.step(actor(out))["next"]
    assert nxt["stac_score"][0] == 0 and nxt["stac_score"][1] > 0
    env.close()


def test_specs_and_bad_inputs(policy):
    env = TransformedEnv(MAKE(seed=1), baselines(policy))
    check_env_specs(env, seed=1)
    for key in ("ace_score", "stac_score", "diff_score"):
        assert env.observation_spec[key].shape == (1,)
    env.close()
    with pytest.raises(ValueError, match=r"cell_size must be \[D\] = \[4\]"):
        ACEScore(policy, torch.ones(3))
    with pytest.raises(ValueError, match="samples must be a positive int, got 0"):
        DiffScore(policy, samples=0)
    with pytest.raises(ValueError, match="overlap"):
        STACScore(policy, overlap=12)
    # the cell size of replay scoring is accepted as is
    ACEScore(policy, ace_cell_size(torch.randn(100, 4), 0.1))
