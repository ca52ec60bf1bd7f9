"""LeRobot VLAs from the main environment: the adapter's tests run in the LeRobot environment
(``.venv-lerobot``, built by ``make setup``), and a tiny SmolVLA served from there is scored
live by a collection here.

Without that environment these tests skip, except where ``VLAFAIL_REQUIRE_LEROBOT=1`` (CI sets
it): there a missing environment is a failure, not a skip.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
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
def test_fine_tune_the_lerobot_way_then_score_it_live(lerobot_python, tmp_path, monkeypatch):
    """scripts/lerobot_fine_tune_then_fit.py without the pipeline: RGB demos of two tasks ->
    a LeRobotDataset -> lerobot-train (a few steps) -> one server per task; then LLMD fitted
    on the served policy and a scored collection through the server."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "lerobot_ftf", ROOT / "scripts" / "lerobot_fine_tune_then_fit.py"
    )
    script = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, script)  # its dataclasses look it up
    spec.loader.exec_module(script)
    import tyro

    out = tmp_path / "run"
    args = tyro.cli(
        script.Args,
        args=[
            *("--tasks", "PickCube", "PushCube", "--out", str(out), "--demos", "2"),
            *("--demo-workers", "1", "--steps", "4", "--batch-size", "2"),
            *("--eval-episodes", "0", "--no-pipeline"),
            *("--lerobot-python", str(lerobot_python)),
        ],
    )
    servers: dict = {}
    try:
        _scored_through_the_servers(script.run(args, servers), out, lerobot_python, tmp_path)
        _stages_are_reused_or_refused(out, lerobot_python)
    finally:
        for proc in servers.values():
            proc.kill()
            proc.wait()


def _stages_are_reused_or_refused(out, lerobot_python):
    """The LeRobot stages rerun with the same settings are reused; with another width the
    trained one is refused by name, not reused as if it had that width."""
    cmd = [
        *(str(lerobot_python), "-m", "vlafail_rl.training.lerobot"),
        *("--demo-root", str(out / "demos"), "--tasks", "PickCube", "PushCube"),
        *("--out", str(out / "lerobot"), "--steps", "4", "--batch-size", "2", "--width"),
    ]
    record = out / "lerobot" / "train" / "vlafail_train.json"
    trained_at = record.stat().st_mtime_ns
    same = subprocess.run([*cmd, "128"], cwd=ROOT, capture_output=True, text=True)
    assert same.returncode == 0, same.stderr[-3000:]
    assert record.stat().st_mtime_ns == trained_at  # not trained again
    other = subprocess.run([*cmd, "64"], cwd=ROOT, capture_output=True, text=True)
    assert other.returncode != 0
    assert "init was made with other settings (width=128 there, 64 now)" in other.stderr
    assert record.stat().st_mtime_ns == trained_at  # and nothing was overwritten
    # demos remade in place under the same folder are other data: refused, naming them
    meta = out / "demos" / "PushCube" / "dataset.json"
    meta.write_text(meta.read_text() + "\n")
    remade = subprocess.run([*cmd, "128"], cwd=ROOT, capture_output=True, text=True)
    assert remade.returncode != 0
    assert "dataset was made with other settings (demos=" in remade.stderr
    assert record.stat().st_mtime_ns == trained_at


def _scored_through_the_servers(result, out, lerobot_python, tmp_path):
    from tensordict import TensorDict

    from vlafail_rl.data.demos import load_dataset
    from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts, load_rollouts
    from vlafail_rl.detectors import LLMDStatistics
    from vlafail_rl.policies import load_chunked_policy

    assert set(result["summaries"]) == {"PickCube", "PushCube"}
    record = json.loads((out / "lerobot" / "train" / "vlafail_train.json").read_text())
    assert record["steps"] == 4 and record["seconds"] > 0
    assert result["summaries"]["PushCube"]["train_seconds"] == record["seconds"]
    info = json.loads((out / "lerobot" / "dataset" / "meta" / "info.json").read_text())
    lengths = [
        int(load_dataset(out / "demos" / t)[0]["demo_length"].sum())
        for t in ("PickCube", "PushCube")
    ]
    assert info["total_episodes"] == 4 and info["total_frames"] == sum(lengths)
    read = subprocess.run(
        [
            str(lerobot_python),
            "-c",
            "import sys; from lerobot.datasets.lerobot_dataset import LeRobotDataset as D; "
            "d = D('vlafail/maniskill-demos', root=sys.argv[1]); "
            "print(sorted(d.meta.tasks.index)); print(tuple(d[0]['observation.state'].shape))",
            str(out / "lerobot" / "dataset"),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    tasks, state = read.stdout.strip().splitlines()[-2:]
    assert "pick up the red cube and lift it to the goal" in tasks and "slide the cube" in tasks
    assert state == "(29,)"  # PushCube's 25 zero-padded to PickCube's 29

    policies = {
        t: load_chunked_policy(out / "policies" / t / "checkpoint")
        for t in ("PickCube", "PushCube")
    }
    # One set of trained weights, one instruction per task: two fingerprints.
    assert policies["PickCube"][1]["fingerprint"] != policies["PushCube"][1]["fingerprint"]
    trained = out / "lerobot" / "policies"
    assert (trained / "PickCube" / "lerobot" / "model.safetensors").samefile(
        trained / "PushCube" / "lerobot" / "model.safetensors"
    )
    policy, meta = policies["PushCube"]
    assert policy.obs_mode == "rgb"  # trained on rgb demos: the sidecar says so
    g = torch.Generator().manual_seed(0)
    frames = TensorDict(
        {
            "observation": torch.randn(32, 25, generator=g),
            "pixels": torch.randint(0, 256, (32, 64, 64, 3), generator=g, dtype=torch.uint8),
        },
        [32],
    )
    stats = tmp_path / "stats.safetensors"
    LLMDStatistics.fit(
        [policy.llmd_features(frames)],
        checkpoint_fingerprint=meta["fingerprint"],
        noise_seed=policy.noise_seed,
    ).save(stats)
    # another a0* seed (the pipeline's --seeds): the served policy gets noise per query
    from vlafail_rl.training import fit_llmd

    other = fit_llmd(
        policy,
        frames["observation"],
        meta["fingerprint"],
        pixels=frames["pixels"],
        noise_seed=policy.noise_seed + 1,
    )
    assert other.noise_seed == policy.noise_seed + 1 and other.num_samples == 32
    rollouts = tmp_path / "rollouts"
    cfg = CollectConfig(
        ckpt=out / "policies" / "PushCube" / "checkpoint",
        stats=stats,
        task="PushCube",
        episodes=1,
        out=rollouts,
        v_min=0.01,
    )
    collect_rollouts(cfg, progress=False)
    (episode,) = load_rollouts(rollouts)
    assert episode.steps["chunk"].shape == (12, 16, 4)  # 96 steps, R = 8
    llmd, acc = episode.steps["llmd"], episode.steps["acc"]
    assert torch.isfinite(llmd).all() and (llmd > 0).all() and torch.isfinite(acc).all()
