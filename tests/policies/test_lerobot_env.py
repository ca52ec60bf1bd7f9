"""LeRobot VLAs from the main environment: the adapter's tests run in the LeRobot environment
(``.venv-lerobot``, built by ``make setup``), and a tiny SmolVLA served from there is scored
live by a collection here.

Without that environment these tests skip, except where ``VLAFAIL_REQUIRE_LEROBOT=1`` (CI sets
it): there a missing environment is a failure, not a skip.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
LEROBOT_PYTHON = Path(os.environ.get("VLAFAIL_LEROBOT_PYTHON", ROOT / ".venv-lerobot/bin/python"))


@pytest.fixture(scope="module")
def lerobot_python():
    if not LEROBOT_PYTHON.is_file():
        message = f"no LeRobot environment at {LEROBOT_PYTHON} (make setup builds it)"
        if os.environ.get("VLAFAIL_REQUIRE_LEROBOT", "") not in ("", "0"):
            pytest.fail(message + "; VLAFAIL_REQUIRE_LEROBOT is set")
        pytest.skip(message)
    return LEROBOT_PYTHON


def test_the_adapter_tests_pass_against_real_lerobot(lerobot_python):
    proc = subprocess.run(
        [
            *(str(lerobot_python), "-m", "pytest", "tests/lerobot_env", "-q"),
            *("-p", "no:cacheprovider", "-o", "addopts=", "-W", "ignore::DeprecationWarning"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    summary = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else proc.stderr
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "passed" in summary and "skipped" not in summary and "failed" not in summary, summary


@pytest.mark.slow
def test_a_served_smolvla_is_scored_live_by_a_collection(lerobot_python, tmp_path):
    from tensordict import TensorDict

    from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts, load_rollouts
    from vlafail_rl.detectors import LLMDStatistics
    from vlafail_rl.policies import load_chunked_policy

    ckpt, address = tmp_path / "smolvla", tmp_path / "served"
    build = (
        "import sys; from vlafail_rl.policies.lerobot_tiny import build_tiny_smolvla; "
        "build_tiny_smolvla(sys.argv[1], state_dim=29, action_dim=4, "
        "instructions=['pick up the red cube'], image_size=64, chunk_size=16, executed=8)"
    )
    subprocess.run([str(lerobot_python), "-c", build, str(ckpt)], check=True, cwd=tmp_path)
    server = subprocess.Popen(
        [
            *(str(lerobot_python), "-m", "vlafail_rl.cli.main", "serve", "--ckpt", str(ckpt)),
            *("--address", str(address), "--port", "0"),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.time() + 120
        while not (address / "config.json").is_file():
            assert server.poll() is None and time.time() < deadline, server.stderr.read()
            time.sleep(0.2)
        policy, meta = load_chunked_policy(address)
        assert policy.in_keys == ("observation", "pixels") and policy.noise_shape == (16, 32)
        g = torch.Generator().manual_seed(0)
        frames = TensorDict(
            {
                "observation": torch.randn(32, 29, generator=g),
                "pixels": torch.randint(0, 256, (32, 128, 128, 3), generator=g, dtype=torch.uint8),
            },
            [32],
        )
        stats = tmp_path / "stats.safetensors"
        LLMDStatistics.fit(
            [policy.llmd_features(frames)],
            checkpoint_fingerprint=meta["fingerprint"],
            noise_seed=policy.noise_seed,
        ).save(stats)
        out = tmp_path / "rollouts"
        cfg = CollectConfig(ckpt=address, stats=stats, episodes=1, out=out, v_min=0.01)
        collect_rollouts(cfg, progress=False)
        (episode,) = load_rollouts(out)
        assert episode.steps["chunk"].shape == (12, 16, 4)  # 96 steps, R = 8
        llmd, acc = episode.steps["llmd"], episode.steps["acc"]
        assert torch.isfinite(llmd).all() and (llmd > 0).all() and torch.isfinite(acc).all()
    finally:
        server.kill()
        server.wait()
