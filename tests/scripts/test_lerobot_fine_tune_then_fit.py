"""scripts/lerobot_fine_tune_then_fit.py's own logic (the LeRobot run itself is
tests/policies/test_lerobot_env.py): a rerun without evaluation keeps the ID success measured
on the same training, and only on the same one."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _script(monkeypatch):
    spec = importlib.util.spec_from_file_location(
        "lerobot_ftf_script", ROOT / "scripts" / "lerobot_fine_tune_then_fit.py"
    )
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)
    spec.loader.exec_module(module)
    return module


def test_a_rerun_without_evaluation_keeps_the_measured_success(monkeypatch, tmp_path):
    script = _script(monkeypatch)
    path = tmp_path / "summary.json"
    now = {"checkpoint": "/runs/x/lerobot", "train_seconds": 1357.0}
    assert script.measured_before(path, now) == now  # nothing measured yet
    path.write_text(json.dumps({**now, "id_success": 0.25, "eval_episodes": 20}))
    assert script.measured_before(path, now) == {**now, "id_success": 0.25, "eval_episodes": 20}
    retrained = {**now, "train_seconds": 1400.0}  # another training: its success is unknown
    assert script.measured_before(path, retrained) == retrained
    elsewhere = {**now, "checkpoint": "/runs/y/lerobot"}
    assert script.measured_before(path, elsewhere) == elsewhere
