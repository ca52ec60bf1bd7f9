"""Each OOD family measurably shifts what the policy faces, and stays solvable (real simulator)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlafail_rl.data.demos import make_demo
from vlafail_rl.envs import ChunkConfig, ManiSkillEnv, make_env

pytestmark = pytest.mark.slow

SEEDS = range(12)


def initial_cube_xy(suite: str) -> np.ndarray:
    env = ManiSkillEnv("PickCube", suite, seed=0)
    xy = []
    for _ in SEEDS:
        env.reset()
        xy.append(env._env.cube.pose.p[0, :2].numpy())
    env.close()
    return np.array(xy)


def test_layout_moves_objects_outside_the_training_region():
    id_xy, ood_xy = initial_cube_xy("id"), initial_cube_xy("layout")
    id_norm, ood_norm = np.abs(id_xy).max(1), np.abs(ood_xy).max(1)
    assert id_norm.max() <= 0.1 + 1e-6  # the training spawn square
    assert ood_norm.min() >= 0.1 - 1e-6 and ood_norm.max() <= 0.16 + 1e-6
    assert ood_norm.mean() > id_norm.mean() + 0.05


def test_place_sphere_layout_moves_the_ball_sideways_and_clear_of_the_bin():
    def ball_and_bin(suite):
        env = ManiSkillEnv("PlaceSphere", suite, seed=0)
        out = []
        for _ in SEEDS:
            env.reset()
            out.append((env._env.obj.pose.p[0, :2].numpy(), env._env.bin.pose.p[0, :2].numpy()))
        env.close()
        return np.array(out)

    ident, ood = ball_and_bin("id"), ball_and_bin("layout")
    for xy in (ident, ood):  # x stays in the training strip, left of the bin's
        assert (xy[:, 0, 0] >= -0.1 - 1e-6).all() and (xy[:, 0, 0] <= -0.05 + 1e-6).all()
        assert (xy[:, 1, 0] >= 0.0).all()
    assert np.abs(ident[:, 0, 1]).max() <= 0.1 + 1e-6
    ood_y = np.abs(ood[:, 0, 1])
    assert ood_y.min() >= 0.1 - 1e-6 and ood_y.max() <= 0.16 + 1e-6


def cube_physics(suite: str) -> tuple[float, float, float]:
    env = ManiSkillEnv("PickCube", suite, seed=0)
    env.reset()
    body = env._env.cube._bodies[0]
    friction = body.get_collision_shapes()[0].get_physical_material().dynamic_friction
    z = float(env._env.cube.pose.p[0, 2])
    env.close()
    return float(body.mass), float(friction), z


def test_object_suites_change_mass_friction_and_size():
    mass, friction, z = cube_physics("id")
    assert cube_physics("heavy")[0] == pytest.approx(4 * mass, rel=1e-5)
    assert cube_physics("slippery")[1] == pytest.approx(0.1)
    assert friction == pytest.approx(0.3)
    assert cube_physics("large")[2] == pytest.approx(
        1.25 * z, rel=1e-3
    )  # resting height = half size


def test_distractors_surround_the_object():
    env = ManiSkillEnv("PickCube", "distractors", seed=0)
    for _ in range(3):
        env.reset()
        cube = env._env.cube.pose.p[0, :2]
        dists = [float((d.pose.p[0, :2] - cube).norm()) for d in env._env.distractors]
        assert len(dists) == 3 and all(0.06 <= d <= 0.13 for d in dists)
    env.close()


def chunk_rollout(suite: str, queries: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    env = make_env("PickCube", suite, chunk=ChunkConfig(16, 8), seed=4)
    td = env.reset()
    obs, ee = [td["observation"]], [td["ee_pos"]]
    for k in range(queries):
        gen = torch.Generator().manual_seed(k)
        td["action"] = torch.rand(16, 4, generator=gen) * 2 - 1
        td = env.step(td)["next"].clone()
        obs.append(td["observation"])
        ee.append(td["ee_pos"])
    env.close()
    return torch.stack(obs), torch.stack(ee)


def test_actuation_and_sensing_suites_perturb_observations_and_motion():
    id_obs, id_ee = chunk_rollout("id")
    noisy_obs, noisy_ee = chunk_rollout("obs-noise")
    torch.testing.assert_close(noisy_ee, id_ee)  # the robot moves the same...
    err = (noisy_obs - id_obs).std().item()
    assert 0.005 < err < 0.02  # ...but sees its state with std-0.01 noise
    for suite in ("action-noise", "latency"):
        obs, ee = chunk_rollout(suite)
        torch.testing.assert_close(obs[0], id_obs[0])  # same initial state
        assert (ee[1:] - id_ee[1:]).norm(dim=-1).max() > 0.005  # different motion


@pytest.mark.parametrize("suite", ["layout", "heavy", "slippery", "large", "distractors"])
def test_physical_ood_suites_remain_solvable(suite):
    # "Not moving is never a valid action": ManiSkill's motion planner still solves the
    # perturbed task for some seed.
    results = [make_demo("PickCube", seed, suite=suite)["ok"] for seed in range(4)]
    assert any(results), f"the motion planner solved no {suite} episode"


def first_image(suite: str) -> torch.Tensor:
    env = ManiSkillEnv(
        "PickCube", suite, obs_mode="rgb", render_backend="cpu", seed=0, episode_length=4
    )
    pixels = env.reset()["pixels"].float()
    env.close()
    return pixels


def test_visual_suites_change_the_images_only_for_image_policies():
    base, recolor, dim = first_image("id"), first_image("recolor"), first_image("dim")

    # The red cube turns blue-green: strongly red pixels disappear.
    def red(img):
        return int(((img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)).sum())

    assert red(base) >= 10 and red(recolor) <= red(base) / 4
    assert dim.mean() < 0.7 * base.mean()  # darker scene
    with pytest.raises(ValueError, match="visual suites need obs_mode='rgb'"):
        ManiSkillEnv("PickCube", "dim")
