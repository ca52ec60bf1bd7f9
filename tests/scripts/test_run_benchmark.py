"""scripts/run_benchmark.py and run_multitask.py: their presets (publishing is in
tests/report/test_publish.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "run_benchmark.py"


def test_run_multitask_starts_from_the_multitask_preset():
    import subprocess

    script = SCRIPT.with_name("run_multitask.py")
    out = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, check=True
    ).stdout
    flat = " ".join(out.replace("│", " ").split())  # the help box wraps lines
    assert "docs/results-multitask.md" in flat
    assert "(default: runs/pipeline/multitask)" in flat  # the preset's run folder
    assert "PickCube PushCube PullCube StackCube PlaceSphere" in flat


@pytest.mark.parametrize(("flag", "preset"), [("--rgb", "multitask-rgb"), ("--six", "multitask6")])
def test_run_multitask_variants_start_from_their_preset(flag, preset):
    import subprocess

    script = SCRIPT.with_name("run_multitask.py")
    out = subprocess.run(
        [sys.executable, str(script), flag, "--help"], capture_output=True, text=True, check=True
    ).stdout
    flat = " ".join(out.replace("│", " ").split())
    assert f"docs/results-{preset}.md" in flat
    assert f"(default: runs/pipeline/{preset})" in flat
    assert f"scripts/run_multitask.py {flag}" in flat  # the command the page names
