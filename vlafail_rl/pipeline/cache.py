"""Stage caching: a stage reruns only when its inputs changed.

Each stage owns a directory holding ``stage.json``: the digest of the stage's inputs (its
config values and the keys of the stages it reads), whether it finished, its result, and the
digest of the files it wrote (``outputs``: every file's sha256, by relative name; W&B's log
folders aside). The result
carries ``"key"``, the digest of both: downstream stages depend on an upstream stage's key,
so they rerun whenever an upstream stage is recomputed with other bytes (BLAS kernels are not
bitwise reproducible across processes, and a resumed collection may differ from an
uninterrupted one), and stay cached when its files are the same.
A stage whose inputs match, that finished and whose files are still what it wrote is skipped;
one whose files changed or went missing since (edited by hand, a partial copy) is rerun in
place, as is one that was interrupted with the same inputs (collections and demo generation
resume, so finished work is kept); one whose inputs changed has its own files removed first.

Nothing is lost and nothing is read from the wrong place:

- ``stage.json`` is replaced atomically (:func:`vlafail_rl._io.atomic_write_text`).
- It records the files and folders that were in the stage folder before the stage first
  started (``preexisting``) and, once it finished, those the stage created (``files``), all
  relative to the stage folder. When the inputs change only the stage's own files are
  removed (for an interrupted stage: everything that was not there before it started); any
  other content of the folder is kept. A ``stage.json`` that cannot be read, is malformed,
  or predates these records never leads to deletion: it raises a :class:`ValueError` naming
  the file and what to do.
- Paths in a result that lie inside the cache root are stored relative to it (their places
  are listed under ``relative_paths``) and resolved against the actual root when read, so a
  run folder that is moved or copied keeps working and never reads a folder left at its old
  place. Path objects outside the root are stored absolute.
"""

from __future__ import annotations

import contextlib
import contextvars
import copy
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from vlafail_rl._io import atomic_write_text, check_output_dir, file_digest, read_json

__all__ = [
    "STAGE_FILE",
    "StageCache",
    "StageEvent",
    "digest",
    "file_digest",
    "output_files",
    "read_stage",
    "stage_hook",
    "stage_result",
]

logger = logging.getLogger(__name__)

STAGE_FILE = "stage.json"
"""The record of a stage, in its folder."""
STAGE_VERSION = 2
"""Version 2 records the stage's files and its relative paths; version 1 had no field."""

_Pointer = list[str | int]


@dataclass(frozen=True)
class StageEvent:
    """What a stage hook is told when a stage finishes or is skipped."""

    root: Path
    """The cache root (the stage folder is ``root / name``)."""
    name: str
    event: str
    """``"ran"`` or ``"skipped"``."""
    seconds: float | None
    """How long the stage's function ran: now, or (skipped) when it last ran; None if unknown."""
    result: dict[str, Any]
    """The stage's result, as :meth:`StageCache.run` returns it."""


StageHook = Callable[[StageEvent], None]
"""Called with a :class:`StageEvent` once a stage finished (its ``stage.json`` is written) or
was skipped."""

_HOOK: contextvars.ContextVar[StageHook | None] = contextvars.ContextVar(
    "vlafail_stage_hook", default=None
)


@contextlib.contextmanager
def stage_hook(hook: StageHook | None) -> Iterator[None]:
    """Within the block, every :class:`StageCache` without a hook of its own calls ``hook``.

    Example:
        >>> import tempfile
        >>> seen = []
        >>> with stage_hook(lambda ev: seen.append((ev.name, ev.event))):
        ...     _ = StageCache(Path(tempfile.mkdtemp())).run("a", {}, lambda d: {})
        >>> seen
        [('a', 'ran')]
    """
    token = _HOOK.set(hook)
    try:
        yield
    finally:
        _HOOK.reset(token)


