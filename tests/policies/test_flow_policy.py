"""FlowPolicy: shapes, config checks, the detector interface, checkpoints."""

from __future__ import annotations

import pytest
import torch

from vlafail_rl.policies import (
    FlowPolicy,
    FlowPolicyConfig,
    Normalizer,
    checkpoint_fingerprint,
    load_policy,
    save_policy,
)


def tiny(**kw) -> FlowPolicy:
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=6, action_dim=4, width=32, depth=2, heads=2, **kw)
    gen = torch.Generator().manual_seed(1)
    norm = Normalizer.fit(torch.randn(64, 6, generator=gen) * 2, torch.rand(64, 4, generator=gen))
    return FlowPolicy(cfg, norm).eval()


def test_shapes():
    p = tiny()
    obs = torch.randn(5, 6)
    assert p.predict_action_chunk(obs).shape == (5, 16, 4)
    assert p.last_layer_features(obs).shape == (5, 16, 32)
    assert p.sample_chunks(obs, 3).shape == (5, 3, 16, 4)
    chunk, feats = p.predict_action_chunk(obs, noise="parallel", return_features=True)
    assert chunk.shape == (5, 16, 4) and feats.shape == (5, 16, 32)
    loss, logs = p({"obs": obs, "action": torch.rand(5, 16, 4)})
    assert loss.ndim == 0 and "loss" in logs
    t, eps = torch.rand(5, 7), torch.randn(5, 7, 16, 4)
    assert p.flow_loss(obs, chunk, t, eps).shape == (5,)


def test_fixed_sampling_first_step_features_equal_last_layer_features_exactly():
    p = tiny()
    obs = torch.randn(4, 6)
    _, feats = p.predict_action_chunk(obs, noise="fixed", return_features=True)
    assert torch.equal(feats, p.last_layer_features(obs))
    _, par = p.predict_action_chunk(obs, noise="parallel", return_features=True)
    torch.testing.assert_close(par, p.last_layer_features(obs), rtol=1e-5, atol=1e-5)


def test_features_and_fixed_chunks_are_deterministic_random_chunks_are_not():
    p = tiny()
    obs = torch.randn(3, 6)
    assert torch.equal(p.last_layer_features(obs), p.last_layer_features(obs))
    assert torch.equal(
        p.predict_action_chunk(obs, noise="fixed"), p.predict_action_chunk(obs, noise="fixed")
    )
    assert not torch.equal(p.predict_action_chunk(obs), p.predict_action_chunk(obs))
    # the fixed noise a0* is a function of the recorded seed
    assert torch.equal(tiny(noise_seed=3).fixed_noise, tiny(noise_seed=3).fixed_noise)
    assert not torch.equal(tiny(noise_seed=3).fixed_noise, tiny(noise_seed=4).fixed_noise)


def test_select_action_executes_r_actions_per_query():
    p = tiny()
    obs = torch.randn(1, 6)
    chunk = p.predict_action_chunk(obs, noise="fixed")
    p.reset()
    acts = [p.select_action(obs, noise="fixed") for _ in range(8)]
    torch.testing.assert_close(torch.stack(acts, 1), chunk[:, :8])


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path):
    p = tiny()
    fp = save_policy(p, tmp_path / "ckpt", {"task": "Toy"})
    loaded, meta = load_policy(tmp_path / "ckpt")
    obs = torch.randn(4, 6)
    assert torch.equal(
        loaded.predict_action_chunk(obs, noise="fixed"), p.predict_action_chunk(obs, noise="fixed")
    )
    assert torch.equal(loaded.last_layer_features(obs), p.last_layer_features(obs))
    assert meta["fingerprint"] == fp == checkpoint_fingerprint(tmp_path / "ckpt")
    assert meta["task"] == "Toy"
    # a different checkpoint has a different fingerprint
    assert save_policy(tiny(noise_seed=9), tmp_path / "other") != fp


def test_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no policy checkpoint"):
        load_policy(tmp_path)
    save_policy(tiny(), tmp_path / "c")
    cfg = (tmp_path / "c" / "config.json").read_text().replace('"width": 32', '"width": 64')
    (tmp_path / "c" / "config.json").write_text(cfg)
    with pytest.raises(ValueError, match="weights do not match"):
        load_policy(tmp_path / "c")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"executed": 16}, r"R=16.*H=16"),
        ({"width": 30, "heads": 4}, "divide"),
        ({"time_sampling": "logit"}, "time_sampling"),
        ({"flow_steps": 0}, "flow_steps"),
        ({"obs_dim": 0}, "obs_dim"),
        ({"image_size": 64, "image_pool": "max"}, r"image_pool must be one of .*'max'"),
    ],
)
def test_config_validation(kwargs, match):
    base = {"obs_dim": 6, "action_dim": 4}
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        FlowPolicyConfig(**base)


def test_bad_observation_and_noise_mode():
    p = tiny()
    with pytest.raises(ValueError, match=r"obs must have shape \[B, 6\]"):
        p.predict_action_chunk(torch.randn(2, 5))
    with pytest.raises(ValueError, match="noise must be one of"):
        p.predict_action_chunk(torch.randn(2, 6), noise="zero")


