"""The robot-state, lighting and photometric suites (issue 24 item 3), on the real simulator."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from vlafail_rl.envs import TASKS, ManiSkillEnv, get_suite, list_suites, make_env, suite_transforms
from vlafail_rl.envs.photometric import JpegCompression, PixelBlur, PixelNoise, gaussian_kernel
from vlafail_rl.envs.registry import (
    IMAGE_ONLY_FAMILIES,
    SUITES,
    register_suite,
    unregister_suite,
)

ROBOT_SUITES = ("robot-init-mild", "robot-init")
LIGHT_SUITES = ("light-side", "light-warm")
PHOTOMETRIC_SUITES = ("pixel-noise", "blur", "jpeg")
IMAGE_SUITES = LIGHT_SUITES + PHOTOMETRIC_SUITES
# the Panda's rest pose, which ManiSkill's TableSceneBuilder perturbs by N(0, 0.02) per joint
PANDA_REST = torch.tensor([0.0, np.pi / 8, 0.0, -np.pi * 5 / 8, 0.0, np.pi * 3 / 4, np.pi / 4])
RESETS = 4


# ------------------------------------------------------------------------------ registry
def test_new_suites_are_registered_in_their_families():
    assert {SUITES[s].family for s in ROBOT_SUITES} == {"robot-state"}
    assert {SUITES[s].family for s in LIGHT_SUITES} == {"visual"}
    assert {SUITES[s].family for s in PHOTOMETRIC_SUITES} == {"photometric"}
    assert "photometric" in IMAGE_ONLY_FAMILIES and "robot-state" not in IMAGE_ONLY_FAMILIES
    assert [SUITES[s].perturbs for s in ("robot-init", "light-side", "pixel-noise")] == [
        False,
        False,
        True,
    ]


@pytest.mark.parametrize("task", list(TASKS))
def test_robot_suites_are_offered_to_every_obs_mode_and_image_suites_to_rgb_only(task):
    state, rgb = set(list_suites(task)), set(list_suites(task, "rgb"))
    assert set(ROBOT_SUITES) <= state and set(ROBOT_SUITES) <= rgb
    assert set(IMAGE_SUITES) <= rgb and not set(IMAGE_SUITES) & state


@pytest.mark.parametrize("suite", IMAGE_SUITES)
def test_image_only_new_suites_refuse_state_observations(suite):
    family = SUITES[suite].family
    with pytest.raises(ValueError, match=f"{family} suites need obs_mode='rgb', not 'state'"):
        make_env("PickCube", suite)
    with pytest.raises(ValueError, match="need obs_mode='rgb'"):
        get_suite("PickCube", SUITES[suite])
    assert get_suite("PickCube", suite, obs_mode="rgb") is SUITES[suite]


def test_suite_transforms_of_the_photometric_suites():
    def kinds(suite):
        return [type(t) for t in suite_transforms(get_suite("PickCube", suite, "rgb"))]

    assert kinds("pixel-noise") == [PixelNoise]
    assert kinds("blur") == [PixelBlur]
    assert kinds("jpeg") == [JpegCompression]
    assert kinds("light-side") == [] and kinds("robot-init") == []
    (jpeg,) = suite_transforms(get_suite("PickCube", "jpeg", "rgb"))
    assert jpeg.quality == 15 and jpeg.in_keys == ["pixels"]
    # a user suite with all three gets them in a camera's order: optics, sensor, encoder
    register_suite(
        "test-bad-camera",
        "photometric",
        "x",
        pixel_noise_std=3.0,
        blur_sigma=1.0,
        jpeg_quality=50,
    )
    try:
        assert kinds("test-bad-camera") == [PixelBlur, PixelNoise, JpegCompression]
    finally:
        unregister_suite("test-bad-camera")


def test_maniskill_env_refuses_a_photometric_suite_naming_make_env():
    with pytest.raises(ValueError, match=r"jpeg_quality=15\).*make_env\(task, 'jpeg'"):
        ManiSkillEnv("PickCube", "jpeg", obs_mode="rgb", render_backend="cpu")


def one_line_error(match: str):
    """``pytest.raises(ValueError, match=...)`` that also checks the message is one line."""

    class _Check:
        def __enter__(self):
            self._ctx = pytest.raises(ValueError, match=match)
            self._info = self._ctx.__enter__()
            return self._info

        def __exit__(self, *exc):
            out = self._ctx.__exit__(*exc)
            assert "\n" not in str(self._info.value), str(self._info.value)
            return out

    return _Check()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"pixel_noise_std": -1.0}, r"pixel_noise_std must be >= 0, got -1\.0"),
        ({"blur_sigma": -0.5}, r"blur_sigma must be >= 0, got -0\.5"),
        ({"jpeg_quality": 0}, r"jpeg_quality must be an int in 1\.\.100 \(or None\), got 0"),
        ({"jpeg_quality": 101}, r"got 101"),
        ({"jpeg_quality": 15.5}, r"got 15\.5"),
    ],
)
def test_register_suite_refuses_bad_photometric_settings(kwargs, match):
    with one_line_error(match):
        register_suite("test-bad", "photometric", "x", **kwargs)
    assert "test-bad" not in SUITES


def test_photometric_transforms_refuse_bad_settings():
    with one_line_error(r"pixel noise std must be >= 0 \(uint8 units\), got -2"):
        PixelNoise(-2)
    with one_line_error(r"blur sigma must be > 0 \(pixels\), got 0"):
        PixelBlur(0)
    with one_line_error(r"got 101"):
        JpegCompression(101)
    with one_line_error(
        r"JpegCompression takes uint8 RGB images \[\*, H, W, 3\], got torch\.uint8"
    ):
        JpegCompression(20)._apply_transform(torch.zeros(1, 8, 8, 4, dtype=torch.uint8))
    with one_line_error(r"blur sigma 5\.0 needs images larger than 15 pixels, got 8 x 8"):
        PixelBlur(5.0)._apply_transform(torch.zeros(1, 8, 8, 3, dtype=torch.uint8))


@pytest.mark.parametrize(
    ("task_kwargs", "match"),
    [
        ({"robot_init_noise": -0.1}, r"robot_init_noise must be >= 0 \(radians\), got -0\.1"),
        ({"light_color": (1.0, 0.5)}, r"light_color must be RGB \(3 values\), got \(1\.0, 0\.5\)"),
        ({"light_color": (1.0, -0.5, 0.2)}, r"factors must be >= 0, got \(1\.0, -0\.5, 0\.2\)"),
        ({"light_direction": (0, 1)}, r"light_direction must be \(x, y, z\) \(3 values\)"),
        ({"light_direction": (0, 0, 0)}, r"must be a non-zero vector, got \(0, 0, 0\)"),
    ],
)
def test_task_options_refuse_bad_values(task_kwargs, match):
    with one_line_error(match):
        ManiSkillEnv("PickCube", task_kwargs=task_kwargs)


# --------------------------------------------------------------------------- robot state
def initial_states(suite: str) -> dict[str, torch.Tensor]:
    """Per seeded reset of PickCube (base seed 0): the robot's qpos, the state observation,
    ee_pos and the cube's pose."""
    env = ManiSkillEnv("PickCube", suite, seed=0)
    out: dict[str, list] = {"qpos": [], "observation": [], "ee_pos": [], "cube": [], "limits": []}
    for _ in range(RESETS):
        td = env.reset()
        out["qpos"].append(env._env.agent.robot.get_qpos()[0].clone())
        out["observation"].append(td["observation"])
        out["ee_pos"].append(td["ee_pos"])
        out["cube"].append(env._env.cube.pose.raw_pose[0].clone())
        out["limits"].append(env._env.agent.robot.get_qlimits()[0, :7].clone())
    env.close()
    return {k: torch.stack(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def robot_states() -> dict[str, dict[str, torch.Tensor]]:
    return {s: initial_states(s) for s in ("id", *ROBOT_SUITES)}


@pytest.mark.slow
def test_robot_init_is_seeded_bit_for_bit(robot_states):
    again = initial_states("robot-init")
    for key, value in robot_states["robot-init"].items():
        assert torch.equal(value, again[key]), key
    qpos = robot_states["robot-init"]["qpos"]
    assert not torch.equal(qpos[0], qpos[1])  # the next episode seed draws other noise


@pytest.mark.slow
def test_robot_init_moves_the_arm_beyond_the_training_randomisation(robot_states):
    base = robot_states["id"]
    spread = {s: (robot_states[s]["qpos"][:, :7] - PANDA_REST).abs().mean() for s in robot_states}
    # N(0, s) has mean |x| = 0.8 s: id about 0.016, mild about 0.08, robot-init about 0.16
    assert float(spread["id"]) < 0.03
    assert float(spread["robot-init-mild"]) > 2.5 * float(spread["id"])
    assert float(spread["robot-init"]) > 5 * float(spread["id"])
    assert float(spread["robot-init"]) > 1.4 * float(spread["robot-init-mild"])
    for suite in ROBOT_SUITES:
        state = robot_states[suite]
        assert (state["qpos"][:, :7] != base["qpos"][:, :7]).all()
        assert torch.equal(state["qpos"][:, 7:], base["qpos"][:, 7:])  # the gripper stays open
        # the state observation sees it (PickCube's starts with qpos), and so does the TCP
        torch.testing.assert_close(state["observation"][:, :9], state["qpos"], rtol=0, atol=1e-6)
        assert (state["ee_pos"] - base["ee_pos"]).norm(dim=-1).min() > 0.005
        # drawn after the task's own randomisation: the same cube poses as id
        assert torch.equal(state["cube"], base["cube"])
        limits = state["limits"]  # [resets, 7, 2]
        assert (state["qpos"][:, :7] >= limits[..., 0]).all()
        assert (state["qpos"][:, :7] <= limits[..., 1]).all()


# ------------------------------------------------------------------------ image suites
def first_frames(env) -> dict[str, torch.Tensor]:
    """``pixels``, ``observation`` and ``ee_pos`` after two seeded resets, then after one
    zero-action step of the second episode."""
    frames = [env.reset() for _ in range(2)]
    td = frames[-1].clone()
    td["action"] = torch.zeros(env.action_spec.shape)
    frames.append(env.step(td)["next"])
    return {k: torch.stack([f[k] for f in frames]) for k in ("pixels", "observation", "ee_pos")}


@pytest.fixture(scope="module")
def frames() -> dict[str, dict[str, torch.Tensor]]:
    """PickCube (base seed 0, RGB) per suite, plus ``pixel-noise-again`` (a second env of the
    same seed) and ``pixel-noise-replay`` (the first env's first episode reset again)."""
    envs, out = [], {}
    for suite in ("id", "robot-init", *IMAGE_SUITES, "pixel-noise"):
        envs.append(
            make_env(
                "PickCube", suite, obs_mode="rgb", render_backend="cpu", seed=0, episode_length=4
            )
        )
        key = suite if suite not in out else "pixel-noise-again"
        out[key] = first_frames(envs[-1])
        if key == "pixel-noise":
            env = envs[-1]
            env.seed_next_reset(int(env.base_env._last_seed[0]))  # the second episode again
            out["pixel-noise-replay"] = {"pixels": env.reset()["pixels"]}
            check_env_specs(env, seed=0)
    for env in envs:  # closed together: the envs share SAPIEN's renderer while one lives
        env.close()
    return out


def assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    torch.testing.assert_close(a["observation"], b["observation"], rtol=0, atol=0)
    torch.testing.assert_close(a["ee_pos"], b["ee_pos"], rtol=0, atol=0)


def mean_abs_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.float() - b.float()).abs().mean())


