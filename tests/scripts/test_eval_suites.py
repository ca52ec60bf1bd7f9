"""scripts/eval_suites.py: success per suite of a checkpoint, with the task's own success
conditions that its failed episodes met, as a user runs it (a subprocess, real rollouts)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "eval_suites.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300
    )


def test_chosen_suites_are_evaluated_with_the_conditions_their_failures_met(ckpt):
    path, _ = ckpt  # untrained: it fails PickCube
    done = _run("--ckpt", str(path), "--task", "PickCube", "--suites", "id", "heavy",
                "--episodes", "1", "--workers", "1")  # fmt: skip
    assert done.returncode == 0, done.stderr
    doc = json.loads((path / "suite_success.json").read_text())
    assert set(doc["success"]) == {"id", "heavy"} and doc["success"]["id"] == 0.0
    met = doc["failures_meeting"]["id"]
    assert set(met) == {"is_obj_placed", "is_robot_static", "is_grasped"}
    assert met["is_obj_placed"] == 0  # a failed PickCube episode never ends placed
    row = next(line for line in done.stdout.splitlines() if line.startswith("| id |"))
    assert "is_grasped" in row and "/1" in row
    assert "OOD mean" in done.stdout and doc["ood_mean"] == doc["success"]["heavy"]


def test_a_suite_the_task_does_not_have_is_refused_naming_it(ckpt):
    done = _run("--ckpt", str(ckpt[0]), "--task", "PickCube", "--suites", "id", "nope")
    assert done.returncode == 2 and "'nope'" in done.stderr and "PickCube" in done.stderr
