"""Camera and background suites change what the camera sees, never the state (real simulator)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mani_skill.utils.sapien_utils import look_at

from vlafail_rl.envs import TASKS, ManiSkillEnv, get_suite, list_suites
from vlafail_rl.envs.registry import IMAGE_ONLY_FAMILIES, SUITES
from vlafail_rl.envs.tasks.ood import moved_camera_pose
from vlafail_rl.envs.tasks.tabletop import WORKSPACE_CAMERA, VLAFailPickCube
from vlafail_rl.policies.module import resize_pixels

NEW_SUITES = ("camera-shift", "camera-orbit", "table-color")
RESETS = 2


def first_frames(env: ManiSkillEnv) -> dict[str, torch.Tensor]:
    """``pixels``, ``observation`` and ``ee_pos`` after each of two seeded resets."""
    frames = [env.reset() for _ in range(RESETS)]
    return {k: torch.stack([f[k] for f in frames]) for k in ("pixels", "observation", "ee_pos")}


@pytest.fixture(scope="module")
def frames() -> dict[str, dict[str, torch.Tensor]]:
    """The first frames of PickCube (base seed 0) per suite, plus ``floor`` (the floor_color
    option, which no suite uses) and ``id-again`` (an ``id`` env built after the others:
    repainting one env's table must not leak into envs built later in the same process)."""
    settings = [(s, "PickCube", s, {}) for s in ("id", *NEW_SUITES)]
    settings += [("id-again", "PickCube", "id", {})]
    # PickCube's workspace camera sees no floor: StackCube keeps ManiSkill's wide view
    floor = {"floor_color": (0.8, 0.1, 0.8, 1.0)}
    settings += [("floor-base", "StackCube", "id", {}), ("floor", "StackCube", "id", floor)]
    envs, out = [], {}
    for key, task, suite, task_kwargs in settings:
        envs.append(
            ManiSkillEnv(
                task,
                suite,
                obs_mode="rgb",
                render_backend="cpu",
                seed=0,
                episode_length=4,
                task_kwargs=task_kwargs,
            )
        )
        out[key] = first_frames(envs[-1])
        camera = envs[-1]._env.unwrapped._sensor_configs["base_camera"]
        out[key]["camera_p"] = camera.pose.p.reshape(3).clone()
        out[key]["camera_fov"] = torch.tensor(camera.fov)
    # Closed only now: while one env lives, the next reuses SAPIEN's renderer (~1 s per env
    # instead of ~10 s for a fresh renderer on the CPU Vulkan device).
    for env in envs:
        env.close()
    return out


def assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    torch.testing.assert_close(a["observation"], b["observation"], rtol=0, atol=0)
    torch.testing.assert_close(a["ee_pos"], b["ee_pos"], rtol=0, atol=0)


def mean_abs_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.float() - b.float()).abs().mean())


@pytest.mark.slow
@pytest.mark.parametrize("suite", ["camera-shift", "camera-orbit"])
def test_camera_suites_move_the_image_not_the_state(frames, suite):
    base, moved = frames["id"], frames[suite]
    assert_same_state(base, moved)
    assert mean_abs_diff(base["pixels"], moved["pixels"]) > 8  # a different view (seen: 17, 24)


@pytest.mark.slow
def test_table_color_repaints_the_table_not_the_state(frames):
    base, painted = frames["id"], frames["table-color"]
    assert_same_state(base, painted)
    # The lower half of the image is mostly table: orange wood in id, slate blue here.
    table = slice(64, None)
    red_minus_blue = [
        float((f["pixels"][:, table, :, 0].float() - f["pixels"][:, table, :, 2].float()).mean())
        for f in (base, painted)
    ]
    assert red_minus_blue[0] > 30 and red_minus_blue[1] < -20
    assert torch.equal(base["pixels"], frames["id-again"]["pixels"])  # no leak to later envs