def test_with_noise_seed_changes_only_a0_star():
    p = tiny()
    before = p.fixed_noise.clone()
    q = p.with_noise_seed(7)
    assert q.config.noise_seed == 7 and torch.equal(p.fixed_noise, before)
    c = p.config
    expected = torch.randn(c.chunk_length, c.action_dim, generator=torch.Generator().manual_seed(7))
    assert torch.equal(q.fixed_noise, expected)
    # the same as a policy built with noise_seed=7 carrying p's weights
    r = FlowPolicy(FlowPolicyConfig(**{**c.to_dict(), "noise_seed": 7}), p.normalizer)
    r.load_state_dict({k: v for k, v in p.state_dict().items() if k != "fixed_noise"}, strict=False)
    r.eval()
    obs = torch.randn(5, c.obs_dim)
    torch.testing.assert_close(q.last_layer_features(obs), r.last_layer_features(obs))
    assert not torch.allclose(q.last_layer_features(obs), p.last_layer_features(obs))
    assert p.with_noise_seed(c.noise_seed).fixed_noise.equal(p.fixed_noise)


def test_spatial_softmax_is_the_softmax_weighted_mean_pixel_position():
    from vlafail_rl.policies.flow import _SpatialSoftmax

    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 4, 5, generator=gen)
    pool = _SpatialSoftmax()
    with torch.no_grad():
        pool.temperature.fill_(0.7)
        out = pool(x)
    # brute force: every pixel's weight exp(x / T) / sum, times its coordinate in [-1, 1]
    for b in range(2):
        for c in range(3):
            w = [[float(torch.exp(x[b, c, i, j] / 0.7)) for j in range(5)] for i in range(4)]
            total = sum(map(sum, w))
            ex = sum(w[i][j] * (-1 + 2 * j / 4) for i in range(4) for j in range(5)) / total
            ey = sum(w[i][j] * (-1 + 2 * i / 3) for i in range(4) for j in range(5)) / total
            assert out[b, c].item() == pytest.approx(ex, abs=1e-5)
            assert out[b, 3 + c].item() == pytest.approx(ey, abs=1e-5)
    # closed form: a single sharp peak sits at its own pixel's coordinates
    peak = torch.full((1, 1, 4, 5), -1e4)
    peak[0, 0, 3, 1] = 0.0
    torch.testing.assert_close(pool(peak).detach(), torch.tensor([[-0.5, 1.0]]))
    # the grids are kept between calls and rebuilt for a new map size
    grids = pool._grids
    pool(peak)
    assert pool._grids is grids
    wide = torch.full((1, 1, 2, 3), -1e4)
    wide[0, 0, 0, 2] = 0.0
    torch.testing.assert_close(pool(wide).detach(), torch.tensor([[1.0, -1.0]]))


def test_image_pool_names_agree_between_policy_and_training_config():
    import typing

    from vlafail_rl.policies.flow import IMAGE_POOLS
    from vlafail_rl.training.config import PolicyArch

    hint = typing.get_type_hints(PolicyArch)["image_pool"]
    assert set(typing.get_args(hint)) == set(IMAGE_POOLS)
    assert PolicyArch().image_pool == FlowPolicyConfig(obs_dim=1, action_dim=1).image_pool


def image_tiny(**kw) -> FlowPolicy:
    return tiny(image_size=16, **kw)


def test_image_checkpoints_written_before_image_pool_load_with_mean_pooling(tmp_path):
    import json

    p = image_tiny(image_pool="mean")
    save_policy(p, tmp_path / "old")
    doc = json.loads((tmp_path / "old" / "config.json").read_text())
    del doc["config"]["image_pool"]  # as written before the field existed
    (tmp_path / "old" / "config.json").write_text(json.dumps(doc))
    loaded, _ = load_policy(tmp_path / "old")
    assert loaded.config.image_pool == "mean"
    obs, pix = torch.randn(2, 6), torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8)
    assert torch.equal(
        loaded.predict_action_chunk(obs, noise="fixed", pixels=pix),
        p.predict_action_chunk(obs, noise="fixed", pixels=pix),
    )
    # new image checkpoints default to spatial softmax and load as it
    save_policy(image_tiny(), tmp_path / "new")
    assert load_policy(tmp_path / "new")[0].config.image_pool == "spatial-softmax"


def test_object_head_loss_is_the_squared_error_of_the_position_in_decimetres():
    p = image_tiny(object_head=True)
    gen = torch.Generator().manual_seed(2)
    obs, pos = torch.randn(5, 6, generator=gen), torch.rand(5, 3, generator=gen) * 0.2
    pix = torch.randint(0, 256, (5, 16, 16, 3), dtype=torch.uint8, generator=gen)
    batch = {"obs": obs, "action": torch.rand(5, 16, 4, generator=gen), "pixels": pix}
    _, logs = p(batch)
    assert "object_loss" not in logs  # no positions in the batch: the flow loss alone
    total, logs = p({**batch, "object_pos": pos})
    token = p.image_encoder(pix)[:, 0]  # the image token
    predicted = token @ p.object_head.weight.T + p.object_head.bias
    want = sum(float((predicted[i, d] - 10 * pos[i, d]) ** 2) for i in range(5) for d in range(3))
    assert logs["object_loss"] == pytest.approx(want / 15, rel=1e-5)
    assert float(total) == pytest.approx(logs["loss"] + logs["object_loss"], rel=1e-5)
    # acting and the detectors never use the head: the same chunks and features without it
    plain = image_tiny()
    plain.load_state_dict({k: v for k, v in p.state_dict().items() if "object_head" not in k})
    assert torch.equal(plain.last_layer_features(obs, pix), p.last_layer_features(obs, pix))
    with pytest.raises(ValueError, match="object_head needs an image encoder"):
        FlowPolicyConfig(obs_dim=6, action_dim=4, object_head=True)
