"""ManiSkillEnv on the real ManiSkill3 simulator (CPU, physx_cpu) and TorchRL's batched envs."""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import pytest
import torch
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from vlafail_rl.envs import (
    ChunkConfig,
    ManiSkillEnv,
    chunk_to_ee_positions,
    list_suites,
    make_env,
)

pytestmark = pytest.mark.slow

CHUNK = ChunkConfig(chunk_length=16, executed=8)


def zero_chunk_policy(td):
    """A stationary chunk: zero motion, gripper open."""
    action = torch.zeros(*td.batch_size, 16, 4)
    action[..., -1] = 1.0
    return td.set("action", action)


def still_policy(dim: int):
    def still(td):
        return td.set("action", torch.zeros(*td.batch_size, 16, dim))

    return still


def scripted_chunk(k: int) -> torch.Tensor:
    """A fixed, non-trivial chunk sequence (deterministic in the query index)."""
    gen = torch.Generator().manual_seed(k)
    return torch.rand(16, 4, generator=gen) * 2 - 1


def test_single_env_passes_check_env_specs():
    env = ManiSkillEnv("PickCube", chunk=CHUNK, seed=0)
    assert env.batch_size == torch.Size([])
    check_env_specs(env, seed=0)
    env.close()


def test_unchunked_env_passes_check_env_specs():
    env = ManiSkillEnv("PushCube", seed=1, episode_length=10)
    check_env_specs(env, seed=1)
    td = env.rollout(12, break_when_any_done=False)
    # Fixed horizon: done exactly at steps 10, never before (success never ends an episode).
    done = td["next", "done"].squeeze(-1)
    assert done.tolist() == [False] * 9 + [True] + [False, False]
    assert not td["next", "terminated"].any()
    env.close()


def test_parallel_env_passes_check_env_specs():
    make = functools.partial(ManiSkillEnv, "PickCube", chunk=CHUNK)
    env = ParallelEnv(2, make)
    check_env_specs(env, seed=0)
    env.close()


def test_chunk_outputs_are_the_integrated_chunk_from_the_query_pose():
    env = ManiSkillEnv("PickCube", chunk=CHUNK, seed=2)
    td = env.reset()
    query = td["ee_pos"].clone()
    td["action"] = scripted_chunk(0)
    out = env.step(td)["next"]
    torch.testing.assert_close(out["query_ee_pos"], query)
    expected = chunk_to_ee_positions(td["action"], query, "pd_ee_delta_pos", 0.1)
    torch.testing.assert_close(out["chunk_ee_pos"], expected)
    assert not torch.equal(out["ee_pos"], query)  # R actions were executed
    env.close()


def rollout_obs(seed: int, steps: int = 4) -> torch.Tensor:
    env = ManiSkillEnv("PickCube", chunk=CHUNK, seed=seed)
    td = env.reset()
    obs = [td["observation"]]
    for k in range(steps):
        td["action"] = scripted_chunk(k)
        td = env.step(td)["next"].clone()
        obs.append(td["observation"])
    env.close()
    return torch.stack(obs)


def test_identical_seeds_give_identical_rollouts():
    a, b, c = rollout_obs(5), rollout_obs(5), rollout_obs(6)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.equal(a[0], c[0])


def test_partial_reset_of_one_env_of_a_parallel_env():
    env = SerialEnv(2, functools.partial(ManiSkillEnv, "PickCube", chunk=CHUNK))
    env.set_seed(0)
    td = env.reset()
    td = env.step(zero_chunk_policy(td))["next"].clone()
    before = td["observation"].clone()
    seeds_before = td["episode_seed"].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    after = env.reset(td)
    # Env 0 started a new episode (new seed, new layout); env 1 is untouched.
    assert after["episode_seed"][0] != seeds_before[0]
    assert not torch.equal(after["observation"][0], before[0])
    torch.testing.assert_close(after["observation"][1], before[1], rtol=0, atol=0)
    assert after["episode_seed"][1] == seeds_before[1]
    env.close()


def test_parallel_and_serial_envs_agree_for_the_same_seed():
    make = functools.partial(ManiSkillEnv, "PickCube", chunk=CHUNK)
    outs = []
    for cls in (SerialEnv, ParallelEnv):
        env = cls(2, make)
        env.set_seed(3)
        outs.append(env.rollout(3, zero_chunk_policy)["next", "observation"])
        env.close()
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"task": "PickBall"}, "valid tasks: PickCube, StackCube"),
        ({"suite": "night"}, "valid suites: id, layout"),
        ({"suite": "large", "task": "StackCube"}, "valid suites"),
        ({"num_envs": 4}, "physx_cpu simulates one env"),
        ({"obs_mode": "depth"}, "obs_mode"),
        ({"horizon": 100, "chunk": CHUNK}, "multiple of executed"),
    ],
)
def test_bad_arguments_raise_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ManiSkillEnv(**kwargs)