def digest(value: Any) -> str:
    """A stable digest of JSON-able inputs (paths and other objects by their ``str``)."""
    text = json.dumps(value, sort_keys=True, default=str, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


UNHASHED_FOLDERS = ("wandb",)
"""Folders of a stage whose files are logs, not results: W&B's run folders, which its
service process still writes after the stage finished."""


def output_files(d: Path, files: list[str]) -> dict[str, str | None]:
    """Each of the stage's own result files (relative name) -> sha256 of its bytes (None:
    missing); folders and the files in :data:`UNHASHED_FOLDERS` are not hashed."""
    return {
        rel: file_digest(d / rel) if (d / rel).is_file() else None
        for rel in sorted(files)
        if PurePosixPath(rel).parts[0] not in UNHASHED_FOLDERS
        and ((d / rel).is_file() or not os.path.lexists(d / rel))
    }


def _chained_key(key: str, outputs: str | None) -> str:
    """The key downstream stages read: the inputs' digest joined with the outputs' (a record
    written before outputs were recorded keeps the inputs' digest alone)."""
    return key if outputs is None else digest({"inputs": key, "outputs": outputs})


def _what_to_do(marker: Path) -> str:
    d = marker.parent
    return (
        f"it does not tell which files of {d} the stage wrote, so nothing was deleted. To "
        f"recompute the stage, delete the folder {d} (its whole content), or only the file "
        f"{marker} (the stage then reruns in place and keeps every file already there)"
    )


def _malformed(marker: Path, problem: str) -> ValueError:
    return ValueError(f"stage record {marker} is malformed ({problem}): {_what_to_do(marker)}")


def _is_relative_name(value: Any) -> bool:
    if not isinstance(value, str) or not value:
        return False
    p = PurePosixPath(value)
    return not p.is_absolute() and ".." not in p.parts


def _check_names(marker: Path, doc: dict[str, Any], name: str) -> None:
    names = doc[name]
    if not isinstance(names, list) or not all(_is_relative_name(n) for n in names):
        raise _malformed(marker, f"{name!r} must list paths inside the stage folder")


def read_stage(stage_dir: str | Path) -> dict[str, Any] | None:
    """The validated ``stage.json`` of a stage folder, or None when it has none.

    Raises:
        ValueError: naming the file, if it is unreadable, not JSON or malformed.
    """
    marker = Path(stage_dir) / STAGE_FILE
    if not os.path.lexists(marker):
        return None
    try:
        doc = read_json(marker, "stage record")
    except (ValueError, FileNotFoundError) as err:
        raise ValueError(f"{err}: {_what_to_do(marker)}") from None
    if not isinstance(doc.get("key"), str) or not isinstance(doc.get("done"), bool):
        raise _malformed(marker, "it needs a string 'key' and a boolean 'done'")
    if doc["done"] and not isinstance(doc.get("result"), dict):
        raise _malformed(marker, "a finished stage needs a 'result' object")
    if "version" in doc:
        if doc["version"] != STAGE_VERSION:
            raise _malformed(marker, f"version {doc['version']!r}, expected {STAGE_VERSION}")
        _check_names(marker, doc, "preexisting")
        if doc["done"]:
            _check_names(marker, doc, "files")
            if not isinstance(doc.get("outputs", ""), str):
                raise _malformed(marker, "'outputs' must be a digest string")
            pointers = doc.get("relative_paths")
            if not isinstance(pointers, list) or not all(
                isinstance(p, list) and p and all(isinstance(k, (str, int)) for k in p)
                for p in pointers
            ):
                raise _malformed(marker, "'relative_paths' must be a list of key lists")
    return doc


def _resolve(doc: dict[str, Any], root: Path, marker: Path) -> dict[str, Any]:
    """``doc["result"]`` with its relative paths joined to ``root``."""
    result = copy.deepcopy(doc["result"])
    for pointer in doc.get("relative_paths", []):
        holder: Any = result
        try:
            for k in pointer[:-1]:
                holder = holder[k]
            value = holder[pointer[-1]]
        except (KeyError, IndexError, TypeError):
            raise _malformed(marker, f"no result value at {pointer}") from None
        if not _is_relative_name(value):
            raise _malformed(marker, f"the path at {pointer} is not inside the run folder")
        holder[pointer[-1]] = str(root / value)
    return result


def stage_result(stage_dir: str | Path) -> dict[str, Any] | None:
    """A finished stage's result with its paths resolved against the actual cache root.

    Returns None when the stage has no ``stage.json`` or did not finish.

    Raises:
        ValueError: naming the file, if ``stage.json`` is unreadable or malformed.
    """
    stage_dir = Path(stage_dir)
    doc = read_stage(stage_dir)
    if doc is None or not doc["done"]:
        return None
    return _resolve(doc, stage_dir.parent, stage_dir / STAGE_FILE)


def _store(value: Any, root: str, pointer: _Pointer, pointers: list[_Pointer]) -> Any:
    """``value`` with its paths inside ``root`` made relative (their places in ``pointers``).

    A path is a ``PathLike`` or a string naming an existing file or folder. Paths outside
    ``root`` are stored absolute when given as ``PathLike``, and as they are when strings.
    """
    if isinstance(value, dict):
        return {k: _store(v, root, [*pointer, k], pointers) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_store(v, root, [*pointer, i], pointers) for i, v in enumerate(value)]
    is_pathlike = isinstance(value, os.PathLike)
    if is_pathlike or (isinstance(value, str) and value and os.path.lexists(value)):
        absolute = Path(os.path.abspath(value))
        if absolute.is_relative_to(root):
            pointers.append(pointer)
            return absolute.relative_to(root).as_posix() or "."
        if is_pathlike:
            return str(Path(value).resolve())
    return value


def _entries(d: Path) -> set[str]:
    """Every file, folder and link below ``d`` (relative, POSIX), except ``stage.json``."""
    out: set[str] = set()
    for top, dirs, files in os.walk(d):
        for name in (*dirs, *files):
            out.add(Path(top, name).relative_to(d).as_posix())
    out.discard(STAGE_FILE)
    return out


def _remove_own(d: Path, own: list[str]) -> tuple[int, int]:
    """Removes the stage's own entries (children before folders); returns (removed, kept)."""
    removed = kept = 0
    for rel in sorted(set(own), reverse=True):  # "a/b" sorts after "a": children first
        p = d / rel
        if p.is_symlink() or p.is_file():
            p.unlink(missing_ok=True)
            removed += 1
        elif p.is_dir():
            if any(p.iterdir()):
                kept += 1  # holds files the stage did not write
            else:
                p.rmdir()
                removed += 1
    return removed, kept


@dataclass(frozen=True)
class _Opened:
    """A stage started by :meth:`StageCache._open`: its folder, record and preexisting files."""

    name: str
    dir: Path
    record: dict[str, Any]
    preexisting: list[str]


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
    hook: StageHook | None = None
    """Called when a stage finishes or is skipped (default: the one :func:`stage_hook` set)."""

    def _notify(
        self, name: str, event: str, seconds: float | None, result: dict[str, Any]
    ) -> dict[str, Any]:
        self.events.append((name, event))
        hook = self.hook if self.hook is not None else _HOOK.get()
        if hook is not None:
            hook(StageEvent(Path(self.root), name, event, seconds, result))
        return result

    def stage_dir(self, name: str) -> Path:
        return Path(self.root) / name

    def _clear(self, d: Path, doc: dict[str, Any]) -> None:
        marker = d / STAGE_FILE
        if "version" not in doc:
            raise ValueError(
                f"stage record {marker} was written by an older vlafail, which did not record "
                f"the files the stage wrote; the stage's inputs changed, so its old output "
                f"must go, but {_what_to_do(marker)}"
            )
        if doc["done"]:
            own = list(doc["files"])
        else:
            own = sorted(_entries(d) - set(doc["preexisting"]))
        removed, kept = _remove_own(d, own)
        logger.info(
            "%s: removed the stage's %d old files and folders%s",
            d,
            removed,
            f" (kept {kept} folders holding other files)" if kept else "",
        )

    def run(
        self, name: str, inputs: dict[str, Any], fn: Callable[[Path], dict[str, Any]]
    ) -> dict[str, Any]:
        """The result of stage ``name``: cached if ``inputs`` are unchanged, else ``fn(dir)``.

        ``fn`` receives the stage directory and returns a JSON-able dict; the digest of the
        stage's inputs and of the files it wrote is added to it as ``"key"`` for later stages
        to depend on. Paths in the
        result (``PathLike`` values, and strings naming existing files) that lie inside
        ``root`` are returned joined to ``root`` (as stored, then read back), also when the
        root was moved since the stage ran.

        Raises:
            ValueError: if the stage's ``stage.json`` is unreadable or malformed, or
                predates the record of the stage's files while its inputs changed (nothing
                is deleted then).
        """
        return self.run_together([(name, inputs)], lambda dirs: [fn(dirs[0])])[0]

    def run_together(
        self,
        stages: Sequence[tuple[str, dict[str, Any]]],
        fn: Callable[[list[Path]], list[dict[str, Any]]],
        weights: Sequence[float] | None = None,
    ) -> list[dict[str, Any]]:
        """Stages computed by one call: each is cached as :meth:`run` caches it (its own
        folder, inputs, files and key), and those to (re)compute are computed together by
        ``fn(dirs)``, which returns their results in the order of ``dirs``.

        Each computed stage records its share of the call's time (by ``weights``, e.g. its
        episodes; equal shares without), the whole time and the stages it ran with.

        Raises:
            ValueError: as :meth:`run`, or if ``fn`` returns another number of results.
        """
        opened = [self._open(name, inputs) for name, inputs in stages]
        todo = [k for k, o in enumerate(opened) if isinstance(o, _Opened)]
        if todo:
            start = time.perf_counter()
            results = fn([opened[k].dir for k in todo])  # type: ignore[union-attr]
            seconds = time.perf_counter() - start
            if len(results) != len(todo):
                raise ValueError(
                    f"{len(todo)} stages computed together gave {len(results)} results"
                )
            w = [1.0 if weights is None else float(weights[k]) for k in todo]
            together = [stages[k][0] for k in todo] if len(todo) > 1 else None
            for k, result, share in zip(todo, results, w, strict=True):
                part = seconds * share / (sum(w) or 1.0)
                opened[k] = self._close(opened[k], result, part, together, seconds)  # type: ignore[arg-type]
        return opened  # type: ignore[return-value]

    def _open(self, name: str, inputs: dict[str, Any]) -> dict[str, Any] | _Opened:
        """A cached stage's result, or the stage started (its record marked unfinished)."""
        d = check_output_dir(self.stage_dir(name), f"the folder of stage {name}")
        marker = d / STAGE_FILE
        key = digest(inputs)
        doc = read_stage(d)
        preexisting: list[str] | None = None
        if doc is not None:
            recorded = doc.get("outputs") if doc["done"] else None
            changed: list[str] = []
            if doc["key"] == key and recorded is not None:
                now = output_files(d, doc["files"])
                if digest(now) != recorded:
                    was = doc.get("output_files") or {}
                    changed = [rel for rel, h in now.items() if was.get(rel) != h] or ["?"]
            if doc["key"] == key and doc["done"] and not changed:
                logger.info("stage %s: inputs unchanged, skipped", name)
                result = {
                    **_resolve(doc, Path(self.root), marker),
                    "key": _chained_key(key, recorded),
                }
                seconds = doc.get("seconds")
                seconds = float(seconds) if isinstance(seconds, (int, float)) else None
                return self._notify(name, "skipped", seconds, result)
            if doc["key"] == key and changed:
                logger.warning(
                    "stage %s: its files in %s changed or went missing since it finished (%s); "
                    "rerunning it in place (every later stage reruns if its files differ)",
                    name,
                    d,
                    ", ".join(changed[:5]) + (", ..." if len(changed) > 5 else ""),
                )
                preexisting = sorted(_entries(d) - set(doc["files"]))  # not the stage's
            elif doc["key"] == key:
                logger.info("stage %s: interrupted earlier, rerunning in place", name)
                # a record of an older vlafail has no list: keep all that is there
                preexisting = doc.get("preexisting")
            else:
                logger.info("stage %s: inputs changed, recomputing from scratch", name)
                self._clear(d, doc)
        d.mkdir(parents=True, exist_ok=True)
        if preexisting is None:
            preexisting = sorted(_entries(d))
        record = {"version": STAGE_VERSION, "key": key, "inputs": inputs}
        start_doc = {**record, "done": False, "preexisting": preexisting}
        atomic_write_text(marker, json.dumps(start_doc, indent=2, default=str))
        return _Opened(name, d, record, preexisting)

    def _close(
        self,
        o: _Opened,
        result: dict[str, Any],
        seconds: float,
        together: list[str] | None = None,
        together_seconds: float | None = None,
    ) -> dict[str, Any]:
        """Records a started stage as done with ``result``; returns the result as read back."""
        d, marker, preexisting = o.dir, o.dir / STAGE_FILE, o.preexisting
        files = sorted(_entries(d) - set(preexisting))
        hashes = output_files(d, files)
        outputs = digest(hashes)
        result = {**result, "key": _chained_key(o.record["key"], outputs)}
        pointers: list[_Pointer] = []
        stored = _store(result, os.path.abspath(self.root), [], pointers)
        done_doc = {
            **o.record,
            "done": True,
            "seconds": seconds,
            **(
                {}
                if together is None
                else {"together": together, "together_seconds": together_seconds}
            ),
            "result": stored,
            "relative_paths": pointers,
            "preexisting": preexisting,
            "files": files,
            "outputs": outputs,
            "output_files": hashes,
        }
        text = json.dumps(done_doc, indent=2, default=str)
        atomic_write_text(marker, text)
        if together is None:
            logger.info("stage %s: done in %.1f s", o.name, seconds)
        else:
            logger.info(
                "stage %s: done (%.1f s of %.1f s with %s)",
                o.name,
                seconds,
                together_seconds,
                ", ".join(n for n in together if n != o.name),
            )
        result = _resolve(json.loads(text), Path(self.root), marker)
        return self._notify(o.name, "ran", seconds, result)
