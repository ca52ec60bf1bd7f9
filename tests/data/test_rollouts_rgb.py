"""Scored collection with an image policy: real RGB rendering (SAPIEN's CPU renderer), real
TorchRL collectors and files; the online LLMD, ACC and FAIL equal offline replay scoring of the
stored episodes, and observation-mode and image-size mismatches fail at once naming both."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from tensordict import TensorDict

from vlafail_rl.calibration import calibrate
from vlafail_rl.data.replay import episode_batch, score_rollouts
from vlafail_rl.data.rollouts import (
    CollectConfig,
    collect_rollouts,
    load_rollouts,
    threshold_binding,
)
from vlafail_rl.detectors import LLMDStatistics, acc_scores
from vlafail_rl.envs import ManiSkillEnv
from vlafail_rl.policies import (
    FlowPolicy,
    FlowPolicyAdapter,
    FlowPolicyConfig,
    Normalizer,
    load_chunked_policy,
    save_policy,
)

pytestmark = pytest.mark.slow

SIZE = 32  # the policy's image side (the camera renders 128 x 128)


@pytest.fixture(scope="module")
def rgb_ckpt(tmp_path_factory):
    """A tiny untrained PickCube image policy and LLMD statistics bound to it."""
    root = tmp_path_factory.mktemp("rgb")
    env = ManiSkillEnv("PickCube", obs_mode="rgb", render_backend="cpu", seed=0)
    obs_dim = env.observation_spec["observation"].shape[-1]
    env.close()
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(
        obs_dim=obs_dim, action_dim=4, width=32, depth=1, heads=2, image_size=SIZE
    )
    norm = Normalizer.fit(torch.randn(64, obs_dim), torch.randn(64, 4) * 0.3)
    policy = FlowPolicy(cfg, norm).eval()
    fp = save_policy(policy, root / "ckpt")
    batch = TensorDict(
        {
            "observation": torch.randn(256, obs_dim),
            "pixels": torch.randint(0, 256, (256, SIZE, SIZE, 3), dtype=torch.uint8),
        },
        [256],
    )
    with torch.no_grad():
        feats = FlowPolicyAdapter(policy).llmd_features(batch)
    stats = LLMDStatistics.fit([feats], checkpoint_fingerprint=fp, noise_seed=cfg.noise_seed)
    stats.save(root / "stats.safetensors")
    return root / "ckpt", root / "stats.safetensors"


def test_rgb_collection_scores_online_what_offline_replay_gives(rgb_ckpt, tmp_path):
    path, stats_path = rgb_ckpt
    base = CollectConfig(ckpt=path, stats=stats_path, episodes=1, out=tmp_path / "calib")
    collect_rollouts(base, progress=False)
    first = load_rollouts(tmp_path / "calib")
    # an image-only suite collects too: the same scene (same seed and state) under 35% light
    collect_rollouts(replace(base, suite="dim", out=tmp_path / "dim"), progress=False)
    (dim,) = load_rollouts(tmp_path / "dim")
    assert dim.meta["suite"] == "dim" and dim.meta["seed"] == first[0].meta["seed"]
    torch.testing.assert_close(dim.steps["observation"][0], first[0].steps["observation"][0])
    dark, lit = (e.steps["pixels"][0].float().mean() for e in (dim, first[0]))
    assert dark < 0.8 * lit, (dark, lit)
    # Thresholds from these episodes' scores (the untrained policy never succeeds, so the
    # success filter of calibrate_rollouts is skipped here: the alarm rule is what is tested)
    ts = calibrate(
        {d: [e.steps[d].reshape(-1) for e in first] for d in ("llmd", "acc")},
        alpha=0.5,
        fail_members=("acc", "llmd"),
    )
    ts = replace(ts, bound_to=threshold_binding(first[0].meta))
    ts.save(tmp_path / "thresholds.json")
    cfg = replace(
        base, episodes=2, out=tmp_path / "r", thresholds=tmp_path / "thresholds.json", seed=5
    )
    collect_rollouts(cfg, progress=False)
    episodes = load_rollouts(tmp_path / "r")
    policy, _ = load_chunked_policy(path)
    stats = LLMDStatistics.load(stats_path)
    for e in episodes:
        assert e.meta["obs_mode"] == "rgb" and e.meta["image_size"] == str(SIZE)
        pix = e.steps["pixels"]
        assert pix.dtype == torch.uint8 and pix.shape == (12, SIZE, SIZE, 3)
        assert int(pix.max()) > int(pix.min())  # a rendered scene, not a blank image
        with torch.no_grad():
            offline = stats.score(policy.llmd_features(episode_batch(policy, e)))
        # batched replay vs one query at a time: float32 rounding only
        torch.testing.assert_close(e.steps["llmd"].reshape(-1), offline.float(), rtol=1e-4, atol=0)
        acc = acc_scores(e.steps["chunk_ee_pos"].double(), executed=8).float()
        torch.testing.assert_close(e.steps["acc"].reshape(-1), acc, rtol=1e-4, atol=1e-6)
        alarm = (e.steps["llmd"].reshape(-1) > ts["llmd"]) | (
            e.steps["acc"].reshape(-1) > ts["acc"]
        )
        assert torch.equal(e.steps["fail_alarm"].reshape(-1).bool(), alarm)
    # the replayed baselines read the stored images
    n = score_rollouts(tmp_path / "r", path, ("stac",), samples=4)
    assert n == 2 and load_rollouts(tmp_path / "r")[0].steps["stac"].shape[0] == 12


def test_mode_and_image_size_mismatches_fail_naming_both(rgb_ckpt, ckpt, tmp_path):
    rgb, stats = rgb_ckpt
    out = tmp_path / "r"
    with pytest.raises(ValueError, match=r"is a 'rgb' policy .* obs_mode='state'"):
        collect_rollouts(CollectConfig(ckpt=rgb, stats=stats, out=out, obs_mode="state"))
    with pytest.raises(ValueError, match=f"trained on {SIZE}x{SIZE} images, not 64x64"):
        collect_rollouts(CollectConfig(ckpt=rgb, stats=stats, out=out, image_size=64))
    state, state_stats = ckpt
    with pytest.raises(ValueError, match=r"is a 'state' policy .* obs_mode='rgb'"):
        collect_rollouts(CollectConfig(ckpt=state, stats=state_stats, out=out, obs_mode="rgb"))
    with pytest.raises(ValueError, match=r"'recolor' .*need obs_mode='rgb'"):
        collect_rollouts(CollectConfig(ckpt=state, stats=state_stats, out=out, suite="recolor"))
    assert not out.exists()  # nothing written before the errors
