"""scripts/compare_runs.py on two small real folders: what it leaves out (times, cache keys,
paths) and what it catches (a tensor, a metadata string, a JSON value, a report line)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "compare_runs.py"


def _script():
    spec = importlib.util.spec_from_file_location("compare_runs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _run(root: Path, *, seconds: float, key: str) -> Path:
    (root / "T" / "rollouts" / "episodes").mkdir(parents=True)
    (root / "T" / "wandb").mkdir()
    (root / "T" / "wandb" / "run.wandb").write_bytes(str(seconds).encode())
    save_file(
        {"acc": torch.arange(6.0), "success": torch.tensor([True])},
        str(root / "T" / "rollouts" / "episodes" / "ep_000000.safetensors"),
        metadata={"acc": '{"v_min": 0.01}'},
    )
    stage = {
        "key": key,
        "inputs": {"v_min": key},
        "seconds": seconds,
        "result": {"path": str(root.resolve() / "T" / "rollouts"), "episodes": 1},
    }
    (root / "T" / "rollouts" / "stage.json").write_text(json.dumps(stage))
    (root / "report.md").write_text(
        f"| llmd | 0.25 |\nscores stage: {seconds:.1f} s\n## Stage wall times\n"
        f"| training | {seconds:.0f} |\n## Reproducibility\n- torch 2.13\n"
    )
    return root


def test_a_rerun_with_other_times_keys_and_paths_is_identical(tmp_path):
    mod = _script()
    a = _run(tmp_path / "a", seconds=1.5, key="k1")
    b = _run(tmp_path / "b", seconds=9.0, key="k2")
    result = mod.compare_runs(a, b)
    assert result.differences == []
    assert result.same["*.safetensors"] == 1 and result.same["*.md"] == 1
    assert result.same["stage records (stage.json)"] == 1
    assert mod.main([str(a), str(b)]) == 0
    strict = mod.compare_runs(a, b, strict=True)
    assert any(".seconds" in d for d in strict.differences)
    assert any(".key" in d for d in strict.differences)
    assert any("report.md" in d for d in strict.differences)


def test_every_changed_result_is_caught(tmp_path, capsys):
    mod = _script()
    a = _run(tmp_path / "a", seconds=1.0, key="k")
    b = _run(tmp_path / "b", seconds=1.0, key="k")
    ep = b / "T" / "rollouts" / "episodes" / "ep_000000.safetensors"
    save_file(
        {"acc": torch.arange(6.0) + 1e-7, "success": torch.tensor([True])},
        str(ep),
        metadata={"acc": '{"v_min": 0.02}'},
    )
    stage = json.loads((b / "T" / "rollouts" / "stage.json").read_text())
    stage["result"]["episodes"] = 2
    (b / "T" / "rollouts" / "stage.json").write_text(json.dumps(stage))
    (b / "report.md").write_text(
        "| llmd | 0.26 |\nscores stage: 1.0 s\n## Stage wall times\n| training | 1 |\n"
        "## Reproducibility\n- torch 2.14\n"
    )
    shutil.copy(ep, b / "T" / "extra.safetensors")
    assert mod.main([str(a), str(b)]) == 1
    out = capsys.readouterr().out
    assert "tensor 'acc' differs" in out and "metadata differs: acc" in out
    assert ".result.episodes: 1 vs 2" in out
    assert "'| llmd | 0.25 |' vs '| llmd | 0.26 |'" in out
    assert "'- torch 2.13' vs '- torch 2.14'" in out  # the section after the times is read
    assert "extra.safetensors: only in" in out
    assert "0 of 4 files identical" in out  # W&B's folder is never compared
