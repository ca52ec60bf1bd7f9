"""The RGB observation path end to end: demos with pixels, training, evaluation, LLMD, actor.

Real simulator, tiny sizes: one motion-planned PickCube demo stored at 64 x 64, a width-32
policy trained for a few dozen steps, one evaluation rollout in ``obs_mode="rgb"``.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from vlafail_rl.data.demos import DemoConfig, generate_demos, load_dataset
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.envs import ChunkConfig, ManiSkillEnv
from vlafail_rl.policies import FlowPolicyActor, load_policy
from vlafail_rl.policies.module import resize_pixels
from vlafail_rl.training import ChunkWindows, PolicyArch, TrainConfig, fit_llmd_from_files, train

IMAGE = 64


# ---------------------------------------------------------------------- no simulator
def test_resize_pixels_is_block_mean_and_identity_at_size():
    img = torch.randint(0, 256, (2, 8, 8, 3), dtype=torch.uint8)
    small = resize_pixels(img, 4)
    assert small.shape == (2, 4, 4, 3) and small.dtype == torch.uint8
    block = img[0, :2, :2].float().mean((0, 1)).round().to(torch.uint8)
    assert torch.equal(small[0, 0, 0], block)
    assert resize_pixels(img, 8) is img
    with pytest.raises(ValueError, match="uint8"):
        resize_pixels(img.float(), 4)
    with pytest.raises(ValueError, match=r"\[\.\.\., S, S, 3\]"):
        resize_pixels(img.permute(0, 3, 1, 2), 4)
    with pytest.raises(ValueError, match="size must be a positive int, got 0"):
        resize_pixels(img, 0)


def test_chunk_windows_carry_pixels():
    pix = torch.arange(2 * 5, dtype=torch.uint8).reshape(2, 5, 1, 1, 1).expand(2, 5, 8, 8, 3)
    data = TensorDict(
        {"obs": torch.zeros(2, 5, 3), "action": torch.zeros(2, 5, 1), "pixels": pix}, [2]
    )
    w = ChunkWindows(data, 3)
    assert w.image_size == 8
    batch = w.batch(torch.tensor([0, 6]))
    assert batch["pixels"].shape == (2, 8, 8, 3) and batch["pixels"].dtype == torch.uint8
    assert batch["pixels"][:, 0, 0, 0].tolist() == [0, 6]  # sample i is step i's image
    data["pixels"] = pix.float()
    with pytest.raises(ValueError, match="uint8"):
        ChunkWindows(data, 3)


def test_cached_image_tokens_are_the_encoders_and_give_the_same_loss():
    from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer

    torch.manual_seed(0)
    n, t = 2, 6
    data = TensorDict(
        {
            "obs": torch.randn(n, t, 4),
            "action": torch.randn(n, t, 2),
            "pixels": torch.randint(0, 256, (n, t, 16, 16, 3), dtype=torch.uint8),
            "object_pos": torch.randn(n, t, 3) * 0.1,
        },
        [n],
    )
    config = FlowPolicyConfig(
        obs_dim=4, action_dim=2, chunk_length=3, executed=2, width=16, depth=1, heads=2,
        image_size=16, object_head=True,
    )  # fmt: skip
    norm = Normalizer.fit(data["obs"].reshape(-1, 4), data["action"].reshape(-1, 2))
    policy = FlowPolicy(config, norm)
    w = ChunkWindows(data, 3)
    assert w.frames_per_demo == t
    idx = torch.tensor([0, 5, 7, 11])
    plain = w.batch(idx)
    w.cache_image_tokens(policy.image_encoder, block=5)  # blocks that do not divide 12
    cached = w.batch(idx)
    assert "pixels" not in cached and cached["image_tokens"].shape == (4, 1, 16)
    for i, j in enumerate(idx.tolist()):  # sample j's token is the encoder's of image j
        want = policy.image_encoder(w.pixels[j : j + 1])[0]
        torch.testing.assert_close(cached["image_tokens"][i], want)
    assert not cached["image_tokens"].requires_grad
    torch.manual_seed(1)
    loss_plain, logs_plain = policy(plain)
    torch.manual_seed(1)
    loss_cached, logs_cached = policy(cached)
    torch.testing.assert_close(loss_cached, loss_plain)
    assert logs_cached["object_loss"] == pytest.approx(logs_plain["object_loss"], rel=1e-5)
    # object_loss from the definition: squared error in decimetres
    tokens = policy.image_encoder(plain["pixels"])[:, 0]
    brute = ((policy.object_head(tokens) - 10 * plain["object_pos"]) ** 2).mean()
    torch.testing.assert_close(policy.object_loss(tokens, plain["object_pos"]), brute)
    with pytest.raises(ValueError, match="block must be >= 1, got 0"):
        w.cache_image_tokens(policy.image_encoder, block=0)
    state = ChunkWindows(TensorDict({"obs": data["obs"], "action": data["action"]}, [n]), 3)
    with pytest.raises(ValueError, match="no images"):
        state.cache_image_tokens(policy.image_encoder)


def test_encoder_stage_config_is_validated(tmp_path):
    with pytest.raises(ValueError, match="encoder_steps must be >= 0, got -1"):
        TrainConfig(out=tmp_path / "a", encoder_steps=-1)
    with pytest.raises(ValueError, match=r"encoder_lr must be > 0, got 0\.0"):
        TrainConfig(out=tmp_path / "a", encoder_lr=0.0)


def test_demo_config_validation():
    with pytest.raises(ValueError, match=r"obs_mode must be one of .*'depth'"):
        DemoConfig(obs_mode="depth")
    with pytest.raises(ValueError, match=r"image_size .* got 60"):
        DemoConfig(obs_mode="rgb", image_size=60)
    assert DemoConfig(obs_mode="rgb", image_size=0).stored_image_size == 128
    assert DemoConfig(obs_mode="state").stored_image_size == 0


# ------------------------------------------------------------------- real simulator
@pytest.fixture(scope="module")
def rgb_demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("rgb") / "PickCube"
    cfg = DemoConfig(task="PickCube", num=1, out_dir=out, obs_mode="rgb", image_size=IMAGE)
    return generate_demos(cfg, progress=False)


@pytest.fixture(scope="module")
def rgb_env():
    """One RGB env for the module (each costs seconds to build): the camera at 128 x 128."""
    env = ManiSkillEnv(
        "PickCube", obs_mode="rgb", render_backend="cpu", chunk=ChunkConfig(16, 8), seed=3
    )
    yield env
    env.close()


def tiny_rgb_config(data, out, **overrides) -> TrainConfig:
    """A width-32 image policy trained for a few dozen steps, one evaluation rollout."""
    settings = dict(
        task="PickCube",
        data=data,
        out=out,
        steps=40,
        batch_size=32,
        lr=2e-3,
        warmup=5,
        weight_ema=0.0,
        log_every=1,
        eval_episodes=1,
        wandb=False,
        arch=PolicyArch(width=32, depth=1, heads=2, flow_steps=4),
    )
    return TrainConfig(**{**settings, **overrides})


@pytest.fixture(scope="module")
def rgb_trained(rgb_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("rgb_run")
    cfg = tiny_rgb_config(rgb_demos, out, encoder_steps=30, encoder_lr=3e-3)
    return train(cfg, progress=False), cfg


@pytest.mark.slow
def test_rgb_dataset_holds_the_envs_images(rgb_demos, rgb_env):
    data, doc = load_dataset(rgb_demos)
    assert doc["obs_mode"] == "rgb" and doc["image_size"] == IMAGE
    horizon = doc["horizon"]
    assert data["pixels"].shape == (1, horizon, IMAGE, IMAGE, 3)
    assert data["pixels"].dtype == torch.uint8
    assert data["obs"].shape == (1, horizon, doc["obs_dim"])
    assert int(data["pixels"][0].float().std()) > 0  # a real image, not a blank
    # the state vector and (resized) image are exactly what ManiSkillEnv(obs_mode="rgb") gives
    td = rgb_env.reset_with_seed(int(data["seed"][0]))
    torch.testing.assert_close(td["observation"], data["obs"][0, 0])
    assert torch.equal(resize_pixels(td["pixels"], IMAGE), data["pixels"][0, 0])
    # the cube's position at every step (the image encoder's training target): at reset it
    # is the env's cube; a motion-planned demo lifts the cube to the goal
    assert doc["object_pos"] is True and data["object_pos"].shape == (1, horizon, 3)
    torch.testing.assert_close(data["object_pos"][0, 0], rgb_env._env.cube.pose.p[0])
    goal = data["obs"][0, -1, -3:]  # PickCube's rgb state vector ends with the goal position
    assert float((data["object_pos"][0, -1] - goal).norm()) < 0.025  # the success radius
    # the same-config check covers the observation mode
    with pytest.raises(ValueError, match="obs_mode='rgb', not 'state'"):
        generate_demos(DemoConfig(task="PickCube", num=1, out_dir=rgb_demos), progress=False)


@pytest.mark.slow
def test_tiny_rgb_policy_trains_and_evaluates_in_rgb(rgb_trained):
    summary, cfg = rgb_trained
    policy, meta = load_policy(summary["checkpoint"])
    assert policy.config.image_size == IMAGE and policy.image_encoder is not None
    assert policy.config.image_pool == "spatial-softmax" and policy.object_head is not None
    assert meta["obs_mode"] == "rgb" and summary["eval_episodes"] == 1
    # the encoder stage: encoder and object head alone, fitted to the object positions
    encoder_losses = _logged_losses(cfg.out, "object_loss", stage="encoder")
    assert len(encoder_losses) == cfg.encoder_steps and summary["encoder_steps"] == 30
    assert sum(encoder_losses[-5:]) < 0.7 * sum(encoder_losses[:5]), encoder_losses
    # then frozen: the policy stage's object loss is that of the frozen head (it only varies
    # with the batch), and the saved encoder and head are the stage's, as the summary's
    # first-frame error recomputed from the checkpoint shows
    object_losses = torch.tensor(_logged_losses(cfg.out, "object_loss"))
    assert len(object_losses) == cfg.steps
    assert object_losses.max() < 1.5 * encoder_losses[-1]
    data, _ = load_dataset(cfg.data)
    with torch.no_grad():
        predicted = policy.object_head(policy.image_encoder(data["pixels"][:, 0])[:, 0]) / 10
    error = (predicted - data["object_pos"][:, 0])[:, :2].abs().mean() * 100
    assert float(error) == pytest.approx(summary["encoder_first_frame_error_cm"], rel=1e-4)
    assert meta["encoder_first_frame_error_cm"] == summary["encoder_first_frame_error_cm"]
    assert 0 < summary["encoder_seconds"] < summary["train_seconds"]
    losses = _logged_losses(cfg.out)
    assert len(losses) == cfg.steps and all(torch.isfinite(torch.tensor(losses)))
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.7 * first, (first, last)


def _logged_losses(out, name: str = "loss", stage: str = "train") -> list[float]:
    """The per-step losses TorchRL's CSV logger wrote (``scalars/<stage>/<name>.csv``)."""
    path = next(p for p in (out / "logs").rglob(f"{name}.csv") if p.parent.name == stage)
    return [float(line.split(",")[1]) for line in path.read_text().splitlines() if line]


