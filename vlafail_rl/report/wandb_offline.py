"""Weights & Biases runs of a run folder read back offline: where they are, the sync command,
and each run's ``.wandb`` transaction log parsed without the W&B client.

Offline (the default) every run of a pipeline run folder lies under the folder:
:func:`sync_command` uploads them all, :func:`read_offline_run` reads one back (its config,
summary, history, tables and artifacts) and :func:`group_runs` gathers the folder's runs.
The runs themselves are made by :mod:`vlafail_rl.report.wandb_runs`.
"""

from __future__ import annotations

import json
import logging
import shlex
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["OfflineRun", "group_runs", "read_offline_run", "sync_command", "wandb_dirs"]

logger = logging.getLogger(__name__)

# --- where the runs are, and the sync command ----------------------------------------------


def wandb_dirs(run_dir: str | Path) -> list[Path]:
    """The W&B folders of a run folder that hold runs: ``wandb`` and ``<task>/train/wandb``."""
    root = Path(run_dir).resolve()
    candidates = [root / "wandb", *sorted(root.glob("*/train/wandb"))]
    return [d for d in candidates if d.is_dir() and any(d.glob("*/*.wandb"))]


def sync_command(run_dir: str | Path) -> str | None:
    """``wandb sync <dir> ...`` over every W&B folder of the run folder (None if none).

    ``wandb sync`` takes a W&B folder as every run in it and skips runs already synced, so the
    command uploads every run of the group, including those of later invocations.
    """
    dirs = wandb_dirs(run_dir)
    if not dirs:
        return None
    return "wandb sync " + " ".join(shlex.quote(str(d)) for d in dirs)


# --- reading runs back from their .wandb files ----------------------------------------------

_BLOCK = 32768
_HEADER = struct.Struct("<4sHB")
_RECORD = struct.Struct("<IHB")
_FULL, _FIRST, _MIDDLE, _LAST = 1, 2, 3, 4


def _log_records(path: Path) -> Iterator[bytes]:
    """The records of a W&B transaction log (LevelDB log format, ``:W&B`` header, CRC32)."""
    data = path.read_bytes()
    if len(data) < _HEADER.size or _HEADER.unpack_from(data)[:2] != (b":W&B", 0xBEE1):
        raise ValueError(f"{path} is not a W&B run file (bad header)")
    pos, pending = _HEADER.size, b""
    while pos + _RECORD.size <= len(data):
        left = _BLOCK - pos % _BLOCK
        if left < _RECORD.size:  # block trailer: padding
            pos += left
            continue
        crc, length, kind = _RECORD.unpack_from(data, pos)
        if crc == length == kind == 0:  # zero padding up to the next block
            pos += left
            continue
        chunk = data[pos + _RECORD.size : pos + _RECORD.size + length]
        if len(chunk) < length:
            break  # truncated tail of a run that is still being written
        if zlib.crc32(chunk, zlib.crc32(bytes([kind]))) != crc:
            raise ValueError(f"{path}: corrupt record at byte {pos} (checksum)")
        pos += _RECORD.size + length
        if kind == _FULL:
            yield chunk
        elif kind == _FIRST:
            pending = chunk
        elif kind == _MIDDLE:
            pending += chunk
        elif kind == _LAST:
            yield pending + chunk


@dataclass
class OfflineRun:
    """A W&B run as its ``.wandb`` file records it (what ``wandb sync`` would upload)."""

    path: Path
    """The run's folder (``.../wandb/offline-run-<time>-<id>``)."""
    id: str = ""
    project: str = ""
    name: str = ""
    group: str = ""
    job_type: str = ""
    tags: tuple[str, ...] = ()
    config: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)
    artifacts: list[dict[str, Any]] = field(default_factory=list)
    """Logged artifacts: ``name``, ``type``, ``digest``, ``aliases``, ``metadata``, ``files``."""
    complete: bool = False
    """Whether the file holds the run's exit record (W&B writes the file after ``finish``
    returns, so a run read at once from the same process may not be complete yet)."""

    def table(self, key: str) -> tuple[list[str], list[list[Any]]]:
        """Columns and rows of the ``wandb.Table`` last logged under ``key``."""
        ref = self.summary[key]
        doc = json.loads((self.path / "files" / ref["path"]).read_text())
        return list(doc["columns"]), [list(r) for r in doc["data"]]