def test_wrong_chunk_shape_raises():
    env = ManiSkillEnv("PickCube", chunk=CHUNK, seed=0)
    td = env.reset()
    td["action"] = torch.zeros(8, 4)
    with pytest.raises(ValueError, match=r"action chunk has shape \(8, 4\)"):
        env._step(td)
    env.close()


def test_every_task_builds_and_lists_its_suites():
    for task in (
        "PickCube",
        "StackCube",
        "PushCube",
        "PullCube",
        "LiftPegUpright",
        "PegInsertionSide",
        "PlaceSphere",
    ):
        suites = list_suites(task)
        assert suites[0] == "id" and "layout" in suites and "latency" in suites
        env = ManiSkillEnv(task, chunk=CHUNK, seed=0)
        td = env.rollout(1, still_policy(env.action_dim))
        assert td["next", "chunk_ee_pos"].shape == (1, 16, 3)
        env.close()


def test_rgb_observations():
    env = ManiSkillEnv("PickCube", obs_mode="rgb", render_backend="cpu", seed=0, episode_length=4)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["pixels"].dtype == torch.uint8 and td["pixels"].shape[-1] == 3
    env.close()


def test_rgb_chunk_renders_only_the_observed_step_and_equals_rendering_every_step():
    """A query's inner control steps skip the camera render (their images are never read):
    the same trajectory, images, rewards and success as rendering after every step."""
    outs = []
    for every in (False, True):
        env = ManiSkillEnv(
            "PickCube", chunk=CHUNK, obs_mode="rgb", render_backend="cpu", seed=0,
            observe_every_step=every,
        )  # fmt: skip
        outs.append(env.rollout(3, replay(torch.stack([scripted_chunk(k) for k in range(3)]))))
        env.close()
    fast, full = outs
    for key in full.keys(True, True):
        assert torch.equal(fast[key], full[key]), key
    assert int(full["next", "pixels"].float().std()) > 0  # a rendered scene


# ------------------------------------------------------------- stale contacts at reset
# PickCube's state observation: qpos (9), qvel (9), is_grasped (1), tcp pose (7), goal (3),
# cube pose (7), tcp->cube (3), cube->goal (3).
IS_GRASPED, TCP_TO_CUBE = 18, slice(36, 39)
GRASP_STEPS = 90


class GraspPolicy:
    """Closed-loop scripted grasp from the state observation: above the cube, down, close, lift.

    Unchunked ``pd_ee_delta_pos`` actions (one unit moves the TCP 0.1 m); it counts its steps.
    """

    def __init__(self) -> None:
        self.t = 0

    def __call__(self, td):
        to_cube = td["observation"][TCP_TO_CUBE]
        if self.t < 25:
            delta, grip = to_cube + torch.tensor([0.0, 0.0, 0.05]), 1.0
        elif self.t < 55:
            delta, grip = to_cube, 1.0
        elif self.t < 70:
            delta, grip = to_cube, -1.0
        else:
            delta, grip = torch.tensor([0.0, 0.0, 0.05]), -1.0
        self.t += 1
        action = torch.cat([(delta / 0.1).clamp(-1, 1), torch.tensor([grip])])
        return td.set("action", action)


def replay(actions: torch.Tensor):
    it = iter(actions)
    return lambda td: td.set("action", next(it))


def grasp_episode(env: ManiSkillEnv, seed: int):
    """Runs the scripted grasp from a reset to ``seed``; returns the trajectory."""
    td = env.reset_with_seed(seed)
    return env.rollout(GRASP_STEPS, GraspPolicy(), auto_reset=False, tensordict=td)


def assert_same_tensordict(a, b) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=f"{key} differs")


@pytest.fixture(scope="module")
def fresh_grasp():
    """A fresh env's reset to seed 5 and its scripted grasp (the reference)."""
    env = ManiSkillEnv("PickCube", seed=0)
    reset = env.reset_with_seed(5).clone()
    traj = grasp_episode(env, 5)
    env.close()
    assert traj["next", "observation"][-1, IS_GRASPED] == 1.0  # a contact-rich episode
    return reset, traj


@pytest.fixture
def env_after_a_grasp():
    """An env whose previous episode (seed 11) ended holding the cube."""
    env = ManiSkillEnv("PickCube", seed=0)
    traj = grasp_episode(env, 11)
    assert traj["next", "observation"][-1, IS_GRASPED] == 1.0
    yield env
    env.close()


def test_reset_after_a_grasp_has_no_stale_is_grasped(fresh_grasp, env_after_a_grasp):
    reset, _ = fresh_grasp
    after = env_after_a_grasp.reset_with_seed(5)
    assert after["observation"][IS_GRASPED] == 0.0
    assert_same_tensordict(after, reset)  # every entry, bit for bit


