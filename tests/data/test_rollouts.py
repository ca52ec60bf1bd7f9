"""Scored collection with TorchRL collectors: stored episodes, resume after a kill, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from vlafail_rl.cli.collect import Calibrate
from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts, episode_seed, load_rollouts
from vlafail_rl.detectors import LLMDStatistics, acc_scores

pytestmark = pytest.mark.slow


def test_collect_stores_complete_scored_episodes(ckpt, tmp_path):
    path, stats = ckpt
    cfg = CollectConfig(ckpt=path, stats=stats, episodes=3, workers=2, out=tmp_path / "r")
    collect_rollouts(cfg, progress=False)
    episodes = load_rollouts(tmp_path / "r")
    assert [e.index for e in episodes][:3] == [0, 1, 2]
    for e in episodes:
        assert e.seed == episode_seed(0, e.index)
        assert e.steps["llmd"].shape == (12, 1) and e.steps["chunk"].shape == (12, 16, 4)
        # the stored online ACC equals the offline function on the stored chunk positions
        offline = acc_scores(e.steps["chunk_ee_pos"].double(), executed=8).float()
        torch.testing.assert_close(e.steps["acc"].squeeze(-1), offline, rtol=1e-4, atol=1e-6)
    # Calibration uses only successful episodes: with some it writes thresholds for LLMD and
    # ACC; with none (the untrained policy here may never succeed) it refuses, saying why.
    calibrate_cmd = Calibrate(rollouts=tmp_path / "r", cp_alpha=0.5)
    if any(e.success for e in episodes):
        doc = json.loads(calibrate_cmd.run().read_text())
        assert doc["detectors"].keys() == {"llmd", "acc"}
        assert doc["n"] == sum(e.success for e in episodes)
    else:
        with pytest.raises(ValueError, match="0 successful episode"):
            calibrate_cmd.run()


def test_same_episodes_whatever_the_worker_count(ckpt, tmp_path):
    path, stats = ckpt
    one = CollectConfig(ckpt=path, stats=stats, episodes=2, workers=1, out=tmp_path / "one")
    two = CollectConfig(ckpt=path, stats=stats, episodes=2, workers=2, out=tmp_path / "two")
    collect_rollouts(one, progress=False)
    collect_rollouts(two, progress=False)
    a, b = load_rollouts(tmp_path / "one"), load_rollouts(tmp_path / "two")
    for x, y in zip(a, b, strict=True):  # every stored tensor, bit for bit
        assert x.seed == y.seed and x.steps.keys() == y.steps.keys()
        for key in x.steps:
            assert torch.equal(x.steps[key], y.steps[key]), (x.index, key)


def test_killed_collection_resumes_without_loss_or_duplicates(ckpt, tmp_path):
    path, stats = ckpt
    out = tmp_path / "k"
    cmd = [
        sys.executable,
        "-m",
        "vlafail_rl.cli.main",
        "collect",
        "--ckpt",
        str(path),
        "--stats",
        str(stats),
        "--episodes",
        "4",
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.time() + 180
    while time.time() < deadline and len(list((out / "episodes").glob("*.safetensors"))) < 2:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    first = {p.name: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.safetensors")}
    assert 2 <= len(first) < 4
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    after = {p.name: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.safetensors")}
    assert all(after[n] == t for n, t in first.items())  # finished episodes untouched
    episodes = load_rollouts(out)
    assert [e.index for e in episodes] == list(range(4))
    assert len({e.seed for e in episodes}) == 4
    # Bit for bit what an uninterrupted run gives, although the resumed episodes ran in
    # another order after other episodes in their worker (resets depend on nothing before).
    whole = tmp_path / "whole"
    collect_rollouts(CollectConfig(ckpt=path, stats=stats, episodes=4, out=whole), progress=False)
    for a, b in zip(episodes, load_rollouts(whole), strict=True):
        assert a.seed == b.seed and a.success == b.success
        assert a.steps.keys() == b.steps.keys()
        for key in a.steps:
            assert torch.equal(a.steps[key], b.steps[key]), (a.index, key)


def test_resume_with_padding_keeps_exactly_the_requested_episodes(ckpt, tmp_path):
    path, stats = ckpt
    out = tmp_path / "r"
    cfg = CollectConfig(ckpt=path, stats=stats, episodes=2, workers=2, out=out)
    collect_rollouts(cfg, progress=False)
    (out / "episodes" / "ep_abc.safetensors").write_bytes(b"stray file")  # ignored, not counted
    collect_rollouts(
        CollectConfig(ckpt=path, stats=stats, episodes=5, workers=2, out=out), progress=False
    )  # 3 to do on 2 workers: one padded slot, not stored
    assert [e.index for e in load_rollouts(out)] == [0, 1, 2, 3, 4]


def test_resume_with_other_acc_settings_or_thresholds_is_refused(ckpt, tmp_path):
    path, stats = ckpt
    out = tmp_path / "r"
    collect_rollouts(CollectConfig(ckpt=path, stats=stats, episodes=1, out=out), progress=False)
    before = (out / "episodes" / "ep_000000.safetensors").read_bytes()
    with pytest.raises(ValueError, match=r"acc=.*\(now .*0\.02"):
        collect_rollouts(
            CollectConfig(ckpt=path, stats=stats, episodes=2, out=out, v_min=0.02),
            progress=False,
        )
    with pytest.raises(ValueError, match="base_seed='0' \\(now '3'\\)"):
        collect_rollouts(
            CollectConfig(ckpt=path, stats=stats, episodes=2, out=out, seed=3), progress=False
        )
    assert (out / "episodes" / "ep_000000.safetensors").read_bytes() == before
    assert len(load_rollouts(out)) == 1


def test_bad_inputs_are_clear_errors_and_leave_data_untouched(ckpt, tmp_path):
    path, stats = ckpt
    other = LLMDStatistics.fit([torch.randn(64, 16, 32)], checkpoint_fingerprint="someone-else")
    other.save(tmp_path / "other.safetensors")
    with pytest.raises(ValueError, match="fitted for checkpoint 'someone-else'"):
        collect_rollouts(
            CollectConfig(
                ckpt=path, stats=tmp_path / "other.safetensors", episodes=1, out=tmp_path / "x"
            ),
            progress=False,
        )
    out = tmp_path / "r"
    collect_rollouts(CollectConfig(ckpt=path, stats=stats, episodes=1, out=out), progress=False)
    with pytest.raises(
        ValueError, match=r"other settings \(ep_000000.*suite='id' \(now 'layout'\)"
    ):
        collect_rollouts(
            CollectConfig(ckpt=path, stats=stats, suite="layout", episodes=1, out=out),
            progress=False,
        )
    bad = out / "episodes" / "ep_000007.safetensors"
    good_bytes = (out / "episodes" / "ep_000000.safetensors").read_bytes()
    bad.write_bytes(good_bytes[:50])
    with pytest.raises(ValueError, match=r"ep_000007\.safetensors is corrupt or truncated"):
        load_rollouts(out)
    assert (out / "episodes" / "ep_000000.safetensors").read_bytes() == good_bytes
    with pytest.raises(ValueError, match="in-distribution"):
        collect_rollouts(
            CollectConfig(ckpt=path, stats=stats, suite="layout", episodes=1, out=tmp_path / "l"),
            progress=False,
        )
        Calibrate(rollouts=tmp_path / "l").run()


def test_replay_scoring_adds_baselines_equal_to_direct_calls(ckpt, tmp_path):
    from vlafail_rl.cli.main import main
    from vlafail_rl.data.replay import replay_scores, score_rollouts
    from vlafail_rl.detectors import ace_cell_size
    from vlafail_rl.policies import load_policy

    path, stats = ckpt
    out = tmp_path / "r"
    collect_rollouts(CollectConfig(ckpt=path, stats=stats, episodes=2, out=out), progress=False)
    before = load_rollouts(out)
    # ACE's cell size normally comes from successful calibration episodes; the untrained
    # policy here has none, so the test passes one explicitly.
    cell = ace_cell_size(torch.cat([e.steps["chunk"].reshape(-1, 4) for e in before]), 0.1)
    assert score_rollouts(out, path, samples=4, cell_size=cell, progress=False) == 2
    after = load_rollouts(out)
    policy, _ = load_policy(path)
    for b, a in zip(before, after, strict=True):
        direct = replay_scores(policy, b, ("ace", "stac", "diff"), 4, cell, seed=b.index)
        for k in ("ace", "stac", "diff"):
            torch.testing.assert_close(a.steps[k], direct[k])
            assert a.steps[k].shape == (12, 1)
        torch.testing.assert_close(a.steps["llmd"], b.steps["llmd"])  # existing data kept
    assert (
        main(
            [
                "score",
                "--rollouts",
                str(out),
                "--ckpt",
                str(path),
                "--detectors",
                "stac,diff",
                "--samples",
                "4",
            ]
        )
        == 0
    )
    assert "stac" in load_rollouts(out)[0].steps
    assert main(["score", "--rollouts", str(out), "--ckpt", str(path), "--detectors", "magic"]) == 2
    assert main(["score", "--rollouts", str(out), "--ckpt", str(path), "--detectors", "ace"]) == 2


def _bound_thresholds(out, tmp_path):
    """Thresholds as `vlafail calibrate` writes them, from a collection's own episodes (the
    tiny untrained policy never succeeds, so all of them stand in for successes)."""
    import dataclasses

    from vlafail_rl.calibration import calibrate
    from vlafail_rl.data.rollouts import threshold_binding

    episodes = load_rollouts(out)
    scores = {k: [e.steps[k].reshape(-1) for e in episodes] for k in ("llmd", "acc")}
    ts = dataclasses.replace(
        calibrate(scores, alpha=0.5), bound_to=threshold_binding(episodes[0].meta)
    )
    return ts.save(tmp_path / "thresholds.json")


def test_collection_with_thresholds_runs_acc_as_calibrated_and_refuses_another_sampling(
    ckpt, tmp_path
):
    """The failures prevented: thresholds calibrated with the demonstrations' v_min needed
    `--v-min 0.010960051324` to be accepted, and thresholds of fixed-noise rollouts were
    accepted for a fresh-noise collection (FAIL then alarmed on 5 of 16 successes, not 3)."""
    path, stats = ckpt
    calib = collect_rollouts(
        CollectConfig(ckpt=path, stats=stats, episodes=2, out=tmp_path / "c", v_min=0.01096),
        progress=False,
    )
    thresholds = _bound_thresholds(calib, tmp_path)
    test = collect_rollouts(
        CollectConfig(
            ckpt=path, stats=stats, episodes=1, out=tmp_path / "t", seed=4, thresholds=thresholds
        ),
        progress=False,
    )
    (episode,) = load_rollouts(test)
    assert json.loads(episode.meta["acc"])["v_min"] == 0.01096
    offline = acc_scores(episode.steps["chunk_ee_pos"].double(), executed=8, v_min=0.01096)
    torch.testing.assert_close(
        episode.steps["acc"].squeeze(-1), offline.float(), rtol=1e-4, atol=1e-6
    )
    for change, match in (
        ({"noise": "parallel"}, "noise='fixed', not 'parallel'"),
        ({"protocol": "end-on-success"}, "protocol='fixed-horizon', not 'end-on-success'"),
        ({"v_min": 0.001}, "v_min"),
    ):
        cfg = CollectConfig(
            ckpt=path, stats=stats, episodes=1, out=tmp_path / "x", thresholds=thresholds, **change
        )
        with pytest.raises(ValueError, match=match):
            collect_rollouts(cfg, progress=False)


def test_collection_without_thresholds_takes_v_min_from_the_demonstrations(ckpt, tmp_path):
    """One default for ACC's v_min: the demonstration rule wherever demonstrations exist."""
    import numpy as np
    from test_untrusted_datasets import _dataset  # tests/data is on sys.path (rootdir-less)

    from vlafail_rl.data.demos import vmin_from_dataset

    path, stats = ckpt
    demos = _dataset(tmp_path / "demos")
    ee = np.memmap(demos / "data" / "ee_pos.memmap", dtype=np.float32, mode="r+")
    ee[:] = np.arange(ee.size, dtype=np.float32) * 1e-3  # every demo moves
    ee.flush()
    del ee
    rule = vmin_from_dataset(demos, 16, 8)
    out = collect_rollouts(
        CollectConfig(ckpt=path, stats=stats, episodes=1, out=tmp_path / "r", demos=demos),
        progress=False,
    )
    assert json.loads(load_rollouts(out)[0].meta["acc"])["v_min"] == rule


def test_a_second_spelling_of_an_episode_index_is_ignored_not_shadowing(ckpt, tmp_path, caplog):
    """The failure prevented: ep_0000001.safetensors silently shadowed ep_000001.safetensors."""
    import shutil

    from vlafail_rl.data.rollouts import episode_files, load_episode

    path, stats = ckpt
    out = collect_rollouts(
        CollectConfig(ckpt=path, stats=stats, episodes=2, out=tmp_path / "r"), progress=False
    )
    shutil.copy(
        out / "episodes" / "ep_000000.safetensors", out / "episodes" / "ep_0000001.safetensors"
    )
    files = episode_files(out)
    assert {i: p.name for i, p in files.items()} == {
        0: "ep_000000.safetensors",
        1: "ep_000001.safetensors",
    }
    assert "ignoring" in caplog.text and "ep_0000001.safetensors" in caplog.text
    with pytest.raises(ValueError, match="not an episode file name"):
        load_episode(out / "episodes" / "ep_0000001.safetensors")
