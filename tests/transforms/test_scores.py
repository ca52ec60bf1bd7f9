"""The score transforms on the real simulator: online equals offline, partial resets, specs."""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from vlafail_rl.calibration import calibrate
from vlafail_rl.detectors import LLMDStatistics, acc_scores
from vlafail_rl.envs import ChunkConfig, ManiSkillEnv
from vlafail_rl.policies import FlowPolicy, FlowPolicyActor, FlowPolicyConfig, Normalizer
from vlafail_rl.transforms import ACCScore, FailureMonitor, LLMDScore

pytestmark = pytest.mark.slow

MAKE = functools.partial(ManiSkillEnv, "PickCube", chunk=ChunkConfig(16, 8), episode_length=48)


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=42, action_dim=4, width=32, depth=1, heads=2)
    gen = torch.Generator().manual_seed(0)
    norm = Normalizer.fit(
        torch.randn(64, 42, generator=gen), torch.randn(64, 4, generator=gen) * 0.3
    )
    return FlowPolicy(cfg, norm).eval()


@pytest.fixture(scope="module")
def stats(policy):
    return LLMDStatistics.fit(
        [policy.last_layer_features(torch.randn(256, 42))], checkpoint_fingerprint="fp"
    )


def thresholds():
    return calibrate({"llmd": [[30.0], [40.0]], "acc": [[0.5], [0.6]]}, alpha=0.5)


def scored_env(base, stats):
    return TransformedEnv(
        base,
        Compose(LLMDScore(stats), ACCScore(executed=8, v_min=1e-2), FailureMonitor(thresholds())),
    )


def test_online_scores_equal_the_offline_functions(policy, stats):
    env = scored_env(MAKE(seed=0), stats)
    td = env.rollout(6, FlowPolicyActor(policy, noise="random"))  # horizon 48 = 6 queries
    nxt = td["next"]
    torch.testing.assert_close(
        nxt["llmd_score"].squeeze(-1), stats.score(td["llmd_features"]).float()
    )
    offline_acc = acc_scores(nxt["chunk_ee_pos"].double(), executed=8, v_min=1e-2).float()
    torch.testing.assert_close(nxt["acc_score"].squeeze(-1), offline_acc, rtol=1e-4, atol=1e-6)
    alarm = (nxt["llmd_score"] > 40.0) | (nxt["acc_score"] > 0.6)
    assert torch.equal(nxt["fail_alarm"], alarm)
    assert torch.equal(nxt["fail_alarm_latched"].squeeze(-1), alarm.squeeze(-1).cummax(0).values)
    first = int(alarm.squeeze(-1).float().argmax()) if alarm.any() else -1
    assert int(nxt["fail_first_alarm_step"][-1]) == first
    assert env.observation_spec.is_in(nxt.select(*env.observation_spec.keys(True, True)))
    env.close()


def test_acc_and_monitor_pass_check_env_specs():
    ts = calibrate({"acc": [[0.5], [0.6]]}, alpha=0.5, fail_members=("acc",))
    env = TransformedEnv(MAKE(seed=1), Compose(ACCScore(executed=8), FailureMonitor(ts)))
    check_env_specs(env, seed=1)
    env.close()


def test_scores_reset_with_each_episode(policy, stats):
    env = scored_env(MAKE(seed=2, episode_length=16), stats)
    td = env.rollout(
        6, FlowPolicyActor(policy), break_when_any_done=False
    )  # 3 episodes of 2 queries
    acc = td["next", "acc_raw"].squeeze(-1)
    assert acc[0] == 0 and acc[2] == 0 and acc[4] == 0  # no previous chunk after a reset
    assert acc[1] > 0 and acc[3] > 0
    assert td["next", "fail_step"].squeeze(-1).tolist() == [0, 1, 0, 1, 0, 1]
    env.close()


