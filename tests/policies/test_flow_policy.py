"""ChunkedFlowPolicy: shapes, config checks, the detector interface, checkpoints."""

from __future__ import annotations

import pytest
import torch

from vlafail_rl.policies import (
    ChunkedFlowPolicy,
    FlowPolicyConfig,
    Normalizer,
    checkpoint_fingerprint,
    load_policy,
    save_policy,
)


def tiny(**kw) -> ChunkedFlowPolicy:
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=6, action_dim=4, width=32, depth=2, heads=2, **kw)
    gen = torch.Generator().manual_seed(1)
    norm = Normalizer.fit(torch.randn(64, 6, generator=gen) * 2, torch.rand(64, 4, generator=gen))
    return ChunkedFlowPolicy(cfg, norm).eval()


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
    r = ChunkedFlowPolicy(FlowPolicyConfig(**{**c.to_dict(), "noise_seed": 7}), p.normalizer)
    r.load_state_dict({k: v for k, v in p.state_dict().items() if k != "fixed_noise"}, strict=False)
    r.eval()
    obs = torch.randn(5, c.obs_dim)
    torch.testing.assert_close(q.last_layer_features(obs), r.last_layer_features(obs))
    assert not torch.allclose(q.last_layer_features(obs), p.last_layer_features(obs))
    assert p.with_noise_seed(c.noise_seed).fixed_noise.equal(p.fixed_noise)
