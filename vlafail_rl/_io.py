"""Safe file handling shared by every writer and reader in the package.

- :func:`atomic_write` / :func:`atomic_write_text`: write to a temporary file whose name is
  unique to this process and call (so two writers never share one), then rename it over the
  target; an interrupted write leaves the target as it was and no temporary behind.
- :class:`OutputLock`: one writer per output folder. A lock file holds the owner's pid, host
  and command; a second writer fails with an error naming them. A lock left by a process that
  no longer runs on this host is taken over with a warning.
- :func:`read_json`, :func:`check_output_dir`, :func:`check_output_file`: errors that name the
  file and say what was expected, instead of tracebacks; :func:`json_dumps`: strict JSON.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import socket
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "LOCK_NAME",
    "OutputBusyError",
    "OutputLock",
    "atomic_write",
    "atomic_write_text",
    "check_output_dir",
    "check_output_file",
    "json_dumps",
    "load_tensors",
    "read_json",
    "temp_path",
]

logger = logging.getLogger(__name__)

LOCK_NAME = ".vlafail.lock"


def temp_path(path: str | Path) -> Path:
    """A temporary name next to ``path``, unique to this process and call."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


@contextlib.contextmanager
def _replacing(path: Path) -> Iterator[Path]:
    tmp = temp_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write(path: str | Path, writer: Callable[[Path], Any]) -> Path:
    """Calls ``writer(tmp)`` to write a temporary file, then renames it to ``path``.

    Example:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "x.txt"
        >>> _ = atomic_write(p, lambda tmp: tmp.write_text("hello"))
        >>> p.read_text(), sorted(q.name for q in p.parent.iterdir())
        ('hello', ['x.txt'])
    """
    path = Path(path)
    check_output_file(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _replacing(path) as tmp:
        writer(tmp)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Writes ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def read_json(path: str | Path, what: str = "JSON file") -> dict[str, Any]:
    """Reads a JSON object, raising errors that name the file.

    Raises:
        FileNotFoundError: if the file is missing.
        ValueError: if it is unreadable, not valid JSON or not a JSON object.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{what} {path} is not valid JSON: {err}") from None
    except OSError as err:
        raise ValueError(f"{what} {path} cannot be read: {err}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{what} {path} must hold a JSON object, got {type(doc).__name__}")
    return doc


def load_tensors(path: str | Path, what: str = "safetensors file") -> dict[str, Any]:
    """The tensors of a safetensors file, read as untrusted input (no code runs).

    Raises:
        FileNotFoundError: if the file is missing.
        ValueError: naming the file, if it is corrupt or truncated, or a floating tensor
            holds NaN or inf.
    """
    import torch
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"{what} {path} is corrupt or truncated: {err}") from None
    for key, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ValueError(f"{what} {path}: tensor {key!r} holds NaN or inf")
    return tensors


def _strict(value: Any) -> Any:
    import math

    if isinstance(value, float) and not math.isfinite(value):
        return None  # strict JSON has no NaN/inf; null marks "undefined" or "infinite"
    if isinstance(value, dict):
        return {str(k): _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    return value


def json_dumps(value: Any) -> str:
    """Strict, indented JSON (NaN and inf become null; other objects by their ``str``).

    Example:
        >>> json_dumps({"x": float("nan"), "y": [1, 2.5]}).split()
        ['{', '"x":', 'null,', '"y":', '[', '1,', '2.5', ']', '}']
    """
    return json.dumps(_strict(value), indent=2, allow_nan=False, default=str)


def check_output_dir(path: str | Path, arg: str = "output folder") -> Path:
    """Refuses an output folder that is an existing file (before any work is done)."""
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists() and not p.is_dir():
            raise ValueError(
                f"{arg} {path} cannot be a folder: {p} is an existing file; choose another path"
            )
    return path


def check_output_file(path: str | Path, arg: str = "output file") -> Path:
    """Refuses an output file that is an existing folder or lies below an existing file."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{arg} {path} is an existing folder; expected a file path")
    check_output_dir(path.parent, f"the folder of {arg}")
    return path


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class OutputBusyError(RuntimeError):
    """Another process is writing the same output folder."""


class OutputLock:
    """One writer per output folder: an exclusive lock file with the owner's pid and host.

    Use as a context manager around everything that writes the folder. A second writer (in
    another process, or a nested writer in this one) fails at once with
    :class:`OutputBusyError`, naming the owner. A lock whose owner process is gone (same host,
    pid no longer running) is taken over with a warning.

    Args:
        folder: the output folder (created if missing).
        purpose: what is being written, for the error message.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> with OutputLock(d, "collect"):
        ...     (d / LOCK_NAME).is_file()
        True
        >>> (d / LOCK_NAME).exists()
        False
    """

    def __init__(self, folder: str | Path, purpose: str = "vlafail") -> None:
        self.folder = check_output_dir(folder)
        self.purpose = purpose
        self.path = self.folder / LOCK_NAME
        self._held = False

    def _owner(self) -> dict[str, Any]:
        try:
            doc = json.loads(self.path.read_text())
            return doc if isinstance(doc, dict) else {}
        except (OSError, ValueError):
            return {}

    def acquire(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        me = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "purpose": self.purpose,
            "command": " ".join(sys.argv),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = self._owner()
                pid, host = owner.get("pid"), owner.get("host")
                if (
                    isinstance(pid, int)
                    and host == me["host"]
                    and pid != me["pid"]
                    and not _pid_alive(pid)
                ):
                    logger.warning(
                        "%s: taking over the lock of pid %d (%s), which no longer runs",
                        self.path,
                        pid,
                        owner.get("purpose"),
                    )
                    with contextlib.suppress(FileNotFoundError):
                        self.path.unlink()
                    continue
                raise OutputBusyError(
                    f"{self.folder} is being written by another process ({owner.get('purpose')}"
                    f", pid {pid} on {host}, since {owner.get('since')}): one writer per folder; "
                    f"wait for it, use another output folder, or delete {self.path} if that "
                    "process is gone"
                ) from None
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
            self._held = True
            return
        raise OutputBusyError(f"could not take the lock {self.path}")

    def release(self) -> None:
        if self._held:
            self._held = False
            if self._owner().get("pid") == os.getpid():
                with contextlib.suppress(FileNotFoundError):
                    self.path.unlink()

    def __enter__(self) -> OutputLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