def test_partial_reset_clears_only_the_reset_env(policy, stats):
    env = TransformedEnv(
        SerialEnv(2, functools.partial(MAKE, episode_length=48)), ACCScore(executed=8)
    )
    env.set_seed(0)
    actor = FlowPolicyActor(policy, features=False)
    td = env.reset()
    for _ in range(3):
        td = env.step(actor(td))["next"].clone()
    ema_before, chunk_before = td["acc_ema"].clone(), td["acc_prev_chunk"].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    state = env.reset(td)  # the state lives in the tensordict, not in the transform
    assert state["acc_ema"][0] == 0 and state["acc_queries"][0] == 0
    assert (state["acc_prev_chunk"][0] == 0).all()
    assert state["acc_ema"][1] == ema_before[1] and state["acc_queries"][1] == 3
    assert torch.equal(state["acc_prev_chunk"][1], chunk_before[1])
    env.close()


def test_parallel_and_single_env_collection_give_identical_scores(policy, stats):
    # The chunks are scripted (the same for every env), so that the simulated trajectories do
    # not depend on the batch size of the policy's float32 matrix products; the features and
    # every score are still computed online by the policy and the transforms.
    actor = FlowPolicyActor(policy, noise="fixed")
    wave = torch.linspace(-0.6, 0.6, 16)

    def scripted(td):
        td = actor(td)
        chunk = torch.stack([wave, wave.flip(0), 0.3 * wave, torch.ones(16)], dim=-1)
        return td.set("action", chunk.expand(*td.batch_size, 16, 4).clone())

    keys = ("llmd_score", "acc_score", "fail_alarm")
    single, seed = [], 0
    for _ in range(2):  # one env at a time, seeded as TorchRL seeds the workers (a chain)
        env = scored_env(MAKE(), stats)
        seed = env.set_seed(seed)
        single.append(env.rollout(6, scripted)["next"].select(*keys))
        env.close()
    par = scored_env(ParallelEnv(2, MAKE), stats)
    par.set_seed(0)
    batched = par.rollout(6, scripted)["next"].select(*keys)
    par.close()
    expected = torch.stack(single)
    torch.testing.assert_close(batched["llmd_score"], expected["llmd_score"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(batched["acc_score"], expected["acc_score"], rtol=0, atol=0)
    assert torch.equal(batched["fail_alarm"], expected["fail_alarm"])


def test_bad_inputs(policy, stats):
    env = scored_env(MAKE(seed=0), stats)
    with pytest.raises(ValueError, match="writes no LLMD features"):
        env.rollout(2, FlowPolicyActor(policy, features=False))
    env.close()
    with pytest.raises(ValueError, match="fitted for checkpoint 'fp', not 'other'"):
        LLMDScore(stats, expected_fingerprint="other")
    with pytest.raises(ValueError, match=r"no threshold for \['stac'\]"):
        FailureMonitor(thresholds(), detectors=("llmd", "stac"))
    plain = TransformedEnv(ManiSkillEnv("PickCube", seed=0, episode_length=8), ACCScore(executed=8))
    with pytest.raises(ValueError, match="needs an env with chunk execution"):
        plain.rollout(1)
    plain.close()


def test_llmd_features_in_the_spec_so_check_env_specs_and_random_rollouts_pass(stats):
    env = TransformedEnv(
        ManiSkillEnv("PickCube", chunk=ChunkConfig(16, 8), seed=0),
        Compose(LLMDScore(stats), ACCScore(executed=8)),
    )
    spec = env.full_action_spec["llmd_features"]
    assert spec.shape == (16, stats.feature_dim) and spec.dtype == torch.float32
    check_env_specs(env, seed=0)
    td = env.rollout(3)  # a random policy: rand_action draws the features too
    assert td["llmd_features"].shape == (3, 16, stats.feature_dim)
    score = td["next", "llmd_score"].squeeze(-1)
    assert torch.isfinite(score).all() and (score > 0).all()
    torch.testing.assert_close(score, stats.score(td["llmd_features"]).float())
    env.close()


def test_llmd_features_spec_outside_a_parallel_env(stats):
    env = TransformedEnv(
        ParallelEnv(2, MAKE), Compose(LLMDScore(stats), ACCScore(executed=8, v_min=1e-2))
    )
    assert env.full_action_spec["llmd_features"].shape == (2, 16, stats.feature_dim)
    check_env_specs(env, seed=0)
    env.close()


def test_llmd_features_spec_takes_h_from_the_chunk_when_the_statistics_lack_it():
    fitted = LLMDStatistics.fit([torch.randn(64, 16, 8)], token_wise=False)
    unknown = LLMDStatistics(fitted.mean, fitted.covariance, token_wise=False, num_tokens=0)
    env = TransformedEnv(MAKE(seed=0), LLMDScore(unknown))
    assert env.full_action_spec["llmd_features"].shape == (16, 8)
    env.close()
    plain = TransformedEnv(ManiSkillEnv("PickCube", seed=0, episode_length=8), LLMDScore(unknown))
    with pytest.raises(ValueError, match="cannot tell the number of feature tokens"):
        _ = plain.full_action_spec
    plain.close()


def test_acc_transform_with_the_debiased_start_equals_the_offline_scores():
    env = TransformedEnv(MAKE(seed=4, episode_length=48), ACCScore(executed=8, start="debiased"))
    td = env.rollout(6)  # random chunks, one episode of 6 queries
    env.close()
    offline = acc_scores(td["next", "chunk_ee_pos"].double(), executed=8, start="debiased")
    torch.testing.assert_close(
        td["next", "acc_score"].squeeze(-1), offline.float(), rtol=1e-4, atol=1e-6
    )
    assert float(td["next", "acc_score"][0]) == 0.0


def bound_thresholds(stats, v_min=0.01096):
    """Thresholds as `vlafail calibrate` writes them: bound to ACC's settings and the stats."""
    import dataclasses

    acc = {"chunk_length": 16, "executed": 8, "v_min": v_min, "ema": 0.9, "start": "zero"}
    binding = {"checkpoint": "fp", "llmd_stats": stats.digest(), "acc": acc}
    return dataclasses.replace(thresholds(), bound_to=binding)


def test_monitor_refuses_an_acc_transform_with_other_settings_than_its_thresholds(stats):
    """The failure prevented: scripts/collect_scored.py stacked ACCScore's default v_min of
    1 mm beside thresholds calibrated with v_min from the demonstrations (10.96 mm), and FAIL
    alarmed on most successful steps."""
    env = TransformedEnv(
        MAKE(seed=0),
        Compose(LLMDScore(stats), ACCScore(executed=8), FailureMonitor(bound_thresholds(stats))),
    )
    with pytest.raises(ValueError, match=r"ACC v_min=0\.001 .*calibrated with 0\.01096"):
        env.reset()
    env.close()


def test_monitor_refuses_llmd_statistics_other_than_its_thresholds(policy, stats):
    other = LLMDStatistics.fit(
        [policy.last_layer_features(torch.randn(256, 42)) + 1.0], checkpoint_fingerprint="fp"
    )
    env = TransformedEnv(
        MAKE(seed=0),
        Compose(
            LLMDScore(other),
            ACCScore(executed=8, v_min=0.01096),
            FailureMonitor(bound_thresholds(stats)),
        ),
    )
    with pytest.raises(ValueError, match=r"LLMD statistics .*calibrated with statistics"):
        env.reset()
    env.close()


def test_scored_transforms_match_the_thresholds_and_score_like_the_offline_functions(policy, stats):
    from vlafail_rl.transforms import scored_transforms

    ts = bound_thresholds(stats)
    env = TransformedEnv(MAKE(seed=0), scored_transforms(ts, stats))
    td = env.rollout(6, FlowPolicyActor(policy, noise="random"))
    nxt = td["next"]
    offline = acc_scores(nxt["chunk_ee_pos"].double(), executed=8, v_min=0.01096).float()
    torch.testing.assert_close(nxt["acc_score"].squeeze(-1), offline, rtol=1e-4, atol=1e-6)
    alarm = (nxt["llmd_score"] > ts["llmd"]) | (nxt["acc_score"] > ts["acc"])
    assert torch.equal(nxt["fail_alarm"], alarm)
    env.close()
    with pytest.raises(ValueError, match="not the ones the thresholds were calibrated with"):
        scored_transforms(bound_thresholds(stats), LLMDStatistics.fit([torch.randn(64, 16, 32)]))