def test_trajectory_after_a_grasp_equals_the_fresh_envs_bit_for_bit(fresh_grasp, env_after_a_grasp):
    _, traj = fresh_grasp
    env = env_after_a_grasp
    td = env.reset_with_seed(5)
    again = env.rollout(GRASP_STEPS, replay(traj["action"]), auto_reset=False, tensordict=td)
    assert_same_tensordict(again, traj)


POLICY_CHUNKS = Path(__file__).parent / "data" / "pickcube_policy_chunks.safetensors"
"""Action chunks (H = 16, R = 8) a trained PickCube policy (the quick preset's checkpoint,
fixed noise) chose in one env for ManiSkill seeds 101, 202 and 303: grasps, and the episode
after them (its provenance is in the file's metadata). Replayed open loop, no policy runs."""


def _replay_chunks(env: EnvBase, chunks: dict, seed: int) -> torch.Tensor:
    env.seed_next_reset(seed)  # through the obs-noise transform too
    td = env.reset()
    obs = [td["observation"]]
    for chunk in chunks[f"seed{seed}"]:
        td["action"] = chunk
        td = env.step(td)["next"]
        obs.append(td["observation"])
    return torch.stack(obs)


@pytest.mark.parametrize("suite", ["id", "heavy", "distractors", "obs-noise"])
def test_an_episode_does_not_depend_on_the_episodes_before_it(suite):
    """The failure prevented: a resumed collection differed from an uninterrupted one from
    the first grasp on (LLMD by up to 15, ACC by 0.05), because a plain reset left PhysX's
    solver state of the episodes the same worker ran before. One suite per perturbation kind
    (in distribution, object, scene, sensing); before the fix, episode 303 after 101 and 202
    differed from a fresh env's by up to 8 mm on each of them."""
    from safetensors.torch import load_file

    chunks = load_file(str(POLICY_CHUNKS))
    env = make_env("PickCube", suite, chunk=ChunkConfig(16, 8), seed=0)
    _replay_chunks(env, chunks, 101)
    _replay_chunks(env, chunks, 202)
    after = _replay_chunks(env, chunks, 303)
    env.close()
    fresh_env = make_env("PickCube", suite, chunk=ChunkConfig(16, 8), seed=0)
    fresh = _replay_chunks(fresh_env, chunks, 303)
    fresh_env.close()
    torch.testing.assert_close(after, fresh, rtol=0, atol=0)


@pytest.mark.gpu
def test_gpu_partial_reset_does_not_step_the_other_envs():
    """The CPU contact refresh (a physics step) is not applied to GPU-batched envs, where it
    would advance every sub-scene: a partial reset leaves the other envs' state untouched."""
    env = ManiSkillEnv("PickCube", chunk=CHUNK, num_envs=4, sim_backend="physx_cuda", seed=0)
    td = env.reset()
    td["action"] = torch.zeros(4, 16, 4, device=env.device)
    td = env.step(td)["next"].clone()
    before = env._env.get_state().clone()
    td["_reset"] = torch.tensor([[True], [False], [False], [True]], device=env.device)
    env.reset(td)
    after = env._env.get_state()
    torch.testing.assert_close(after[1:3], before[1:3], rtol=0, atol=0)
    env.close()


# ------------------------------------------------------------------------ seeding
def test_parallel_env_workers_do_not_share_a_seed_by_default():
    make = functools.partial(ManiSkillEnv, "PickCube", chunk=CHUNK)
    env = ParallelEnv(2, make)
    td = env.reset()  # no set_seed: each worker drew its own base seed
    assert td["episode_seed"][0] != td["episode_seed"][1]
    assert not torch.equal(td["observation"][0], td["observation"][1])
    # set_seed stays reproducible (TorchRL chains distinct seeds over the workers)
    env.set_seed(7)
    seeded = env.rollout(2, zero_chunk_policy)
    env.close()
    again = ParallelEnv(2, make)
    again.set_seed(7)
    torch.testing.assert_close(again.rollout(2, zero_chunk_policy), seeded, rtol=0, atol=0)
    again.close()
    assert seeded["episode_seed"][0, 0] != seeded["episode_seed"][1, 0]


def test_seed_none_draws_a_logged_base_seed_and_explicit_seeds_reproduce(caplog):
    with caplog.at_level(logging.DEBUG, logger="vlafail_rl.envs.maniskill"):
        a = ManiSkillEnv("PickCube", chunk=CHUNK)
    b = ManiSkillEnv("PickCube", chunk=CHUNK)
    assert a.base_seed != b.base_seed
    assert f"base seed {a.base_seed} from OS entropy" in caplog.text
    first = a.reset()["episode_seed"]
    b.set_seed(a.base_seed)  # the logged base seed reruns the same episodes
    assert b.reset()["episode_seed"] == first
    a.close()
    b.close()
    c = ManiSkillEnv("PickCube", chunk=CHUNK, seed=4)
    assert c.base_seed == 4
    c.close()
