"""The stage cache: skip on unchanged inputs, recompute on changed ones, resume interrupted;
never delete what it did not write, never read a result from the wrong place."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from vlafail_rl._io import LOCK_NAME, OutputBusyError
from vlafail_rl.pipeline import PipelineConfig, run_pipeline
from vlafail_rl.pipeline.cache import StageCache, digest, file_digest, stage_result
from vlafail_rl.pipeline.run import load_task_results, report_from_cache


def _chained(stage_dir: Path) -> str:
    """The key later stages read, from the definition: the digest of the inputs' digest and
    of every file the stage wrote (name -> sha256)."""
    doc = json.loads((stage_dir / "stage.json").read_text())
    files = {
        rel: file_digest(stage_dir / rel) for rel in doc["files"] if (stage_dir / rel).is_file()
    }
    assert doc["output_files"] == files and doc["outputs"] == digest(files)
    return digest({"inputs": doc["key"], "outputs": doc["outputs"]})


def _chain(cache: StageCache, payload: bytes) -> list[dict]:
    """Three stages, each reading the one before by its key: a writes ``payload``."""
    a = cache.run("a", {"x": 1}, lambda d: (d / "a.bin").write_bytes(payload) and {})
    b = cache.run("b", {"a": a["key"]}, lambda d: (d / "b.txt").write_text(a["key"]) and {})
    c = cache.run("c", {"b": b["key"]}, lambda d: (d / "c.txt").write_text(b["key"]) and {})
    return [a, b, c]


def test_a_recomputed_stage_with_other_bytes_reruns_everything_downstream(tmp_path):
    """The failure prevented: a killed pipeline reran a scores stage (other bytes), and the
    evaluate and report stages after it stayed cached, describing scores no longer on disk."""
    cache = StageCache(tmp_path)
    _chain(cache, b"scores v1")
    marker = tmp_path / "a" / "stage.json"
    doc = json.loads(marker.read_text())
    marker.write_text(json.dumps({**doc, "done": False}))  # as if killed while rerunning
    _chain(cache, b"scores v2")
    assert cache.events[3:] == [("a", "ran"), ("b", "ran"), ("c", "ran")]
    assert (tmp_path / "c" / "c.txt").read_text() == _chained(tmp_path / "b")
    # recomputed with the same bytes: nothing after it reruns
    marker.write_text(json.dumps({**json.loads(marker.read_text()), "done": False}))
    _chain(cache, b"scores v2")
    assert cache.events[6:] == [("a", "ran"), ("b", "skipped"), ("c", "skipped")]


def test_a_stage_whose_files_changed_after_it_finished_reruns_in_place(tmp_path, caplog):
    cache = StageCache(tmp_path)
    _chain(cache, b"v1")
    (tmp_path / "a" / "a.bin").write_bytes(b"edited by hand")
    (tmp_path / "a" / "user-notes.txt").write_text("not the stage's")
    _chain(cache, b"v1")
    assert cache.events[3:] == [("a", "ran"), ("b", "skipped"), ("c", "skipped")]
    assert "changed or went missing" in caplog.text
    assert (tmp_path / "a" / "a.bin").read_bytes() == b"v1"
    assert (tmp_path / "a" / "user-notes.txt").exists()
    (tmp_path / "a" / "a.bin").unlink()  # lost: the stage reruns and writes it again
    _chain(cache, b"v1")
    assert cache.events[6:] == [("a", "ran"), ("b", "skipped"), ("c", "skipped")]


def test_unchanged_inputs_skip_and_changed_inputs_recompute(tmp_path):
    calls = []

    def fn(d):
        calls.append(d)
        (d / "out.txt").write_text("x")
        if len(calls) == 1:
            (d / "sub").mkdir()
            (d / "sub" / "first-only.txt").write_text("old")
        return {"n": len(calls)}

    cache = StageCache(tmp_path)
    first = cache.run("s", {"a": 1}, fn)
    assert first == {"n": 1, "key": _chained(tmp_path / "s")}
    mtime = (tmp_path / "s" / "out.txt").stat().st_mtime_ns
    assert cache.run("s", {"a": 1}, fn) == first
    assert len(calls) == 1 and (tmp_path / "s" / "out.txt").stat().st_mtime_ns == mtime
    # changed inputs remove the stage's own files, then recompute
    assert cache.run("s", {"a": 2}, fn)["n"] == 2
    assert not (tmp_path / "s" / "sub").exists()
    assert cache.events == [("s", "ran"), ("s", "skipped"), ("s", "ran")]
    doc = json.loads((tmp_path / "s" / "stage.json").read_text())
    assert doc["done"] and doc["key"] == digest({"a": 2}) and doc["inputs"] == {"a": 2}
    assert doc["files"] == ["out.txt"] and doc["preexisting"] == []


def test_stage_json_is_replaced_atomically_leaving_no_temporary(tmp_path):
    seen = {}

    def fn(d):
        seen["during"] = json.loads((d / "stage.json").read_text())
        return {}

    StageCache(tmp_path).run("s", {"a": 1}, fn)
    assert seen["during"]["done"] is False and seen["during"]["key"] == digest({"a": 1})
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == ["stage.json"]


def test_interrupted_stage_reruns_in_place_keeping_its_partial_output(tmp_path):
    cache = StageCache(tmp_path)

    def crash(d):
        (d / "part1").write_text("finished work")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cache.run("s", {"a": 1}, crash)
    seen = {}

    def resume(d):
        seen["kept"] = (d / "part1").read_text()
        return {}

    cache.run("s", {"a": 1}, resume)
    assert seen["kept"] == "finished work"
    # the partial output of the first try is the stage's own, not a pre-existing file
    doc = json.loads((tmp_path / "s" / "stage.json").read_text())
    assert doc["files"] == ["part1"] and doc["preexisting"] == []


def test_user_files_in_a_stage_folder_survive_an_inputs_change(tmp_path):
    d = tmp_path / "s"
    d.mkdir()
    (d / "before.txt").write_text("put there before the stage first ran")
    cache = StageCache(tmp_path)

    def fn(d):
        (d / "out").mkdir(exist_ok=True)
        (d / "out" / "result.txt").write_text("stage output")
        return {}

    cache.run("s", {"a": 1}, fn)
    (d / "notes.txt").write_text("added after the stage ran")
    (d / "out" / "mine.txt").write_text("a user file inside the stage's own folder")
    cache.run("s", {"a": 2}, lambda d: {})
    assert (d / "before.txt").read_text() == "put there before the stage first ran"
    assert (d / "notes.txt").read_text() == "added after the stage ran"
    assert (d / "out" / "mine.txt").is_file() and not (d / "out" / "result.txt").exists()


def test_interrupted_stage_with_changed_inputs_removes_only_what_it_wrote(tmp_path):
    d = tmp_path / "s"
    d.mkdir()
    (d / "user.txt").write_text("keep me")
    cache = StageCache(tmp_path)

    def crash(d):
        (d / "partial.txt").write_text("half done")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cache.run("s", {"a": 1}, crash)
    cache.run("s", {"a": 2}, lambda d: {})
    assert sorted(p.name for p in d.iterdir()) == ["stage.json", "user.txt"]


@pytest.mark.parametrize(
    "text",
    ['{"key": "abc", "done": tr', "[1, 2]", '{"key": 3, "done": true}', "\udcff"],
    ids=["truncated", "not-an-object", "wrong-types", "not-utf8"],
)
def test_garbled_stage_json_raises_naming_the_file_and_deletes_nothing(tmp_path, text):
    d = tmp_path / "s"
    d.mkdir()
    (d / "data.bin").write_bytes(b"precious")
    marker = d / "stage.json"
    marker.write_bytes(text.encode("utf-8", "surrogateescape"))
    calls = []
    with pytest.raises(ValueError, match="delete the folder") as err:
        StageCache(tmp_path).run("s", {"a": 1}, lambda d: calls.append(d) or {})
    assert str(marker) in str(err.value) and "nothing was deleted" in str(err.value)
    assert calls == [] and (d / "data.bin").read_bytes() == b"precious"
    with pytest.raises(ValueError, match=r"stage\.json"):
        stage_result(d)


def test_a_record_without_file_list_is_not_cleared_on_changed_inputs(tmp_path):
    d = tmp_path / "s"
    d.mkdir()
    (d / "stage.json").write_text(json.dumps({"key": "old", "done": True, "result": {}}))
    (d / "ckpt").write_text("from an older vlafail")
    with pytest.raises(ValueError, match="older vlafail"):
        StageCache(tmp_path).run("s", {"a": 1}, lambda d: {})
    assert (d / "ckpt").is_file()


def _write_run(root: Path) -> dict:
    def train(d):
        (d / "checkpoint").mkdir()
        (d / "checkpoint" / "w.bin").write_text("trained")
        return {"checkpoint": str(d / "checkpoint"), "nested": [{"p": d / "checkpoint"}]}

    def rollouts(d):
        (d / "episodes").mkdir()
        return {"path": str(d), "suite": "id"}

    cache = StageCache(root)
    return {"train": cache.run("train", {"a": 1}, train), "roll": cache.run("r", {}, rollouts)}


def test_moved_run_folder_is_read_at_its_new_place_not_the_old_one(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first = _write_run(Path("run/PushCube"))
    assert first["train"]["checkpoint"] == "run/PushCube/train/checkpoint"
    assert first["train"]["nested"] == [{"p": "run/PushCube/train/checkpoint"}]
    doc = json.loads(Path("run/PushCube/train/stage.json").read_text())
    assert doc["result"]["checkpoint"] == "train/checkpoint"  # relative to the root
    shutil.move("run", "moved")
    Path("run/PushCube/train/checkpoint").mkdir(parents=True)  # a decoy at the old place
    cache = StageCache(Path("moved/PushCube"))
    train = cache.run("train", {"a": 1}, lambda d: pytest.fail("recomputed"))
    roll = cache.run("r", {}, lambda d: pytest.fail("recomputed"))
    assert cache.events == [("train", "skipped"), ("r", "skipped")]
    assert train["checkpoint"] == "moved/PushCube/train/checkpoint"
    assert train["nested"] == [{"p": "moved/PushCube/train/checkpoint"}]
    assert Path(train["checkpoint"], "w.bin").read_text() == "trained"
    assert roll == {
        "path": "moved/PushCube/r",
        "suite": "id",
        "key": _chained(Path("moved/PushCube/r")),
    }
    assert stage_result(Path("moved/PushCube/train"))["checkpoint"] == train["checkpoint"]


def test_paths_outside_the_run_folder_are_stored_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("data").mkdir()
    out = StageCache(Path("run")).run(
        "demos", {}, lambda d: {"path": Path("data"), "name": "data-set"}
    )
    assert out["path"] == str(tmp_path.resolve() / "data") and out["name"] == "data-set"


def test_moved_run_folder_gives_task_results_at_the_new_place(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cache = StageCache(Path("run/PushCube"))

    def file_stage(name):
        def make(d):
            (d / name).write_text(name)
            return {"path": str(d / name)}

        return make

    for stage in ("train", "thresholds", "scores-seed0", "evaluate"):
        cache.run(stage, {}, file_stage(stage))
    cache.run("rollouts-test-id", {}, lambda d: {"path": str(d), "suite": "id"})
    # the R ablation's own test rollouts and results (R = 12 sorts after R = 4 as a number)
    cache.run("rollouts-test-id-R4", {}, lambda d: {"path": str(d), "suite": "id"})
    for r in (12, 4):
        cache.run(f"ablation-R{r}", {}, file_stage(f"ablation-R{r}"))
    cache.run("acc-vmin", {}, lambda d: {"v_min": 0.01, "rule": "demos"})
    shutil.move("run", "elsewhere")
    for stage in ("thresholds", "evaluate"):  # decoys at the old place
        Path("run/PushCube", stage).mkdir(parents=True)
        Path("run/PushCube", stage, stage).write_text("decoy")
    got = load_task_results(Path("elsewhere"), "PushCube")
    assert got["metrics"]["path"] == "elsewhere/PushCube/evaluate/evaluate"
    assert Path(got["thresholds"]["path"]).read_text() == "thresholds"
    assert [t["path"] for t in got["tests"]] == ["elsewhere/PushCube/rollouts-test-id"]
    assert got["scores"][0]["path"] == "elsewhere/PushCube/scores-seed0/scores-seed0"
    assert list(got["executed_ablation"]) == ["4", "12"]  # what run_task returns, rebuilt
    assert Path(got["executed_ablation"]["4"]["path"]).read_text() == "ablation-R4"
    assert got["acc_vmin"]["v_min"] == 0.01


_HOLD = (
    "import sys, time\n"
    "from vlafail_rl._io import OutputLock\n"
    "OutputLock(sys.argv[1], 'holder').acquire()\n"
    "print('held', flush=True)\n"
    "time.sleep(120)\n"
)


def test_a_second_pipeline_on_the_same_run_folder_fails_while_the_first_runs(tmp_path):
    run_dir = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(run_dir)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        cfg = PipelineConfig(tasks=("PushCube",), run_dir=run_dir, wandb_mode="disabled")
        with pytest.raises(OutputBusyError, match=f"pid {holder.pid}"):
            run_pipeline(cfg)
        with pytest.raises(OutputBusyError, match="one writer per folder"):
            report_from_cache(run_dir, ("PushCube",))
        assert sorted(p.name for p in run_dir.iterdir()) == [LOCK_NAME]  # nothing written
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    # the holder is gone: its lock is taken over, and the run folder is read
    with pytest.raises(FileNotFoundError, match="no finished task"):
        report_from_cache(run_dir, ("PushCube",))
    assert not (run_dir / LOCK_NAME).exists()


def test_run_dir_that_is_an_existing_file_is_refused_before_any_work(tmp_path):
    path = tmp_path / "run"
    path.write_text("not a folder")
    for run_dir in (path, path / "below"):
        cfg = PipelineConfig(tasks=("PushCube",), run_dir=run_dir, wandb_mode="disabled")
        with pytest.raises(ValueError, match=r"--run-dir .* is an existing file"):
            run_pipeline(cfg)
        with pytest.raises(ValueError, match=r"--run-dir .* is an existing file"):
            report_from_cache(run_dir, ("PushCube",))
    assert path.read_text() == "not a folder" and sorted(tmp_path.iterdir()) == [path]


def test_digests_are_stable_and_content_based(tmp_path):
    assert digest({"b": 1, "a": [1, 2]}) == digest({"a": [1, 2], "b": 1})
    assert digest({"a": 1}) != digest({"a": 2})
    p = tmp_path / "f"
    p.write_bytes(b"abc")
    first = file_digest(p)
    p.write_bytes(b"abd")
    assert file_digest(p) != first


def test_stages_run_together_compute_only_the_uncached_ones_in_one_call(tmp_path):
    cache = StageCache(tmp_path)
    cache.run("b", {"x": 2}, lambda d: ((d / "out.txt").write_text("b"), {"v": "b"})[1])
    calls = []

    def fn(dirs):
        calls.append([d.name for d in dirs])
        for d in dirs:
            (d / "out.txt").write_text(d.name)
        return [{"v": d.name} for d in dirs]

    stages = [("a", {"x": 1}), ("b", {"x": 2}), ("c", {"x": 3})]
    results = cache.run_together(stages, fn, weights=[3, 100, 1])
    assert calls == [["a", "c"]]  # b was cached
    assert [r["v"] for r in results] == ["a", "b", "c"]
    docs = {n: json.loads((tmp_path / n / "stage.json").read_text()) for n in "ac"}
    assert docs["a"]["together"] == docs["c"]["together"] == ["a", "c"]
    total = docs["a"]["together_seconds"]
    # each stage's share of the call's time, by weight (b's weight is not in the call)
    assert docs["a"]["seconds"] == pytest.approx(0.75 * total)
    assert docs["c"]["seconds"] == pytest.approx(0.25 * total)
    # each is cached on its own, with its own key, as run() caches it
    assert cache.run("a", {"x": 1}, lambda d: {"v": "never"})["v"] == "a"
    again = cache.run_together(stages, fn)
    assert calls == [["a", "c"]] and [r["key"] for r in again] == [r["key"] for r in results]
    with pytest.raises(ValueError, match="2 stages computed together gave 1 results"):
        cache.run_together([("d", {}), ("e", {})], lambda dirs: [{}])
