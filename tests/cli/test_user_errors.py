"""Bad files and arguments: one line naming the file or argument, no traceback, nothing lost.

Each test is named after a failure a user met. Checkpoints, statistics and episode files are
real files written by the package and then damaged the way a user's copy can be.
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from vlafail_rl.cli.main import main
from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts, load_rollouts
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.policies import Normalizer
from vlafail_rl.policies.checkpoint import checkpoint_fingerprint


def run_cli(capsys, *args: object) -> tuple[int, str]:
    """Exit code and stderr (unwrapped: tyro boxes the errors of argument validation)."""
    try:
        code = main([str(a) for a in args])
    except SystemExit as exit_info:  # tyro's own exit on an argument refused at parse time
        code = exit_info.code
    err = capsys.readouterr().err
    lines = (line.strip(" │╭╮╰╯─") for line in err.splitlines())
    return code, " ".join(lines)


@pytest.fixture
def copy_ckpt(ckpt, tmp_path):
    path, stats = ckpt
    shutil.copytree(path, tmp_path / "ckpt")
    return tmp_path / "ckpt", stats


def test_truncated_checkpoint_weights_name_the_file(copy_ckpt, tmp_path, capsys):
    path, stats = copy_ckpt
    weights = path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:300])
    code, err = run_cli(
        capsys, "collect", "--ckpt", path, "--stats", stats, "--out", tmp_path / "r"
    )
    assert code == 2 and "model.safetensors is corrupt or truncated" in err
    assert "Traceback" not in err
    code, err = run_cli(capsys, "fit-llmd", "--ckpt", path, "--data", tmp_path)
    assert code == 2 and "model.safetensors is corrupt or truncated" in err


def test_garbage_config_json_names_the_file(copy_ckpt, tmp_path, capsys):
    path, stats = copy_ckpt
    (path / "config.json").write_text("{garbage")
    code, err = run_cli(
        capsys, "collect", "--ckpt", path, "--stats", stats, "--out", tmp_path / "r"
    )
    assert code == 2 and "config.json is not valid JSON" in err and "Traceback" not in err


def test_missing_normaliser_key_names_the_file(copy_ckpt, capsys, tmp_path):
    path, stats = copy_ckpt
    norm = load_file(str(path / "normalizer.safetensors"))
    del norm["action_std"]
    save_file(norm, str(path / "normalizer.safetensors"))
    code, err = run_cli(
        capsys, "collect", "--ckpt", path, "--stats", stats, "--out", tmp_path / "r"
    )
    assert code == 2 and "normalizer.safetensors lacks the tensors ['action_std']" in err


def test_swapped_normaliser_changes_the_fingerprint_so_statistics_refuse_it(copy_ckpt, tmp_path):
    path, stats = copy_ckpt
    before = checkpoint_fingerprint(path)
    other = Normalizer.fit(torch.randn(64, 42) * 3, torch.randn(64, 4))
    other.save(path / "normalizer.safetensors")  # "from another run"
    assert checkpoint_fingerprint(path) != before
    with pytest.raises(ValueError, match="fitted for checkpoint"):
        collect_rollouts(CollectConfig(ckpt=path, stats=stats, out=tmp_path / "r"), False)
    assert not (tmp_path / "r" / "episodes").exists()


def test_statistics_of_another_noise_seed_or_with_nan_are_refused(ckpt, tmp_path):
    path, stats_path = ckpt
    stats = LLMDStatistics.load(stats_path)
    other_seed = LLMDStatistics(
        stats.mean,
        stats.covariance,
        stats.lam,
        True,
        stats.num_tokens,
        stats.num_samples,
        noise_seed=5,
        checkpoint_fingerprint=stats.checkpoint_fingerprint,
    )
    other_seed.save(tmp_path / "seed5.safetensors")
    with pytest.raises(ValueError, match="prior-noise seed 5, not 0"):
        collect_rollouts(
            CollectConfig(ckpt=path, stats=tmp_path / "seed5.safetensors", out=tmp_path / "r"),
            False,
        )
    tensors = load_file(str(stats_path))
    tensors["mean"][0, 0] = float("nan")
    from safetensors import safe_open

    with safe_open(str(stats_path), framework="pt") as fh:
        meta = fh.metadata()
    save_file(tensors, str(tmp_path / "nan.safetensors"), meta)
    with pytest.raises(ValueError, match=r"nan\.safetensors are invalid: the LLMD mean holds 1"):
        LLMDStatistics.load(tmp_path / "nan.safetensors")
    save_file(load_file(str(stats_path)), str(tmp_path / "lam.safetensors"), {**meta, "lam": "x"})
    with pytest.raises(ValueError, match=r"lam\.safetensors are invalid"):
        LLMDStatistics.load(tmp_path / "lam.safetensors")


def test_outputs_that_are_existing_files_are_refused_before_any_work(ckpt, tmp_path, capsys):
    path, stats = ckpt
    a_file = tmp_path / "a_file"
    a_file.write_text("keep me")
    code, err = run_cli(capsys, "collect", "--ckpt", path, "--stats", stats, "--out", a_file)
    assert code == 2 and "is an existing file" in err
    code, err = run_cli(capsys, "train", "--data", tmp_path, "--out", a_file)
    assert code == 2 and "is an existing file" in err
    code, err = run_cli(capsys, "fit-llmd", "--ckpt", path, "--data", tmp_path, "--out", tmp_path)
    assert code == 2 and "is an existing folder" in err
    assert a_file.read_text() == "keep me"
    assert not list(tmp_path.glob("*.tmp")) and not list(path.glob("*.tmp"))


def test_train_refuses_to_replace_its_own_init_checkpoint(ckpt, tmp_path, capsys):
    path, _ = ckpt
    code, err = run_cli(
        capsys, "train", "--data", tmp_path, "--init-from", path, "--out", path.parent
    )
    assert code == 2 and "lies inside --out" in err
    assert (path / "model.safetensors").is_file()


def test_zero_samples_and_zero_batch_size_are_clear_errors(ckpt, tmp_path, capsys):
    path, _ = ckpt
    code, err = run_cli(capsys, "score", "--rollouts", tmp_path, "--ckpt", path, "--samples", 0)
    assert code == 2 and "--samples must be >= 2 (the baselines compare samples), got 0" in err
    code, err = run_cli(capsys, "fit-llmd", "--ckpt", path, "--data", tmp_path, "--batch-size", 0)
    assert code == 2 and "batch_size must be >= 1, got 0" in err


def test_debug_flag_shows_the_traceback(ckpt, tmp_path):
    path, _ = ckpt
    with pytest.raises(FileNotFoundError, match="no demo dataset"):
        main(["fit-llmd", "--ckpt", str(path), "--data", str(tmp_path), "--debug"])


def test_evaluate_on_null_thresholds_is_a_clear_error(tmp_path, capsys):
    doc = {
        "failed": [False, True],
        "scores": {"llmd": [[1.0], [2.0]]},
        "thresholds": {"llmd": None},
    }
    (tmp_path / "s.json").write_text(json.dumps(doc))
    code, err = run_cli(capsys, "evaluate", "--scores", tmp_path / "s.json")
    assert code == 2 and "threshold of 'llmd' must be a finite number >= 0, got None" in err


@pytest.mark.slow
def test_episode_files_renamed_with_nan_or_stray_are_named(ckpt, tmp_path, capsys):
    path, stats = ckpt
    out = tmp_path / "r"
    collect_rollouts(CollectConfig(ckpt=path, stats=stats, episodes=2, out=out), False)
    episodes = out / "episodes"
    (episodes / "ep_abc.safetensors").write_bytes(b"stray")  # ignored: not an episode name
    assert [e.index for e in load_rollouts(out)] == [0, 1]
    shutil.copy(episodes / "ep_000000.safetensors", episodes / "ep_000005.safetensors")
    with pytest.raises(ValueError, match="records index 0, but its name says 5"):
        load_rollouts(out)
    (episodes / "ep_000005.safetensors").unlink()
    from safetensors import safe_open

    f = episodes / "ep_000001.safetensors"
    with safe_open(str(f), framework="pt") as fh:
        meta = fh.metadata()
    steps = load_file(str(f))
    steps["llmd"][3] = float("nan")
    save_file(steps, str(f), meta)
    code, err = run_cli(capsys, "calibrate", "--rollouts", out, "--alpha", "0.5")
    assert code == 2 and "ep_000001.safetensors: 'llmd' holds NaN" in err
    save_file(steps, str(f), {**meta, "success": "maybe"})
    with pytest.raises(ValueError, match=r"ep_000001\.safetensors has missing or malformed"):
        load_rollouts(out)


@pytest.mark.parametrize(
    ("args", "valid"),
    [
        (("pipeline", "quick", "--protocol", "until-done"), ("fixed-horizon", "end-on-success")),
        (("pipeline", "quick", "--acc.start", "one"), ("zero", "debiased")),
        (("pipeline", "quick", "--obs-mode", "depth"), ("state", "rgb", "rgb+state")),
        (("collect", "--ckpt", "c", "--stats", "s", "--protocol", "x"), ("end-on-success",)),
        (("collect", "--ckpt", "c", "--stats", "s", "--acc-start", "x"), ("debiased",)),
    ],
)
def test_unknown_protocol_ema_start_or_obs_mode_names_the_valid_values(capsys, args, valid):
    code, err = run_cli(capsys, *args)
    assert code == 2 and "Traceback" not in err
    for v in valid:
        assert v in err, (v, err)


def test_a_vmin_rule_that_finds_no_motion_says_so():
    from vlafail_rl.detectors import vmin_from_demos

    still = torch.zeros(2, 40, 3)
    with pytest.raises(ValueError, match="found no motion in the demonstrations"):
        vmin_from_demos(still, 16, 8)
