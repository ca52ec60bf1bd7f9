"""The stage cache: skip on unchanged inputs, recompute on changed ones, resume interrupted."""

from __future__ import annotations

import json

import pytest

from vlafail_rl.pipeline.cache import StageCache, digest, file_digest


def test_unchanged_inputs_skip_and_changed_inputs_recompute(tmp_path):
    calls = []

    def fn(d):
        calls.append(d)
        (d / "out.txt").write_text("x")
        return {"n": len(calls)}

    cache = StageCache(tmp_path)
    assert cache.run("s", {"a": 1}, fn) == {"n": 1, "key": digest({"a": 1})}
    mtime = (tmp_path / "s" / "out.txt").stat().st_mtime_ns
    assert cache.run("s", {"a": 1}, fn) == {"n": 1, "key": digest({"a": 1})}
    assert len(calls) == 1 and (tmp_path / "s" / "out.txt").stat().st_mtime_ns == mtime
    # changed inputs clear the stage directory, then recompute
    (tmp_path / "s" / "stale.txt").write_text("old")
    assert cache.run("s", {"a": 2}, fn)["n"] == 2
    assert not (tmp_path / "s" / "stale.txt").exists()
    assert cache.events == [("s", "ran"), ("s", "skipped"), ("s", "ran")]
    doc = json.loads((tmp_path / "s" / "stage.json").read_text())
    assert doc["done"] and doc["key"] == digest({"a": 2}) and doc["inputs"] == {"a": 2}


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


def test_digests_are_stable_and_content_based(tmp_path):
    assert digest({"b": 1, "a": [1, 2]}) == digest({"a": [1, 2], "b": 1})
    assert digest({"a": 1}) != digest({"a": 2})
    p = tmp_path / "f"
    p.write_bytes(b"abc")
    first = file_digest(p)
    p.write_bytes(b"abd")
    assert file_digest(p) != first
