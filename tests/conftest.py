"""Shared pytest configuration: `gpu` tests skip where no CUDA device is present; a tiny
policy checkpoint with its LLMD statistics for the tests of collection, files and the CLI."""

from __future__ import annotations

import pytest
import torch

from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer, save_policy


@pytest.fixture(autouse=True)
def _denormals_as_torch_leaves_them():
    """Tests that call the ``vlafail`` entry point in-process have it flush denormals for the
    whole process (as a command should); later tests start from torch's default again."""
    yield
    torch.set_flush_denormal(False)


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip_gpu = pytest.mark.skip(reason="needs a CUDA device (none on this machine)")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip_gpu)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    """A tiny untrained PickCube policy checkpoint and LLMD statistics bound to it."""
    root = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=42, action_dim=4, width=32, depth=1, heads=2)
    norm = Normalizer.fit(torch.randn(64, 42), torch.randn(64, 4) * 0.3)
    policy = FlowPolicy(cfg, norm).eval()
    fp = save_policy(policy, root / "ckpt")
    stats = LLMDStatistics.fit(
        [policy.last_layer_features(torch.randn(256, 42))],
        checkpoint_fingerprint=fp,
        noise_seed=cfg.noise_seed,
    )
    stats.save(root / "stats.safetensors")
    return root / "ckpt", root / "stats.safetensors"