@pytest.mark.slow
def test_robot_init_is_seen_by_image_observations(frames):
    assert mean_abs_diff(frames["id"]["pixels"][:2], frames["robot-init"]["pixels"][:2]) > 0.5
    assert not torch.equal(frames["id"]["observation"], frames["robot-init"]["observation"])


@pytest.mark.slow
@pytest.mark.parametrize("suite", IMAGE_SUITES)
def test_image_suites_change_the_pixels_not_the_state(frames, suite):
    base, other = frames["id"], frames[suite]
    assert_same_state(base, other)  # at both resets and after the step
    assert other["pixels"].dtype == torch.uint8 and other["pixels"].shape == base["pixels"].shape
    for i in range(3):  # each reset and the step (seen: 7 to 18)
        assert mean_abs_diff(base["pixels"][i], other["pixels"][i]) > 3, (suite, i)


@pytest.mark.slow
def test_light_warm_tints_and_light_side_relights_the_scene(frames):
    def channels(suite):
        return frames[suite]["pixels"].float().mean((0, 1, 2))

    base, warm, side = channels("id"), channels("light-warm"), channels("light-side")
    assert float(warm[2]) < 0.75 * float(base[2]) and float(warm[1]) < 0.9 * float(base[1])
    assert float(warm[0]) > 0.95 * float(base[0])  # red light at full strength
    assert float(side.mean()) < float(base.mean())  # the key light grazes the table


