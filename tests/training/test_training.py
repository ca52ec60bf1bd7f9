"""Trainer, chunk windows and the LLMD fitting pass, on real motion-planned demos."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from vlafail_rl.data.demos import DemoConfig, generate_demos, load_dataset
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.policies import load_policy
from vlafail_rl.training import ChunkWindows, PolicyArch, TrainConfig, fit_llmd_from_files, train

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "PickCube"
    return generate_demos(DemoConfig(task="PickCube", num=3, out_dir=out), progress=False)


@pytest.fixture(scope="module")
def trained(demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(
        task="PickCube",
        data=demos,
        out=out,
        steps=400,
        batch_size=64,
        lr=1e-3,
        warmup=20,
        weight_ema=0.0,
        eval_episodes=1,
        wandb_mode="offline",
        arch=PolicyArch(width=64, depth=2, heads=2, flow_steps=8),
    )
    return train(cfg, progress=False), cfg


def test_chunk_windows_match_a_direct_slice():
    act = torch.arange(2 * 5 * 1, dtype=torch.float32).reshape(2, 5, 1)
    data = TensorDict({"obs": torch.zeros(2, 5, 3), "action": act}, [2])
    w = ChunkWindows(data, 3)
    assert w.chunks[0].flatten().tolist() == [0, 1, 2]
    assert w.chunks[4].flatten().tolist() == [4, 4, 4]  # past the horizon: the last action held
    assert w.chunks[5].flatten().tolist() == [5, 6, 7]


def test_tiny_policy_overfits_a_handful_of_demos(trained, demos):
    summary, cfg = trained
    assert summary["last_loss"] < summary["first_loss"] / 5
    policy, meta = load_policy(summary["checkpoint"])
    assert meta["fingerprint"] == summary["fingerprint"]
    data, _ = load_dataset(demos)
    windows = ChunkWindows(data, policy.config.chunk_length)
    idx = torch.arange(0, len(windows), 7)
    batch = windows.batch(idx)
    pred = policy.predict_action_chunk(batch["obs"], noise="fixed")
    err = (pred - batch["action"]).square().mean()
    assert err < 0.1 * batch["action"].var()  # reproduces the demonstrated chunks
    # the run wrote its logs: CSV through TorchRL's logger, and an offline W&B run
    assert list((cfg.out / "logs").rglob("*.csv"))
    assert list(cfg.out.rglob("offline-run-*"))
    assert json.loads((cfg.out / "summary.json").read_text())["train_steps"] == 400


def test_fit_llmd_matches_a_direct_computation(trained, demos, tmp_path):
    summary, _ = trained
    path = fit_llmd_from_files(
        summary["checkpoint"], demos, tmp_path / "s.safetensors", batch_size=37, progress=False
    )
    policy, meta = load_policy(summary["checkpoint"])
    stats = LLMDStatistics.load(
        path, expected_fingerprint=meta["fingerprint"], expected_noise_seed=policy.config.noise_seed
    )
    data, _ = load_dataset(demos)
    obs = data["obs"].reshape(-1, data["obs"].shape[-1])
    feats = policy.last_layer_features(obs).double()  # all at once, no streaming
    assert stats.num_samples == obs.shape[0]
    torch.testing.assert_close(stats.mean, feats.mean(0), rtol=1e-6, atol=1e-6)
    centred = feats - feats.mean(0)
    cov = torch.einsum("nhi,nhj->hij", centred, centred) / feats.shape[0]
    torch.testing.assert_close(stats.covariance, cov, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="fitted for checkpoint"):
        LLMDStatistics.load(path, expected_fingerprint="0" * 16)


def test_train_config_validation(demos, tmp_path):
    with pytest.raises(ValueError, match="steps"):
        TrainConfig(steps=0)
    with pytest.raises(ValueError, match="wandb_mode"):
        TrainConfig(wandb_mode="sometimes")
    with pytest.raises(ValueError, match="holds PickCube demos, not PushCube"):
        train(
            TrainConfig(task="PushCube", data=demos, out=tmp_path, steps=1, wandb=False),
            progress=False,
        )


def test_a_policy_trained_in_another_control_mode_is_evaluated_and_collected_in_it(tmp_path):
    """Demos made with --control-mode pd_ee_delta_pose (7 action dimensions, PickCube's
    default is pd_ee_delta_pos with 4): the trainer's evaluation and a scored collection run
    the env in the demos' mode (before, both ran the task's default and refused the chunk)."""
    from vlafail_rl.data.config import CollectConfig
    from vlafail_rl.data.rollouts import collect_rollouts, load_rollouts
    from vlafail_rl.policies.checkpoint import trained_control_mode

    data = generate_demos(
        DemoConfig(
            task="PickCube", num=1, out_dir=tmp_path / "demos", control_mode="pd_ee_delta_pose"
        ),
        progress=False,
    )
    cfg = TrainConfig(
        task="PickCube",
        data=data,
        out=tmp_path / "run",
        steps=5,
        batch_size=8,
        eval_episodes=1,
        wandb=False,
        arch=PolicyArch(width=32, depth=1, heads=2),
    )
    summary = train(cfg, progress=False)
    assert summary["control_mode"] == "pd_ee_delta_pose" and summary["eval_episodes"] == 1
    ckpt = tmp_path / "run" / "checkpoint"
    policy, meta = load_policy(ckpt)
    assert policy.config.action_dim == 7
    assert trained_control_mode(meta, "PickCube") == "pd_ee_delta_pose"
    stats = fit_llmd_from_files(ckpt, data, out=tmp_path / "stats.safetensors", progress=False)
    out = collect_rollouts(
        CollectConfig(ckpt=ckpt, stats=stats, episodes=1, out=tmp_path / "r"), progress=False
    )
    (episode,) = load_rollouts(out)
    assert episode.steps["chunk"].shape[-1] == 7
    assert bool(torch.isfinite(episode.steps["acc"]).all())


def test_trained_control_mode_reads_one_mode_or_one_per_task():
    from vlafail_rl.policies.checkpoint import trained_control_mode

    assert trained_control_mode({"control_mode": "pd_ee_delta_pose"}, "PickCube") == (
        "pd_ee_delta_pose"
    )
    both = {"control_mode": {"PickCube": "pd_ee_delta_pos", "PushCube": "pd_ee_delta_pos"}}
    assert trained_control_mode(both, "PushCube") == "pd_ee_delta_pos"
    assert trained_control_mode({}, "PickCube") is None  # a foreign checkpoint: the default
    with pytest.raises(ValueError, match=r"acts on \['PickCube', 'PushCube'\], not 'StackCube'"):
        trained_control_mode(both, "StackCube")
    with pytest.raises(ValueError, match="must be a str or a dict, got 7"):
        trained_control_mode({"control_mode": 7}, "PickCube")
