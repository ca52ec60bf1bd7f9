"""The observation modes: ``rgb+state`` observes the full state vector of ``state`` bit for bit
and the camera image of ``rgb`` bit for bit; image-only suites are offered to both image
modes; bad modes are refused by name."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from vlafail_rl.envs import ChunkConfig, ManiSkillEnv, get_suite, list_suites
from vlafail_rl.envs.obs_modes import OBS_MODES, has_images, maniskill_obs_mode


def test_the_modes_and_what_maniskill_is_asked_for():
    assert OBS_MODES == ("state", "rgb", "rgb+state")
    assert [has_images(m) for m in OBS_MODES] == [False, True, True]
    assert [maniskill_obs_mode(m) for m in OBS_MODES] == ["state", "rgb", "rgb+state_dict"]
    with pytest.raises(ValueError, match=r"obs_mode must be one of .* got 'depth'"):
        has_images("depth")
    with pytest.raises(ValueError, match="got 'rgbd'"):
        ManiSkillEnv("PushCube", obs_mode="rgbd")


def _rollout(mode: str, chunks: torch.Tensor):
    backend = "none" if mode == "state" else "cpu"
    env = ManiSkillEnv(
        "PushCube", obs_mode=mode, render_backend=backend, chunk=ChunkConfig(16, 8), seed=5
    )
    if mode == "rgb+state":
        check_env_specs(env, seed=0)
    td = env.reset_with_seed(11)
    out = [td.clone()]
    for chunk in chunks:
        td = env.step(td.set("action", chunk))["next"]
        out.append(td.clone())
    env.close()
    return out


def test_rgb_plus_state_is_the_state_vector_and_the_rgb_image_bit_for_bit():
    g = torch.Generator().manual_seed(0)
    chunks = torch.rand(3, 16, 4, generator=g) * 2 - 1
    state, rgb, both = (_rollout(m, chunks) for m in ("state", "rgb", "rgb+state"))
    for s, r, b in zip(state, rgb, both, strict=True):
        assert torch.equal(b["observation"], s["observation"])
        assert torch.equal(b["pixels"], r["pixels"])
        assert torch.equal(b["ee_pos"], s["ee_pos"])
    # PushCube's rgb state has neither the cube's pose nor the goal: 25 of the 35 entries
    assert rgb[0]["observation"].shape == (25,) and both[0]["observation"].shape == (35,)
    assert not torch.equal(both[0]["observation"], both[-1]["observation"])  # it moved


def test_image_only_suites_are_offered_to_both_image_modes():
    assert list_suites("PickCube", "rgb+state") == list_suites("PickCube", "rgb")
    assert "blur" in list_suites("PickCube", "rgb+state")
    assert "blur" not in list_suites("PickCube", "state")
    assert get_suite("PickCube", "blur", "rgb+state").family == "photometric"
    with pytest.raises(ValueError, match=r"need obs_mode='rgb', not 'state' \(or 'rgb\+state'"):
        get_suite("PickCube", "blur", "state")
