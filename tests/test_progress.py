"""Progress off a terminal: log lines, no carriage returns; nothing when quiet."""

from __future__ import annotations

import subprocess
import sys

import pytest

from vlafail_rl._progress import progress, progress_mode, set_progress_mode


def test_modes_and_bad_mode():
    set_progress_mode("log")
    try:
        assert progress_mode() == "log"
        bar = progress(range(3), desc="x")
        assert list(bar) == [0, 1, 2] and bar.n == 3
    finally:
        set_progress_mode("auto")
    with pytest.raises(ValueError, match="one of"):
        set_progress_mode("loud")


def test_a_piped_cli_run_logs_lines_without_carriage_returns(tmp_path):
    args = [
        sys.executable, "-m", "vlafail_rl.cli.main", "synthetic-demo", "--train-samples", "3000",
        "--calibration-episodes", "30", "--test-episodes", "40", "--out-dir", str(tmp_path),
    ]  # fmt: skip
    # bytes, not text: text mode would turn a bar's carriage returns into newlines
    piped = subprocess.run(args, capture_output=True, check=True)
    assert b"\r" not in piped.stderr and b"\r" not in piped.stdout
    assert b"vlafail_rl.progress: fit LLMD: 12/12 batch" in piped.stderr  # the closing line
    quiet = subprocess.run([*args, "--quiet"], capture_output=True, check=True)
    assert b"progress" not in quiet.stderr and b"INFO" not in quiet.stderr
    assert b"AUCPR" in quiet.stdout  # the result itself is still printed
    bars = subprocess.run([*args, "--progress"], capture_output=True, check=True)
    assert b"\r" in bars.stderr  # --progress forces the bar even into a pipe


@pytest.mark.parametrize("mode", ["log", "bar"])
def test_a_resumed_run_counts_what_is_already_done(mode, caplog):
    # `initial` was accepted and dropped once: a resumed demo run logged "33/400" with 233 stored
    set_progress_mode(mode)
    try:
        with caplog.at_level("INFO", logger="vlafail_rl.progress"):
            bar = progress(total=10, initial=6, desc="demos X", unit="demo")
            for _ in range(4):
                bar.update(1)
            assert bar.n == 10
            bar.close()
    finally:
        set_progress_mode("auto")
    if mode == "log":
        assert "demos X: 10/10 demo" in caplog.text
