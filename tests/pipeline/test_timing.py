"""Stage wall times are read from the stage records that real :class:`StageCache` runs wrote."""

from __future__ import annotations

import json
import time

import pytest

from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.timing import (
    STAGE_GROUPS,
    stage_group,
    stage_seconds,
    stage_times_section,
)

# every stage folder a full-preset task writes, and the row it belongs to (spelled out by hand)
EXPECTED = {
    "demos": "demonstrations",
    "train": "training (or loading the checkpoint)",
    "llmd-seed0": "LLMD fits",
    "llmd-seed1": "LLMD fits",
    "llmd-global": "LLMD fits",
    "acc-vmin": "ACC v_min from the demos",
    "rollouts-calibration": "calibration rollouts",
    "rollouts-test-id": "test rollouts",
    "rollouts-test-action-noise": "test rollouts",
    "rollouts-calibration-R4": "executed-actions (R) ablation: its rollouts",
    "rollouts-test-heavy-R4": "executed-actions (R) ablation: its rollouts",
    "ablation-R4": "executed-actions (R) ablation: its rollouts",
    "scores-seed0": "scores: baseline replay",
    "scores-seed1": "scores: baseline replay",
    "thresholds": "thresholds + evaluate",
    "evaluate": "thresholds + evaluate",
}


def test_every_stage_of_a_task_has_its_row_and_other_folders_none():
    assert {n: stage_group(n) for n in EXPECTED} == EXPECTED
    assert set(EXPECTED.values()) == set(STAGE_GROUPS)
    assert stage_group("wandb") is None and stage_group("report") is None


def _run_stages(root, names, sleep=0.002):
    cache = StageCache(root)
    for i, name in enumerate(names):
        cache.run(name, {"i": i}, lambda d, i=i: (time.sleep(sleep * (i + 1)), {"i": i})[1])
    return cache


def test_stage_seconds_are_the_recorded_seconds_summed_per_row(tmp_path):
    task = tmp_path / "PushCube"
    _run_stages(task, list(EXPECTED))
    # an interrupted stage (not done) does not count; a foreign folder is ignored
    (task / "scores-seed2").mkdir()
    (task / "scores-seed2" / "stage.json").write_text(json.dumps({"key": "k", "done": False}))
    (task / "wandb").mkdir()
    got = stage_seconds(task)
    # brute force: open every record and add its seconds to the row named above
    want: dict[str, float] = {}
    for name, row in EXPECTED.items():
        rec = json.loads((task / name / "stage.json").read_text())
        assert rec["done"] and rec["seconds"] > 0
        want[row] = want.get(row, 0.0) + rec["seconds"]
    assert got.keys() == want.keys()
    for row in want:
        assert got[row] == pytest.approx(want[row], rel=1e-12)


def test_the_section_has_one_column_per_task_and_totals(tmp_path):
    _run_stages(tmp_path / "A", ["demos", "train", "scores-seed0"])
    _run_stages(tmp_path / "B", ["demos", "evaluate"])
    title, (note, table) = stage_times_section(tmp_path, ["A", "B", "missing"])
    assert title == "Stage wall times" and "stage.json" in note
    lines = table.splitlines()
    assert lines[0] == "| stage | A | B | all tasks |"
    rows = {line.split(" | ")[0].strip("| *"): line for line in lines[2:]}
    assert set(rows) == {
        "demonstrations",
        "training (or loading the checkpoint)",
        "scores: baseline replay",
        "thresholds + evaluate",
        "total",
    }
    assert rows["training (or loading the checkpoint)"].split(" | ")[2] == "-"  # B has none
    a, b = stage_seconds(tmp_path / "A"), stage_seconds(tmp_path / "B")
    cells = [c.strip("* |") for c in rows["total"].split(" | ")[1:]]
    assert cells == [
        f"{sum(a.values()):.0f}",
        f"{sum(b.values()):.0f}",
        f"{sum(a.values()) + sum(b.values()):.0f}",
    ]
    assert stage_times_section(tmp_path, ["missing"]) is None


def test_a_record_with_bad_seconds_names_the_file_and_the_value(tmp_path):
    _run_stages(tmp_path / "T", ["demos"])
    rec_path = tmp_path / "T" / "demos" / "stage.json"
    rec = json.loads(rec_path.read_text())
    rec["seconds"] = "slow"
    rec_path.write_text(json.dumps(rec))
    with pytest.raises(ValueError, match=r"demos/stage.json.*'slow'"):
        stage_seconds(tmp_path / "T")
