"""The sensing and actuation perturbations as transforms around the real simulator."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from vlafail_rl.envs import (
    ActionLatency,
    ActionNoise,
    ChunkConfig,
    ManiSkillEnv,
    ObservationNoise,
    get_suite,
    make_env,
    suite_transforms,
)

pytestmark = pytest.mark.slow

CHUNK = ChunkConfig(16, 8)
LENGTH = 16  # two queries per episode


def _chunks(n: int, seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.rand(16, 4, generator=gen) * 2 - 1 for _ in range(n)]


def _run(env, chunks: list[torch.Tensor], episodes: int = 1) -> list[dict[str, torch.Tensor]]:
    """Per step (reset included): observation, ee_pos and the entries the step wrote."""
    out, it = [], iter(chunks)
    for _ in range(episodes):
        td = env.reset()
        out.append(td.clone())
        for _ in range(LENGTH // CHUNK.executed):
            td["action"] = next(it)
            td = env.step(td)["next"].clone()
            out.append(td)
    return out


def _id_env(**kwargs) -> ManiSkillEnv:
    return ManiSkillEnv("PickCube", chunk=CHUNK, seed=3, episode_length=LENGTH, **kwargs)


@pytest.mark.parametrize("k", [2, 10])  # k < R and k >= R (the queue spans queries)
def test_latency_runs_the_intended_actions_k_steps_late(k):
    chunks = _chunks(4)
    env = TransformedEnv(_id_env(), ActionLatency(k, executed=8))
    late = _run(env, chunks, episodes=2)
    # closed form: per episode, the executed sequence is the intended one (each query's
    # first R actions) shifted by k, the episode's first action repeated in front
    shifted = []
    for ep in range(2):
        episode = chunks[2 * ep : 2 * ep + 2]
        intended = torch.cat([c[:8] for c in episode])
        seq = torch.cat([intended[:1].expand(k, 4), intended])
        shifted += [torch.cat([seq[8 * q : 8 * q + 8], c[8:]]) for q, c in enumerate(episode)]
    plain = _run(_id_env(), shifted, episodes=2)
    for a, b in zip(late, plain, strict=True):
        assert torch.equal(a["observation"], b["observation"])
        assert torch.equal(a["ee_pos"], b["ee_pos"])
    # the queue holds the last k intended actions, still to run
    assert torch.equal(late[2]["latency_queue"], torch.cat([chunks[0][:8], chunks[1][:8]])[-k:])
    assert not bool(late[2]["latency_fill"]) and bool(late[3]["latency_fill"])
    # chunk_ee_pos is the plan of the policy's chunk, not of the delayed actions
    plan = env.chunk_positions(chunks[0].unsqueeze(0), late[0]["ee_pos"].unsqueeze(0))[0]
    assert torch.equal(late[1]["chunk_ee_pos"], plan)
    env.close()


def test_noise_is_seeded_by_the_episode_and_std_zero_is_the_identity():
    chunks = _chunks(2)
    plain = _run(_id_env(), chunks)

    def equal(a, b, key):
        return all(torch.equal(x[key], y[key]) for x, y in zip(a, b, strict=True))

    zero = Compose(ObservationNoise(0.0), ActionLatency(0, 8), ActionNoise(0.0, executed=8))
    same = _run(TransformedEnv(_id_env(), zero), chunks)
    assert equal(same, plain, "observation")

    def twice(transform):
        """Two runs of the same episode (and one of the next seed's): the same noise."""
        env = TransformedEnv(_id_env(), transform)
        first = _run(env, chunks)
        env.seed_next_reset(int(first[0]["episode_seed"]))
        again = _run(env, chunks)
        env.seed_next_reset(int(first[0]["episode_seed"]) + 1)
        other = _run(env, chunks)
        env.close()
        return first, again, other

    obs_a, obs_b, _ = twice(ObservationNoise(0.01))
    assert equal(obs_a, obs_b, "observation")
    err = obs_a[0]["observation"] - plain[0]["observation"]  # same state, noise on top
    assert 0.004 < err.std().item() < 0.02
    assert torch.equal(obs_a[1]["ee_pos"], plain[1]["ee_pos"])  # the robot moves the same

    act_a, act_b, act_other = twice(ActionNoise(0.25, executed=8))
    assert equal(act_a, act_b, "ee_pos")
    assert not torch.equal(act_a[1]["ee_pos"], plain[1]["ee_pos"])
    assert not torch.equal(act_other[1]["ee_pos"], act_a[1]["ee_pos"])  # other seed
    # ACC's plan is the policy's chunk, not the noisy actions
    assert torch.equal(act_a[1]["chunk_ee_pos"], plain[1]["chunk_ee_pos"])


def test_make_env_appends_the_suite_perturbations():
    assert isinstance(make_env("PickCube", "id", chunk=CHUNK), ManiSkillEnv)
    want = {
        "obs-noise": (ObservationNoise, "std", 0.01),
        "action-noise": (ActionNoise, "std", 0.25),
        "latency": (ActionLatency, "steps", 2),
    }
    for suite, (cls, attr, value) in want.items():
        env = make_env("PickCube", suite, chunk=CHUNK, seed=0)
        (t,) = env.transform
        assert type(t) is cls and getattr(t, attr) == value
        if cls is not ObservationNoise:
            assert t.executed == 8
        assert suite_transforms(get_suite("PickCube", suite), None)[0].__class__ is cls
        env.close()
    assert suite_transforms(get_suite("PickCube", "heavy"), CHUNK) == []


@pytest.mark.parametrize("suite", ["obs-noise", "action-noise", "latency"])
def test_maniskill_env_refuses_a_perturbing_suite(suite):
    with pytest.raises(ValueError, match=rf"suite '{suite}'.*make_env\(task, '{suite}'"):
        ManiSkillEnv("PickCube", suite)


def test_latency_env_specs_and_seeded_resets():
    env = make_env("PickCube", "latency", chunk=CHUNK, seed=0, episode_length=LENGTH)
    check_env_specs(env)
    with pytest.raises(RuntimeError, match="seed_next_reset"):
        env.reset_with_seed(5)  # would bypass the transforms
    env.close()
    env = make_env("PickCube", "obs-noise", seed=0, episode_length=LENGTH)
    env.seed_next_reset(5)
    first = env.reset()
    env.reset()
    env.seed_next_reset(5)
    again = env.reset()
    assert int(again["episode_seed"]) == 5
    assert torch.equal(first["observation"], again["observation"])  # same episode, same noise
    env.close()


def test_latency_reset_keeps_the_queue_of_the_envs_not_reset():
    t = ActionLatency(2, executed=8)
    queue = torch.arange(2 * 2 * 4, dtype=torch.float32).reshape(2, 2, 4)
    fill = torch.tensor([[False], [False]])
    before = TensorDict(
        {"_reset": torch.tensor([[True], [False]]), "latency_queue": queue, "latency_fill": fill},
        batch_size=[2],
    )
    after = t._reset(before, TensorDict(batch_size=[2]))
    assert torch.equal(after["latency_queue"][0], torch.zeros(2, 4))
    assert torch.equal(after["latency_queue"][1], queue[1])
    assert after["latency_fill"].flatten().tolist() == [True, False]
