"""Collection refuses, before any worker starts, an instruction the policy's text encoder
cannot take and a language suite for a policy without language (real files and loaders)."""

from __future__ import annotations

import pytest
import torch

from vlafail_rl.data.config import CollectConfig
from vlafail_rl.data.rollouts import collect_rollouts
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.envs.instructions import TASK_INSTRUCTIONS
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer, save_policy
from vlafail_rl.policies.text import INSTRUCTION_BYTES, Conditioning


def _short_encoder_policy(tmp_path):
    """A PickCube policy whose text encoder takes 3 words (the ID instruction has 11)."""
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(
        obs_dim=42 + INSTRUCTION_BYTES,
        action_dim=4,
        width=16,
        depth=1,
        heads=2,
        vocabulary=("cube", "pick", "up"),
        max_words=3,
    )
    policy = FlowPolicy(cfg, Normalizer.fit(torch.randn(32, 42), torch.randn(32, 4))).eval()
    fp = save_policy(policy, tmp_path / "ckpt")
    obs = Conditioning(42).observation(torch.randn(64, 42), "pick up cube")
    feats = [policy.last_layer_features(obs)]
    stats = LLMDStatistics.fit(feats, checkpoint_fingerprint=fp, noise_seed=cfg.noise_seed)
    return tmp_path / "ckpt", stats.save(tmp_path / "stats.safetensors")


def test_an_instruction_longer_than_the_text_encoder_is_refused_up_front(tmp_path):
    ckpt, stats = _short_encoder_policy(tmp_path)
    cfg = CollectConfig(ckpt=ckpt, stats=stats, episodes=1, out=tmp_path / "out", v_min=0.01)
    words = len(TASK_INSTRUCTIONS["PickCube"][0].split())
    with pytest.raises(ValueError, match=rf"has {words} words, more than .*max_words=3\)$"):
        collect_rollouts(cfg, progress=False)


def test_a_language_suite_needs_a_policy_that_reads_instructions(ckpt, tmp_path):
    policy_dir, stats = ckpt
    cfg = CollectConfig(
        ckpt=policy_dir,
        stats=stats,
        suite="lang-empty",
        episodes=1,
        out=tmp_path / "out",
        v_min=0.01,
    )
    with pytest.raises(ValueError, match="language suites need an instruction-conditioned"):
        collect_rollouts(cfg, progress=False)


def test_a_served_policy_refuses_a_too_long_instruction_up_front_too(tmp_path):
    """Through `vlafail serve` the text encoder stays on the server: the collection asks it
    (check_instruction) before starting workers and gets the same one-line refusal."""
    from vlafail_rl.policies import load_chunked_policy
    from vlafail_rl.policies.server import PolicyServer, write_address

    ckpt, stats = _short_encoder_policy(tmp_path)
    local, meta = load_chunked_policy(ckpt)
    words = len(TASK_INSTRUCTIONS["PickCube"][0].split())
    with PolicyServer(local, meta) as server:
        address = write_address(tmp_path / "addr", server.url, server.token, meta["fingerprint"])
        cfg = CollectConfig(ckpt=address, stats=stats, episodes=1, out=tmp_path / "o", v_min=0.01)
        with pytest.raises(
            ValueError, match=rf"has {words} words, more than .*max_words=3\) \(the policy served"
        ):
            collect_rollouts(cfg, progress=False)
        remote, _ = load_chunked_policy(address)
        remote.check_instruction("pick up cube")  # within the limit: no error
        remote.close()
    assert not (tmp_path / "o").exists() or not list((tmp_path / "o").rglob("*.safetensors"))