@pytest.mark.slow
def test_pixel_noise_is_seeded_by_the_episode(frames):
    noisy, base = frames["pixel-noise"], frames["id"]
    assert torch.equal(noisy["pixels"], frames["pixel-noise-again"]["pixels"])
    assert torch.equal(noisy["pixels"][1], frames["pixel-noise-replay"]["pixels"])
    diff = noisy["pixels"].float() - base["pixels"].float()
    unclipped = (base["pixels"] > 40) & (base["pixels"] < 215)
    assert 10 < float(diff[unclipped].std()) < 13  # std 12, rounded
    assert abs(float(diff[unclipped].mean())) < 0.5
    # the episodes' noise differs (the residuals of reset 0 and the step are not the same)
    assert not torch.equal(diff[0], diff[2])


@pytest.mark.slow
def test_blur_and_jpeg_are_deterministic_functions_of_the_image(frames):
    base = frames["id"]["pixels"]
    assert torch.equal(PixelBlur(2.0)._apply_transform(base), frames["blur"]["pixels"])
    assert torch.equal(JpegCompression(15)._apply_transform(base), frames["jpeg"]["pixels"])

    # blurring smooths: neighbouring pixels get closer
    def roughness(img):
        return float((img[..., 1:, :, :].float() - img[..., :-1, :, :].float()).abs().mean())

    assert roughness(frames["blur"]["pixels"]) < 0.6 * roughness(base)


