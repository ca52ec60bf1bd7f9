"""MLPFlowPolicy: the ChunkedPolicy protocol implemented by a policy that shares nothing with
FlowPolicy (its own network, time convention, normaliser, checkpoint format and
fingerprint), with LLMD features from a FeatureTap on its final projection."""

from __future__ import annotations

import json
import pickle

import pytest
import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDict

from vlafail_rl.data.demos import build_dataset
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.detectors.baselines import diff_scores
from vlafail_rl.policies import (
    ChunkedPolicy,
    MLPFlowConfig,
    MLPFlowPolicy,
    PolicyActor,
    RangeNormalizer,
    load_chunked_policy,
    load_mlp_flow,
    noise_from_seed,
    sample_chunks,
    save_mlp_flow,
)
from vlafail_rl.policies.formats import registered_policy_formats
from vlafail_rl.policies.interface import check_policy
from vlafail_rl.policies.mlp_flow import MLP_FLOW_FORMAT, mlp_flow_fingerprint
from vlafail_rl.training import fit_llmd, train_mlp_flow

OBS, D, H, R, F = 7, 3, 8, 4, 12


def _policy(seed: int = 0, **arch) -> MLPFlowPolicy:
    torch.manual_seed(seed)
    cfg = MLPFlowConfig(
        obs_dim=OBS, action_dim=D, chunk_length=H, executed=R, hidden=32, feature_dim=F, **arch
    )
    norm = RangeNormalizer.fit(torch.randn(64, OBS) * 2, torch.rand(64, D) - 0.5)
    return MLPFlowPolicy(cfg, norm).eval()