@pytest.mark.slow
def test_without_the_encoder_stage_the_encoder_trains_with_the_policy(rgb_demos, tmp_path):
    cfg = tiny_rgb_config(rgb_demos, tmp_path / "joint", steps=30, encoder_steps=0)
    summary = train(cfg, progress=False)
    assert summary["encoder_steps"] == 0 and "encoder_seconds" not in summary
    assert not list((cfg.out / "logs").rglob("encoder"))
    object_losses = _logged_losses(cfg.out, "object_loss")
    assert sum(object_losses[-5:]) < 0.7 * sum(object_losses[:5]), object_losses


@pytest.mark.slow
def test_fit_llmd_on_rgb_data_depends_on_the_pixels(rgb_trained, rgb_demos, tmp_path):
    summary, _ = rgb_trained
    path = fit_llmd_from_files(
        summary["checkpoint"], rgb_demos, tmp_path / "s.safetensors", batch_size=40, progress=False
    )
    policy, meta = load_policy(summary["checkpoint"])
    stats = LLMDStatistics.load(path, expected_fingerprint=meta["fingerprint"])
    data, _ = load_dataset(rgb_demos)
    obs = data["obs"].reshape(-1, data["obs"].shape[-1])
    pixels = data["pixels"].reshape(-1, IMAGE, IMAGE, 3)
    feats = policy.last_layer_features(obs, pixels).double()
    assert stats.num_samples == obs.shape[0]
    torch.testing.assert_close(stats.mean, feats.mean(0), rtol=1e-6, atol=1e-6)
    # another image, same state: other features (and another LLMD score)
    changed = policy.last_layer_features(obs[:4], 255 - pixels[:4])
    assert (changed - feats[:4].float()).abs().max() > 1e-3
    assert not torch.allclose(stats.score(changed), stats.score(feats[:4].float()))
    # demos of another image mode hold another state vector: refused before any fit
    import json
    import shutil

    other = tmp_path / "other" / "PickCube"
    shutil.copytree(rgb_demos, other)
    doc = json.loads((other / "dataset.json").read_text())
    (other / "dataset.json").write_text(json.dumps({**doc, "obs_mode": "rgb+state"}))
    with pytest.raises(ValueError, match=r"is a 'rgb' policy but .* holds 'rgb\+state' demos"):
        fit_llmd_from_files(summary["checkpoint"], other, tmp_path / "t.safetensors")
    assert not (tmp_path / "t.safetensors").exists()


@pytest.mark.slow
def test_actor_on_an_rgb_env_writes_action_and_features(rgb_trained, rgb_env):
    summary, _ = rgb_trained
    policy, _ = load_policy(summary["checkpoint"])
    c = policy.config
    actor = FlowPolicyActor(policy, noise="fixed")
    assert actor.in_keys == ["observation", "pixels"]
    assert (c.chunk_length, c.executed) == (16, 8)  # the env's chunking
    td = rgb_env.reset()
    assert td["pixels"].shape[-3:] == (128, 128, 3)  # the camera; the actor resizes
    td = actor(td)
    assert td["action"].shape == (c.chunk_length, c.action_dim)
    assert td["llmd_features"].shape == (c.chunk_length, c.width)
    want = policy.last_layer_features(
        td["observation"][None], resize_pixels(td["pixels"], IMAGE)[None]
    )[0]
    torch.testing.assert_close(td["llmd_features"], want)
    nxt = rgb_env.step(td)["next"]
    assert nxt["pixels"].dtype == torch.uint8 and nxt["chunk_ee_pos"].shape == (16, 3)
    with pytest.raises(KeyError, match="obs_mode='rgb'"):
        actor(TensorDict({"observation": td["observation"]}, []))