@pytest.mark.slow
def test_floor_color_repaints_the_floor_seen_beyond_the_table(frames):
    base, painted = frames["floor-base"], frames["floor"]
    assert_same_state(base, painted)
    changed = (base["pixels"] != painted["pixels"]).any(-1)  # [resets, H, W]
    assert changed[0].sum() > 1000  # the floor fills the top of the image (seen: ~5400 pixels)
    assert changed[0, :64].sum() > 10 * changed[0, 64:].sum()  # the table (bottom) is not hit


@pytest.mark.slow
def test_pickcube_images_come_from_the_workspace_camera_and_camera_suites_move_it(frames):
    eye, _, fov = WORKSPACE_CAMERA
    assert VLAFailPickCube.image_camera == WORKSPACE_CAMERA
    assert float(frames["id"]["camera_fov"]) == pytest.approx(fov)
    torch.testing.assert_close(frames["id"]["camera_p"], torch.tensor(eye))
    # the shift is applied to the workspace camera, not to ManiSkill's
    moved = frames["camera-shift"]["camera_p"] - frames["id"]["camera_p"]
    torch.testing.assert_close(moved, torch.tensor([0.0, 0.04, 0.03]))
    assert float(frames["camera-shift"]["camera_fov"]) == pytest.approx(fov)
    assert float(frames["floor-base"]["camera_fov"]) == pytest.approx(np.pi / 2)  # ManiSkill's
    # the red cube covers about 5 x 5 pixels of the policy's 64 x 64 image (2 x 2 at 90 deg)
    pix = resize_pixels(frames["id"]["pixels"], 64).int()
    red = (pix[..., 0] > 150) & (pix[..., 1] < 60) & (pix[..., 2] < 60)
    assert (red.sum((-1, -2)) >= 16).all(), red.sum((-1, -2))


@pytest.mark.parametrize("suite", NEW_SUITES)
def test_image_only_suites_refuse_state_observations(suite):
    family = SUITES[suite].family
    assert family in IMAGE_ONLY_FAMILIES
    with pytest.raises(ValueError, match=f"{family} suites need obs_mode='rgb', not 'state'"):
        ManiSkillEnv("PickCube", suite)
    with pytest.raises(ValueError, match="need obs_mode='rgb'"):
        get_suite("PickCube", SUITES[suite])  # a spec is checked too
    assert get_suite("PickCube", suite, obs_mode="rgb") is SUITES[suite]


@pytest.mark.parametrize("task", list(TASKS))
def test_list_suites_offers_the_new_suites_to_image_observations_only(task):
    assert set(NEW_SUITES) <= set(list_suites(task, "rgb"))
    assert not set(NEW_SUITES) & set(list_suites(task))


def test_camera_orbit_turns_about_the_look_at_point():
    pose = look_at(eye=[0.3, 0.0, 0.6], target=[-0.1, 0.0, 0.1]).sp
    target = np.array([-0.1, 0.0, 0.1])

    def axis_offset(p):  # distance of the target from the camera's optical axis (+x)
        m = p.to_transformation_matrix()
        rel = target - m[:3, 3]
        return float(np.linalg.norm(rel - (rel @ m[:3, 0]) * m[:3, 0])), m

    same = moved_camera_pose(pose)
    np.testing.assert_allclose(same.p, pose.p, atol=1e-6)
    np.testing.assert_allclose(same.q, pose.q, atol=1e-6)
    orbited = moved_camera_pose(pose, orbit_deg=(20.0, 10.0))
    offset, m = axis_offset(orbited)
    # the target (about 1 cm from the pivot) stays near the optical axis, at the same range
    assert offset < 0.02 and axis_offset(pose)[0] < 1e-6
    assert abs(np.linalg.norm(orbited.p - target) - np.linalg.norm(pose.p - target)) < 0.02
    assert orbited.p[2] > pose.p[2]  # positive pitch raises the camera
    assert abs(m[2, 1]) < 1e-6  # no roll: the camera's left axis stays horizontal
    shifted = moved_camera_pose(pose, shift=(0.0, 0.04, 0.03))
    np.testing.assert_allclose(shifted.p - pose.p, [0.0, 0.04, 0.03], atol=1e-6)
    np.testing.assert_allclose(shifted.q, pose.q, atol=1e-6)
