"""Stage caching: a stage reruns only when its inputs changed.

Each stage owns a directory holding ``stage.json``: the digest of the stage's inputs (its
config values and the keys of the stages it reads), whether it finished, and its result.
The result carries that digest as ``"key"``: downstream stages depend on an upstream stage's
*key* (its recipe), not on the bytes it wrote, so recomputing a stage whose float results
differ in the last bit (BLAS kernels are not bitwise reproducible across processes) does not
invalidate everything after it.
A stage whose digest matches and that finished is skipped; one that was interrupted with the
same inputs is rerun in place (collections and demo generation resume, so finished work is
kept); one whose inputs changed has its directory cleared first.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["StageCache", "digest", "file_digest"]

logger = logging.getLogger(__name__)


def digest(value: Any) -> str:
    """A stable digest of JSON-able inputs (paths and other objects by their ``str``)."""
    text = json.dumps(value, sort_keys=True, default=str, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def file_digest(path: str | Path) -> str:
    """sha256 (first 16 hex digits) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


@dataclass
class StageCache:
    """Runs named stages under ``root``, skipping those whose inputs are unchanged.

    Example:
        >>> import tempfile
        >>> cache = StageCache(Path(tempfile.mkdtemp()))
        >>> cache.run("square", {"x": 3}, lambda d: {"y": 9})["y"]
        9
        >>> cache.run("square", {"x": 3}, lambda d: {"y": -1})["y"]  # cached
        9
        >>> cache.events
        [('square', 'ran'), ('square', 'skipped')]
    """

    root: Path
    events: list[tuple[str, str]] = field(default_factory=list)

    def stage_dir(self, name: str) -> Path:
        return self.root / name

    def run(
        self, name: str, inputs: dict[str, Any], fn: Callable[[Path], dict[str, Any]]
    ) -> dict[str, Any]:
        """The result of stage ``name``: cached if ``inputs`` are unchanged, else ``fn(dir)``.

        ``fn`` receives the stage directory and returns a JSON-able dict; the stage's input
        digest is added to it as ``"key"`` for later stages to depend on.
        """
        d = self.stage_dir(name)
        marker = d / "stage.json"
        key = digest(inputs)
        if marker.is_file():
            try:
                doc = json.loads(marker.read_text())
            except json.JSONDecodeError:
                doc = {}
            if doc.get("key") == key and doc.get("done"):
                logger.info("stage %s: inputs unchanged, skipped", name)
                self.events.append((name, "skipped"))
                return {**doc["result"], "key": key}
            if doc.get("key") != key:
                logger.info("stage %s: inputs changed, recomputing from scratch", name)
                shutil.rmtree(d)
        d.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps({"key": key, "inputs": inputs, "done": False}, default=str))
        start = time.perf_counter()
        result = {**fn(d), "key": key}
        seconds = time.perf_counter() - start
        doc = {"key": key, "inputs": inputs, "done": True, "seconds": seconds, "result": result}
        tmp = marker.with_name("stage.json.tmp")
        tmp.write_text(json.dumps(doc, indent=2, default=str))
        tmp.replace(marker)
        logger.info("stage %s: done in %.1f s", name, seconds)
        self.events.append((name, "ran"))
        return result
