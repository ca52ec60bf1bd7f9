"""The pipeline with image observations on a tiny real setting: RGB demos, an image policy,
LLMD fitted on the demos' images, scored RGB calibration rollouts. The policy is trained for
a few steps only, so it never succeeds, and the run stops at the thresholds stage with its
clear error; the stages after it are the state pipeline's (tests/pipeline/test_pipeline_e2e.py)
on episodes whose images replay as tests/data/test_rollouts_rgb.py checks."""

from __future__ import annotations

import json

import pytest
import torch

from vlafail_rl.data.rollouts import load_rollouts
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.envs.registry import image_camera
from vlafail_rl.pipeline import PipelineConfig, run_pipeline
from vlafail_rl.pipeline.config import (
    BaselineSettings,
    CalibrationSettings,
    CollectSettings,
    DemoSettings,
    TrainSettings,
)
from vlafail_rl.training import PolicyArch

pytestmark = pytest.mark.slow


def test_rgb_pipeline_runs_on_images_up_to_calibration(tmp_path):
    cfg = PipelineConfig(
        tasks=("PickCube",),
        run_dir=tmp_path / "run",
        obs_mode="rgb",
        image_size=32,
        demos=DemoSettings(num=2),
        train=TrainSettings(
            steps=20,
            batch_size=16,
            eval_episodes=1,
            arch=PolicyArch(width=32, depth=1),
            encoder_steps=10,
        ),
        collect=CollectSettings(calibration_rollouts=2, test_episodes=1, suites=("id", "dim")),
        calibration=CalibrationSettings(cp_alpha=0.5, sizes=(2,)),
        baselines=BaselineSettings(samples=2),
        ablations=False,
        wandb_mode="disabled",
        figures=False,
    )
    with pytest.raises(RuntimeError, match="0 successful calibration rollouts"):
        run_pipeline(cfg)
    task = cfg.run_dir / "PickCube"
    # the image settings are in the keys: the encoder stage's steps and the task's camera
    train = json.loads((task / "train" / "stage.json").read_text())
    assert train["inputs"]["encoder_steps"] == 10
    summary = json.loads((task / "train" / "summary.json").read_text())
    assert summary["encoder_steps"] == 10 and summary["encoder_first_frame_error_cm"] > 0
    demos = json.loads((task / "demos" / "stage.json").read_text())
    assert demos["inputs"]["camera"] == image_camera("PickCube") is not None
    stats = LLMDStatistics.load(task / "llmd-seed0" / "llmd_stats.safetensors")
    assert stats.num_samples == 2 * 96  # every step of both demos, images included
    episodes = load_rollouts(task / "rollouts-calibration")
    assert len(episodes) == 2
    for e in episodes:
        assert e.meta["obs_mode"] == "rgb" and e.meta["image_size"] == "32"
        assert e.steps["pixels"].dtype == torch.uint8
        assert e.steps["pixels"].shape == (12, 32, 32, 3)


def test_rgb_settings_are_checked_at_the_boundary(tmp_path):
    modes = r"state, rgb, rgb\+state"
    with pytest.raises(ValueError, match=f"obs_mode must be one of {modes}; got 'depth'"):
        PipelineConfig(obs_mode="depth")
    with pytest.raises(ValueError, match=r"image_size must be 0 .* got 30"):
        PipelineConfig(obs_mode="rgb", image_size=30)
    with pytest.raises(ValueError, match="need obs_mode='rgb'"):
        PipelineConfig(collect=CollectSettings(suites=("id", "recolor")))
    PipelineConfig(obs_mode="rgb", collect=CollectSettings(suites=("id", "recolor")))
