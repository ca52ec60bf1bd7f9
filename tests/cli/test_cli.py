"""The `vlafail` console script, run as a real subprocess and in-process."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from vlafail_rl.cli.main import main
from vlafail_rl.cli.synthetic_demo import SyntheticDemo
from vlafail_rl.data.synthetic import SyntheticConfig
from vlafail_rl.metrics import aucpdt, aucpr

VLAFAIL = [sys.executable, "-m", "vlafail_rl.cli.main"]


def test_help_lists_subcommands():
    out = subprocess.run([*VLAFAIL, "--help"], capture_output=True, text=True, check=True).stdout
    assert "synthetic-demo" in out and "evaluate" in out
    version = subprocess.run([*VLAFAIL, "--version"], capture_output=True, text=True, check=True)
    assert version.stdout.startswith("vlafail-rl ")


def test_synthetic_demo_end_to_end(tmp_path, capsys):
    rc = main(
        [
            "synthetic-demo",
            "--train-samples",
            "3000",
            "--calibration-episodes",
            "30",
            "--test-episodes",
            "80",
            "--out-dir",
            str(tmp_path),
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "| FAIL |" in out and "| LLMD |" in out and "| ACC |" in out
    result = json.loads((tmp_path / "metrics.json").read_text())
    assert (tmp_path / "metrics.md").read_text().startswith("| detector |")
    assert (tmp_path / "thresholds.json").is_file() and (
        tmp_path / "llmd_stats.safetensors"
    ).is_file()
    for name in ("acc", "llmd", "fail"):
        row = result["metrics"][name]
        assert 0.0 <= row["aucpr"] <= 1.0 and 0.0 <= row["aucpdt"] <= 1.0
    # The synthetic failures are built to be detectable: every detector beats chance.
    rate = result["failure_rate"]
    assert result["metrics"]["fail"]["aucpr"] > rate + 0.2
    assert result["metrics"]["fail"]["aucpdt"] < 1 - rate


def test_synthetic_demo_recomputes_its_metrics(tmp_path):
    demo = SyntheticDemo(
        world=SyntheticConfig(steps=12),
        train_samples=2000,
        calibration_episodes=20,
        test_episodes=40,
        out_dir=tmp_path,
    )
    result = demo.run()
    # Same inputs, same numbers: and the numbers are the metrics of the stored scores.
    again = demo.run()
    assert again["metrics"] == result["metrics"]
    assert math.isfinite(result["thresholds"]["acc"])


def test_evaluate_scores_file(tmp_path, capsys):
    scores = {"llmd": [[1.0, 5.0], [0.5, 0.4], [2.0]], "acc": [[0.1, 0.2], [0.0, 0.3], [0.9]]}
    failed = [True, False, True]
    path = tmp_path / "scores.json"
    path.write_text(
        json.dumps({"failed": failed, "scores": scores, "thresholds": {"llmd": 1.0, "acc": 0.5}})
    )
    out_json = tmp_path / "m.json"
    assert main(["evaluate", "--scores", str(path), "--output", str(out_json)]) == 0
    rows = json.loads(out_json.read_text())
    assert rows["llmd"]["aucpr"] == pytest.approx(aucpr(scores["llmd"], failed))
    assert rows["acc"]["aucpdt"] == pytest.approx(aucpdt(scores["acc"], failed))
    assert "fail" in rows and "| FAIL |" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{oops", "not valid JSON"),
        (json.dumps({"scores": {}}), "lacks the key 'failed'"),
        (
            json.dumps({"failed": [True, False], "scores": {"llmd": [[1.0], [float("nan")]]}}),
            "non-finite",
        ),
        (
            json.dumps({"failed": [True], "scores": {"llmd": [[1.0], [2.0]]}}),
            "1 labels but there are 2",
        ),
    ],
)
def test_evaluate_bad_input_is_a_clear_error(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    proc = subprocess.run(
        [*VLAFAIL, "evaluate", "--scores", str(path)], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr


def test_evaluate_missing_file(tmp_path):
    proc = subprocess.run(
        [*VLAFAIL, "evaluate", "--scores", str(Path(tmp_path) / "none.json")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "no scores file" in proc.stderr


def test_suites_lists_every_task_and_rejects_unknown_ones(capsys):
    assert main(["suites"]) == 0
    out = capsys.readouterr().out
    for task in (
        "PickCube",
        "StackCube",
        "PushCube",
        "PullCube",
        "LiftPegUpright",
        "PegInsertionSide",
        "PlaceSphere",
    ):
        assert task in out
    assert "latency" in out and "distractors" in out
    assert "lang-garbled    language" in out and "(instruction policies only)" in out
    assert main(["suites", "--task", "Juggle"]) == 2
    assert "valid tasks: PickCube" in capsys.readouterr().err


def test_renamed_flags_keep_working_with_a_deprecation_message(capsys):
    from vlafail_rl.cli.main import _renamed_flags

    args = _renamed_flags(
        ["pipeline", "quick", "--v-min", "0.02", "--arch.width=64", "--seed", "1"]
    )
    assert args == [
        "pipeline",
        "quick",
        "--acc.v-min",
        "0.02",
        "--train.arch.width=64",
        "--seed",
        "1",
    ]
    err = capsys.readouterr().err
    assert "--v-min is deprecated and will be removed in 0.3; use --acc.v-min" in err
    assert _renamed_flags(["train", "--ema", "0.9"]) == ["train", "--weight-ema", "0.9"]
    assert _renamed_flags(["collect", "--ema", "0.5"]) == ["collect", "--acc-ema", "0.5"]
    assert _renamed_flags(["evaluate", "--ema", "1"]) == ["evaluate", "--ema", "1"]  # untouched


def test_evaluate_refuses_a_file_over_its_size_bound_naming_it(tmp_path, capsys):
    """The failure prevented: a 200 MB junk file took about 680 MB of memory to refuse."""
    junk = tmp_path / "junk.json"
    junk.write_bytes(b"x" * 3_000_000)
    assert main(["evaluate", "--scores", str(junk), "--max-mb", "1"]) == 2
    assert f"{junk} is 3 MB, more than --max-mb 1" in capsys.readouterr().err
    assert main(["evaluate", "--scores", str(junk)]) == 2  # under the bound: refused at once
    assert f"{junk} is not a JSON object" in capsys.readouterr().err


def test_an_error_raised_after_ctrl_c_is_reported_as_the_interrupt(monkeypatch, capsys):
    """A native call that SIGINT cuts short can fail with another error (pybind11 raises a
    TypeError for the argument conversion it interrupted, seen in ManiSkill's IK): a real
    SIGINT is sent, the runner swallows the KeyboardInterrupt as that call does and raises the
    TypeError; the user still gets the one-line interrupt message and exit 130."""
    import os
    import signal

    import vlafail_rl.cli.main as cli_main

    def interrupted_native_call(cmd: object) -> None:
        try:
            os.kill(os.getpid(), signal.SIGINT)
        except KeyboardInterrupt:
            pass
        raise TypeError("compute_inverse_kinematics(): incompatible function arguments")

    monkeypatch.setattr(
        cli_main, "_RUNNERS", dict.fromkeys(cli_main._RUNNERS, interrupted_native_call)
    )
    code = main(["suites"])
    err = capsys.readouterr().err
    assert code == 130, err
    assert "Traceback" not in err and "TypeError" not in err