def _update(target: dict[str, Any], items: Any) -> dict[str, Any]:
    """Applies the (nested) key / JSON value items of a record to ``target``."""
    for item in items:
        path = [item.key] if item.key else list(item.nested_key)
        holder = target
        for k in path[:-1]:
            holder = holder.setdefault(k, {})
        holder[path[-1]] = json.loads(item.value_json)
    return target


def _remove(target: dict[str, Any], items: Any) -> None:
    for item in items:
        path = [item.key] if item.key else list(item.nested_key)
        holder = target
        for k in path[:-1]:
            holder = holder.get(k, {})
        holder.pop(path[-1], None)


def read_offline_run(path: str | Path) -> OfflineRun:
    """Reads a run folder (or its ``.wandb`` file) back: config, summary, history, artifacts.

    Raises:
        ValueError: naming the file, if it is not a W&B run file or is corrupt, or the folder
            holds no single ``.wandb`` file.
    """
    from wandb.proto import wandb_internal_pb2 as pb

    path = Path(path)
    files = [path] if path.suffix == ".wandb" else sorted(path.glob("*.wandb"))
    if len(files) != 1:
        raise ValueError(f"{path} holds {len(files)} .wandb files, expected one")
    run = OfflineRun(path=files[0].parent.resolve())
    for raw in _log_records(files[0]):
        rec = pb.Record()
        rec.ParseFromString(raw)
        kind = rec.WhichOneof("record_type")
        if kind == "run":
            r = rec.run
            run.id, run.project = r.run_id or run.id, r.project or run.project
            run.name, run.group = r.display_name or run.name, r.run_group or run.group
            run.job_type, run.tags = r.job_type or run.job_type, tuple(r.tags) or run.tags
            _update(run.config, r.config.update)
        elif kind == "config":
            _update(run.config, rec.config.update)
            _remove(run.config, rec.config.remove)
        elif kind == "summary":
            _update(run.summary, rec.summary.update)
            _remove(run.summary, rec.summary.remove)
        elif kind == "history":
            run.history.append(_update({}, rec.history.item))
        elif kind == "exit":
            run.complete = True
        elif kind == "artifact":
            a = rec.artifact
            run.artifacts.append(
                {
                    "name": a.name,
                    "type": a.type,
                    "digest": a.digest,
                    "aliases": list(a.aliases),
                    "metadata": json.loads(a.metadata) if a.metadata else {},
                    "files": {c.path: c.digest for c in a.manifest.contents},
                }
            )
    return run


def group_runs(run_dir: str | Path, wait: float = 0.0) -> list[OfflineRun]:
    """Every W&B run written under a run folder (offline or online), oldest first.

    Args:
        wait: seconds to wait for runs whose file is not complete yet (W&B writes a run's
            file in the background, also after ``finish`` returned); 0 reads them as they are.
    """
    deadline = time.monotonic() + wait
    while True:
        seen: dict[Path, OfflineRun] = {}
        for d in wandb_dirs(run_dir):
            for f in sorted(d.glob("*/*.wandb")):
                if f.parent.name == "latest-run":  # W&B's link to the newest run (or a copy)
                    continue
                folder = f.parent.resolve()
                if folder not in seen:
                    seen[folder] = read_offline_run(f)
        if all(r.complete for r in seen.values()) or time.monotonic() >= deadline:
            return sorted(seen.values(), key=lambda r: r.path.name.split("-", 2)[-1])
        time.sleep(0.2)


def _has_artifact(folder: Path, name: str, alias: str) -> bool:
    """Whether a run under the W&B folder ``folder`` logged artifact ``name`` with ``alias``."""
    for f in sorted(folder.glob("*/*.wandb")):
        try:
            arts = read_offline_run(f).artifacts
        except ValueError as err:
            logger.warning("W&B: %s", err)
            continue
        if any(a["name"] == name and alias in a["aliases"] for a in arts):
            return True
    return False