def _batch(b: int = 5, seed: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": torch.randn(b, OBS, generator=g)}, [b])


def _direct_features(p: MLPFlowPolicy, batch: TensorDict, noise: torch.Tensor) -> torch.Tensor:
    """The token features at tau = 1 (the first call) written out from the module's parts."""
    m, c = p.module, p.config
    obs = p.normalizer.normalize_obs(batch["observation"])
    tau = torch.ones(obs.shape[0])
    half = c.time_dim // 2
    freqs = torch.exp(torch.linspace(0.0, torch.log(torch.tensor(200.0)).item(), half))
    emb = m.time_embed(
        torch.cat(
            [(tau[:, None] * freqs * torch.pi).sin(), (tau[:, None] * freqs * torch.pi).cos()], -1
        )
    )
    h = m.mixer(torch.cat([obs, noise.flatten(1), emb], -1)).reshape(-1, H, F) + m.token_pos
    return h + m.token_head(h)


def test_it_is_a_chunked_policy_with_its_shapes():
    p = _policy()
    assert isinstance(p, ChunkedPolicy) and check_policy(p) is p
    assert (p.chunk_length, p.executed, p.action_dim, p.feature_dim) == (H, R, D, F)
    assert (
        p.noise_shape == (H, D) and p.prior_noise.shape == (H, D) and p.in_keys == ("observation",)
    )
    batch = _batch()
    assert p.predict_action_chunk(batch).shape == (5, H, D)
    assert p.llmd_features(batch).shape == (5, H, F)
    assert sample_chunks(p, batch, 3, torch.Generator().manual_seed(0)).shape == (5, 3, H, D)
    assert MLP_FLOW_FORMAT in registered_policy_formats()


def test_llmd_features_are_the_out_proj_input_at_the_first_call_from_the_prior():
    p, batch = _policy(), _batch()
    prior = p.prior_noise.expand(5, H, D)
    with torch.no_grad():
        want = _direct_features(p, batch, prior)
        torch.testing.assert_close(p.llmd_features(batch), want, rtol=1e-6, atol=1e-6)
        # the same features come free with the chunk sampled from a0* (one sampling pass)
        chunk, feats = p.predict_with_features(batch, prior)
    torch.testing.assert_close(feats, want, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(chunk, p.predict_action_chunk(batch, prior), rtol=0, atol=0)
    # the protocol's a0* of seed noise_seed is the policy's own; another seed gives others
    torch.testing.assert_close(noise_from_seed(p, p.noise_seed), p.prior_noise, rtol=0, atol=0)
    other = noise_from_seed(p, p.noise_seed + 1)
    f1 = p.llmd_features(batch, other)
    torch.testing.assert_close(
        f1, _direct_features(p, batch, other.expand(5, H, D)), rtol=1e-6, atol=1e-6
    )
    assert not torch.allclose(f1, want)
    # from random noise the chunk follows the noise, the features stay those of a0*
    noise = torch.randn(5, H, D)
    chunk, feats = p.predict_with_features(batch, noise)
    torch.testing.assert_close(chunk, p.predict_action_chunk(batch, noise), rtol=0, atol=0)
    torch.testing.assert_close(feats, want, rtol=1e-6, atol=1e-6)
    assert len(p.module.out_proj._forward_pre_hooks) == 0  # the tap never stays armed


def test_sampling_is_deterministic_from_a_noise_and_integrates_from_the_noise_end():
    p, batch = _policy(flow_steps=1), _batch()
    noise = torch.randn(5, H, D)
    obs = p.normalizer.normalize_obs(batch["observation"])
    with torch.no_grad():
        u = p.module(obs, noise, torch.ones(5))  # one Euler step from tau = 1 to 0
    want = p.normalizer.unnormalize_action(noise - u)
    torch.testing.assert_close(p.predict_action_chunk(batch, noise), want, rtol=1e-6, atol=1e-6)
    assert not torch.allclose(p.predict_action_chunk(batch), p.predict_action_chunk(batch))


def test_own_sample_chunks_equal_the_generic_sampling():
    p, batch = _policy(), _batch()
    mine = p.sample_chunks(batch, 4, torch.Generator().manual_seed(3))
    rep = batch.apply(lambda x: x.repeat_interleave(4, dim=0), batch_size=[20])
    noise = torch.randn(20, H, D, generator=torch.Generator().manual_seed(3))
    generic = p.predict_action_chunk(rep, noise).reshape(5, 4, H, D)
    torch.testing.assert_close(mine, generic, rtol=1e-6, atol=1e-6)


def test_flow_loss_is_diffs_loss_in_the_papers_time_convention():
    p, batch = _policy(), _batch()
    g = torch.Generator().manual_seed(0)
    chunks = p.predict_action_chunk(batch, torch.randn(5, H, D, generator=g))
    t = torch.rand(5, 6, generator=g)
    noise = torch.randn(5, 6, H, D, generator=g)
    obs = p.normalizer.normalize_obs(batch["observation"]).repeat_interleave(6, dim=0)

    def paper_velocity(a_t, tt):  # paper: a_t = (1 - t) a0 + t a1, velocity a1 - a0
        u = p.module(obs, a_t.reshape(30, H, D), (1 - tt).reshape(-1))  # u ~ noise - action
        return -u.reshape(a_t.shape)

    with torch.no_grad():
        want = diff_scores(paper_velocity, p.normalizer.normalize_action(chunks), t, noise)
    got = p.flow_loss(batch, chunks, t, noise)
    assert got.shape == (5,)
    torch.testing.assert_close(got, want.float(), rtol=1e-5, atol=1e-6)


def test_checkpoint_round_trip_through_the_registered_format(tmp_path):
    p, batch = _policy(), _batch()
    fp = save_mlp_flow(p, tmp_path / "ckpt", {"task": "PushCube"})
    doc = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert doc["format"] == MLP_FLOW_FORMAT and doc["meta"] == {"task": "PushCube"}
    q, meta = load_chunked_policy(tmp_path / "ckpt")
    assert isinstance(q, MLPFlowPolicy) and meta["fingerprint"] == fp == mlp_flow_fingerprint(
        tmp_path / "ckpt"
    )
    assert meta["task"] == "PushCube"
    noise = torch.randn(5, H, D)
    torch.testing.assert_close(
        q.predict_action_chunk(batch, noise), p.predict_action_chunk(batch, noise), rtol=0, atol=0
    )
    torch.testing.assert_close(q.llmd_features(batch), p.llmd_features(batch), rtol=0, atol=0)
    torch.testing.assert_close(q.prior_noise, p.prior_noise, rtol=0, atol=0)


def test_the_fingerprint_covers_weights_normaliser_and_config(tmp_path):
    p = _policy()
    base = save_mlp_flow(p, tmp_path / "a")
    assert save_mlp_flow(p, tmp_path / "b", {"note": "meta is not fingerprinted"}) == base
    q = _policy()
    with torch.no_grad():
        q.module.out_proj.bias.add_(1e-3)
    assert save_mlp_flow(q, tmp_path / "c") != base
    swapped = MLPFlowPolicy(
        p.config, RangeNormalizer.fit(torch.randn(9, OBS), torch.rand(9, D)), p.module
    )
    assert save_mlp_flow(swapped, tmp_path / "d") != base
    cfg = tmp_path / "a" / "config.json"
    doc = json.loads(cfg.read_text())
    doc["config"]["flow_steps"] = 5  # same weights, other sampler
    cfg.write_text(json.dumps(doc))
    assert mlp_flow_fingerprint(tmp_path / "a") != base


def test_bad_checkpoints_give_errors_naming_the_file(tmp_path):
    p = _policy()
    ckpt = tmp_path / "ckpt"
    save_mlp_flow(p, ckpt)
    weights = ckpt / "model.safetensors"
    state = load_file(str(weights))
    state["out_proj.bias"] = torch.full_like(state["out_proj.bias"], float("nan"))
    save_file(state, str(weights))
    with pytest.raises(ValueError, match=r"model\.safetensors: tensor 'out_proj\.bias' holds NaN"):
        load_chunked_policy(ckpt)
    weights.write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match=r"policy weights .* is corrupt or truncated"):
        load_chunked_policy(ckpt)
    save_mlp_flow(p, ckpt)
    other = MLPFlowPolicy(
        MLPFlowConfig(
            obs_dim=OBS, action_dim=D, chunk_length=H, executed=R, hidden=16, feature_dim=F
        ),
        p.normalizer,
    )
    save_file({k: v.contiguous() for k, v in other.module.state_dict().items()}, str(weights))
    with pytest.raises(ValueError, match="weights do not match"):
        load_chunked_policy(ckpt)
    save_mlp_flow(p, ckpt)
    (ckpt / "normalizer.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match=r"normalizer\.safetensors"):
        load_chunked_policy(ckpt)
    save_mlp_flow(p, ckpt)
    save_file({"obs_low": torch.zeros(OBS)}, str(ckpt / "normalizer.safetensors"))
    with pytest.raises(ValueError, match="lack the tensors"):
        load_chunked_policy(ckpt)
    save_mlp_flow(p, ckpt)
    doc = json.loads((ckpt / "config.json").read_text())
    doc["config"]["executed"] = H
    (ckpt / "config.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="invalid policy config: executed"):
        load_chunked_policy(ckpt)
    doc["format"] = "something-else"
    (ckpt / "config.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="not a vlafail-mlp-flow checkpoint config"):
        load_mlp_flow(ckpt)
    with pytest.raises(ValueError, match=r"registered formats: .*vlafail-mlp-flow"):
        load_chunked_policy(ckpt)


def test_policy_actor_fit_llmd_and_pickled_copies_work_through_the_protocol():
    p = _policy()
    td = PolicyActor(p, noise="fixed")(TensorDict({"observation": torch.randn(2, OBS)}, [2]))
    assert td["action"].shape == (2, H, D) and td["llmd_features"].shape == (2, H, F)
    batch = TensorDict({"observation": td["observation"]}, [2])
    torch.testing.assert_close(td["llmd_features"], p.llmd_features(batch), rtol=0, atol=0)
    torch.testing.assert_close(
        td["action"], p.predict_action_chunk(batch, p.prior_noise.expand(2, H, D)), rtol=0, atol=0
    )
    td = PolicyActor(p, noise="parallel")(TensorDict({"observation": torch.randn(6, OBS)}, [6]))
    assert td["llmd_features"].shape == (6, H, F)
    stats = fit_llmd(p, torch.randn(300, OBS), "fp", token_wise=True, noise_seed=p.noise_seed)
    assert isinstance(stats, LLMDStatistics) and stats.num_samples == 300
    assert stats.score(p.llmd_features(_batch())).shape == (5,)
    # collector workers get pickled copies: the copy's tap hooks the copy's module
    q = pickle.loads(pickle.dumps(p))
    assert q.tap.module is q.module.out_proj and q.tap.module is not p.module.out_proj
    torch.testing.assert_close(q.llmd_features(_batch()), p.llmd_features(_batch()), rtol=0, atol=0)


def test_fit_llmd_under_another_seed_hands_each_batch_noise_per_query():
    """The protocol's noise is ``[B, H, D_noise]`` (a LeRobot policy refuses ``[H, D]``):
    fit_llmd under another a0* seed passes every batch its own expanded noise, and the fit
    equals one over features computed by hand under noise_from_seed."""
    p = _policy()
    own = p.llmd_features
    shapes = []

    def strict(batch, noise=None):
        shapes.append(None if noise is None else tuple(noise.shape))
        if noise is not None and tuple(noise.shape) != (batch.shape[0], H, D):
            raise ValueError(f"noise of shape {tuple(noise.shape)} for {batch.shape[0]} queries")
        return own(batch, noise)

    p.llmd_features = strict  # the instance's method, wrapped (no mock of the math)
    obs = torch.randn(7, OBS)
    stats = fit_llmd(p, obs, "fp", batch_size=4, noise_seed=p.noise_seed + 1)
    assert shapes == [(4, H, D), (3, H, D)] and stats.noise_seed == p.noise_seed + 1
    noise = noise_from_seed(p, p.noise_seed + 1)
    by_hand = LLMDStatistics.fit(  # the same two batches (the sums' order is the fit's)
        own(TensorDict({"observation": obs[a:b]}, [b - a]), noise.expand(b - a, H, D))
        for a, b in ((0, 4), (4, 7))
    )
    batch = _batch()
    torch.testing.assert_close(stats.score(own(batch)), by_hand.score(own(batch)))
    shapes.clear()
    fit_llmd(p, obs, "fp", batch_size=4)  # its own a0*: the policy's default, no noise given
    assert shapes == [None, None]


def _dataset(root, n: int = 6, steps: int = 20):
    """A demo dataset built by the real build_dataset; each demo holds one state and one
    action, a function of it, so every chunk is determined by its observation."""
    (root / "episodes").mkdir(parents=True)
    g = torch.Generator().manual_seed(0)
    w = torch.randn(OBS, D, generator=g)
    for seed in range(n):
        obs = torch.randn(1, OBS, generator=g).expand(steps, OBS)
        tensors = {
            "obs": obs.contiguous(),
            "action": torch.tanh(obs @ w).contiguous(),
            "ee_pos": torch.randn(steps, 3, generator=g),
            "ee_quat": torch.randn(steps, 4, generator=g),
            "success": torch.ones(steps, dtype=torch.bool),
        }
        meta = {
            "task": "PushCube",
            "control_mode": "pd_ee_delta_pos",
            "horizon": str(steps),
            "obs_mode": "state",
            "image_size": "0",
            "seed": str(seed),
            "length": str(steps),
        }
        save_file(tensors, str(root / "episodes" / f"seed_{seed:07d}.safetensors"), meta)
    return build_dataset(root)


def test_train_mlp_flow_learns_is_seeded_and_writes_the_ckpt_root_layout(tmp_path):
    from vlafail_rl.data.demos import load_dataset
    from vlafail_rl.training import ChunkWindows

    data = _dataset(tmp_path / "demos")
    arch = {"chunk_length": H, "executed": R, "hidden": 64, "feature_dim": F}
    kw = dict(steps=300, batch_size=32, lr=3e-3, warmup=20, arch=arch, threads=1)
    s1 = train_mlp_flow(data, tmp_path / "a" / "PushCube", **kw)
    s2 = train_mlp_flow(data, tmp_path / "b" / "PushCube", **kw)
    assert s1["fingerprint"] == s2["fingerprint"]  # seeded: the same checkpoint (same threads)
    assert s1["last_loss"] < 0.25 * s1["first_loss"]
    summary = json.loads((tmp_path / "a" / "PushCube" / "summary.json").read_text())
    assert summary["checkpoint"] == str(tmp_path / "a" / "PushCube" / "checkpoint")
    assert summary["task"] == "PushCube" and summary["id_success"] is None
    policy, meta = load_chunked_policy(summary["checkpoint"])
    assert meta["fingerprint"] == s1["fingerprint"] and policy.chunk_length == H
    # the chunks it samples from a0* follow the demos' chunks
    windows = ChunkWindows(load_dataset(data)[0], H)
    n = len(windows)
    batch = TensorDict({"observation": windows.obs}, [n])
    chunks = policy.predict_action_chunk(batch, policy.prior_noise.expand(n, H, D))
    assert (chunks - windows.chunks).abs().mean() < 0.3 * windows.chunks.abs().mean()
    s3 = train_mlp_flow(data, tmp_path / "c", **{**kw, "steps": 20, "seed": 1})
    assert s3["fingerprint"] != s1["fingerprint"]
    with pytest.raises(ValueError, match="steps and batch_size must be >= 1"):
        train_mlp_flow(data, tmp_path / "d", steps=0)


def test_the_runnable_examples_of_docs_policies_run(tmp_path, monkeypatch):
    """docs/policies.md runs as written. The openpi recipe (marked untested) and the LeRobot
    example (run by tests/lerobot_env/test_lerobot_docs.py in the LeRobot environment) are
    only compiled here: neither library is a dependency of the main environment."""
    import re
    import tempfile
    from pathlib import Path

    doc = Path(__file__).resolve().parents[2] / "docs" / "policies.md"
    blocks = re.findall(r"```python\n(.*?)```", doc.read_text(), flags=re.S)
    monkeypatch.setattr(tempfile, "mkdtemp", lambda *a, **k: str(tmp_path))
    namespace: dict = {}
    ran = 0
    for block in blocks:
        code = compile(block, str(doc), "exec")
        if not block.startswith(("# Untested here", "# In .venv-lerobot")):
            exec(code, namespace)
            ran += 1
    assert ran == 2 and len(blocks) == 4
    assert (tmp_path / "PushCube" / "checkpoint" / "config.json").is_file()
