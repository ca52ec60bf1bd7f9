"""What observations a policy needs (``obs_mode_of`` / ``check_env_inputs``): from its
``in_keys``, or from the ``obs_mode`` it declares (a policy trained on rgb+state demos)."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from vlafail_rl.pipeline import PipelineConfig
from vlafail_rl.policies import check_env_inputs, obs_mode_of


@dataclass
class _Policy:
    in_keys: tuple[str, ...]
    obs_mode: str | None = None
    image_size: int = 64


def test_the_mode_comes_from_the_keys_unless_the_policy_declares_it():
    assert obs_mode_of(_Policy(("observation",))) == "state"
    assert obs_mode_of(_Policy(("observation", "pixels"))) == "rgb"
    assert obs_mode_of(_Policy(("observation", "pixels"), "rgb+state")) == "rgb+state"
    with pytest.raises(ValueError, match=r"declares obs_mode='rgb\+state' but reads"):
        obs_mode_of(_Policy(("observation",), "rgb+state"))
    with pytest.raises(ValueError, match=r"_Policy.obs_mode must be one of .* got 'depth'"):
        obs_mode_of(_Policy(("observation", "pixels"), "depth"))


def test_an_env_of_another_mode_is_refused_naming_both():
    privileged = _Policy(("observation", "pixels"), "rgb+state")
    assert check_env_inputs(privileged, "rgb+state", 64) == ("rgb+state", 64)
    with pytest.raises(ValueError, match=r"is a 'rgb\+state' policy .* obs_mode='rgb'"):
        check_env_inputs(privileged, "rgb", None, "ckpt")
    with pytest.raises(ValueError, match=r"is a 'rgb' policy .* obs_mode='rgb\+state'"):
        check_env_inputs(_Policy(("observation", "pixels")), "rgb+state", None, "ckpt")
    with pytest.raises(ValueError, match="trained on 64x64 images, not 32x32"):
        check_env_inputs(privileged, "rgb+state", 32)


def test_a_pipeline_of_rgb_plus_state_needs_its_checkpoints(tmp_path):
    with pytest.raises(ValueError, match=r"obs_mode='rgb\+state' needs ckpt_root"):
        PipelineConfig(obs_mode="rgb+state", run_dir=tmp_path)
    cfg = PipelineConfig(obs_mode="rgb+state", run_dir=tmp_path, ckpt_root=tmp_path / "c")
    assert cfg.obs_mode == "rgb+state"