def test_blur_keeps_a_flat_image_and_spreads_a_point():
    flat = torch.full((2, 16, 16, 3), 77, dtype=torch.uint8)
    assert torch.equal(PixelBlur(1.5)._apply_transform(flat), flat)
    k = gaussian_kernel(2.0)
    assert len(k) == 13 and float(k.sum()) == pytest.approx(1.0)
    point = torch.zeros(1, 32, 32, 3, dtype=torch.uint8)
    point[0, 16, 16] = 255
    out = PixelBlur(2.0)._apply_transform(point)
    assert int(out[0, 16, 16, 0]) == round(255 * float(k[6]) ** 2)  # the kernel's centre
    assert torch.equal(out[..., 0], out[..., 1])  # channels blurred alike


def test_jpeg_error_grows_as_quality_drops():
    gen = torch.Generator().manual_seed(0)
    # a smooth image with some texture: what a camera sees
    x = torch.linspace(0, 1, 64)
    img = (200 * x[None, :, None] * x[:, None, None]).expand(64, 64, 3).clone()
    img += 20 * torch.rand(64, 64, 3, generator=gen)
    img = img.round().to(torch.uint8).unsqueeze(0)
    errors = [mean_abs_diff(JpegCompression(q)._apply_transform(img), img) for q in (95, 50, 10)]
    assert errors[0] < errors[1] < errors[2]


def test_vlafail_suites_lists_the_new_suites_with_their_families():
    from vlafail_rl.cli.suites import Suites

    lines = Suites(task="PushCube").run().splitlines()
    rows = {line.split()[0]: line.split()[1] for line in lines[1:]}
    for suite in (*ROBOT_SUITES, *IMAGE_SUITES):
        assert rows[suite] == SUITES[suite].family
    # one column layout for every row, the longest name included
    starts = {
        line.index(SUITES[name].description) for name, line in zip(rows, lines[1:], strict=True)
    }
    assert len(starts) == 1


@pytest.mark.slow
def test_robot_init_remains_solvable():
    from vlafail_rl.data.demos import make_demo

    # "Not moving is never a valid action": the planner still solves the moved start (seen:
    # seeds 0-2 of 0-3)
    assert any(make_demo("PickCube", seed, suite="robot-init")["ok"] for seed in range(4))
