"""Safe file handling shared by every writer and reader in the package.

- :func:`atomic_write` / :func:`atomic_write_text`: write to a temporary file whose name is
  unique to this process and call (so two writers never share one), then rename it over the
  target; an interrupted write leaves the target as it was and no temporary behind.
- :class:`OutputLock`: one writer per output folder, an OS lock (``flock``) on a lock file
  that records the owner's pid, host and command; a second writer fails with an error naming
  them. The lock ends with its process, so a lock file left behind is taken over.
- :func:`read_json`, :func:`check_output_dir`, :func:`check_output_file`: errors that name the
  file and say what was expected, instead of tracebacks; :func:`json_dumps`: strict JSON.
- :func:`file_digest`: the content key of a file (how stages key the data they read).
"""

from __future__ import annotations

import contextlib
import hashlib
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
    "DiskFullError",
    "OutputBusyError",
    "OutputLock",
    "atomic_write",
    "atomic_write_text",
    "check_free_space",
    "check_output_dir",
    "check_output_file",
    "check_writable",
    "file_digest",
    "free_bytes",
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


class DiskFullError(OSError):
    """A write failed because the device is full (the message names the file)."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def free_bytes(folder: str | Path) -> int:
    """Bytes free for this user on the device of ``folder`` (or of its nearest parent)."""
    p = Path(folder).absolute()
    while not p.exists():
        p = p.parent
    st = os.statvfs(p)
    return st.f_bavail * st.f_frsize


def _as_write_error(err: BaseException, path: Path) -> OSError | None:
    """The one-line error for a failed write of ``path``, or None if it is another error.

    Disk-full errors arrive as OSError (ENOSPC, EDQUOT) or as a library's own exception
    whose message says so (safetensors' ``SafetensorError: ... No space left on device``).
    """
    import errno

    text = str(err)
    full = (isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT)) or (
        "No space left" in text or "Disk quota exceeded" in text
    )
    if full:
        return DiskFullError(
            errno.ENOSPC,
            f"cannot write {path}: the disk is full ({free_bytes(path.parent)} bytes free on its "
            "device); free some space or choose another output folder, then run the same "
            "command again (finished work is kept)",
        )
    if isinstance(err, PermissionError) or (isinstance(err, OSError) and err.errno == errno.EROFS):
        return PermissionError(
            errno.EACCES, f"cannot write {path}: {err.strerror or err}; choose a writable folder"
        )
    return None


@contextlib.contextmanager
def _replacing(path: Path) -> Iterator[Path]:
    tmp = temp_path(path)
    try:
        try:
            yield tmp
            if tmp.exists():  # the user's umask, as open() gives (some writers create 0600)
                os.chmod(tmp, 0o666 & ~_umask())
            os.replace(tmp, path)
        except Exception as err:
            mapped = _as_write_error(err, path)
            if mapped is None:
                raise
            raise mapped from None
    finally:
        if tmp.exists():
            tmp.unlink()


def check_writable(folder: str | Path, arg: str = "output folder") -> Path:
    """Refuses, before any long work, an output folder that cannot be written (read-only,
    no permission): creates the folder if needed and a test file in it, then removes it.

    Raises:
        PermissionError: naming the folder.
    """
    folder = check_output_dir(folder, arg)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = temp_path(folder / ".write-test")
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise PermissionError(
            f"{arg} {folder} cannot be written ({err.strerror or err}); choose a writable folder"
        ) from None
    return folder


def check_free_space(folder: str | Path, need: int, what: str) -> None:
    """Refuses, before long work, an output folder whose device has less than ``need`` bytes
    free, naming both figures.

    Raises:
        DiskFullError: naming the folder, what needs the space, and the sizes.
    """
    import errno

    free = free_bytes(folder)
    if need > free:
        raise DiskFullError(
            errno.ENOSPC,
            f"{what} needs about {need / 1e6:.0f} MB in {folder}, but its device has "
            f"{free / 1e6:.0f} MB free; free some space, choose another folder or ask for less",
        )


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


def file_digest(path: str | Path) -> str:
    """sha256 (first 16 hex digits) of a file's bytes, read in blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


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


class OutputBusyError(RuntimeError):
    """Another process is writing the same output folder."""


def _read_owner(fd: int) -> dict[str, Any]:
    """The owner record in an open lock file ({} when empty or garbled)."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        data = os.read(fd, 1 << 16)
        doc = json.loads(data.decode()) if data.strip() else {}
        return doc if isinstance(doc, dict) else {}
    except (OSError, ValueError):
        return {}


class OutputLock:
    """One writer per output folder: an OS lock (``flock``) on a lock file in the folder.

    Use as a context manager around everything that writes the folder. A second writer (in
    another process, or a nested writer in this one) fails at once with
    :class:`OutputBusyError`, naming the owner recorded in the lock file (pid, host, command,
    since when). The lock is the kernel's, not the file's existence: it is taken atomically,
    and it ends with the process that holds it, however that process ends (``kill -9``
    included). A lock file left behind by a dead process, or left empty or garbled (a kill
    between taking the lock and writing the owner, a full disk), is simply taken over, with
    a warning naming the previous owner where the file records one. On release the file is
    removed while still locked; a contender that opened the removed file notices that it no
    longer is the folder's lock file and tries again, so two processes never both hold it.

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

    _ATTEMPTS = 50

    def __init__(self, folder: str | Path, purpose: str = "vlafail") -> None:
        self.folder = check_output_dir(folder)
        self.purpose = purpose
        self.path = self.folder / LOCK_NAME
        self._fd: int | None = None

    def _busy(self, fd: int) -> OutputBusyError:
        owner = _read_owner(fd)
        if owner:
            who = (
                f"{owner.get('purpose')}, pid {owner.get('pid')} on {owner.get('host')}, "
                f"since {owner.get('since')}"
            )
        else:
            who = "its owner has not recorded itself yet"
        return OutputBusyError(
            f"{self.folder} is being written by another process ({who}): one writer per "
            "folder; wait for it or use another output folder"
        )

    def acquire(self) -> None:
        import fcntl

        if self._fd is not None:
            raise OutputBusyError(f"{self.path} is held by this OutputLock already")
        self.folder.mkdir(parents=True, exist_ok=True)
        me = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "purpose": self.purpose,
            "command": " ".join(sys.argv),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        for _ in range(self._ATTEMPTS):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                err = self._busy(fd)
                os.close(fd)
                raise err from None
            except BaseException:
                os.close(fd)
                raise
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if not same:  # the holder released (and removed) it after we opened it: retry
                os.close(fd)
                continue
            try:
                previous = _read_owner(fd)
                if previous.get("pid") is not None:
                    logger.warning(
                        "%s: taking over the lock left by pid %s (%s), which no longer holds it",
                        self.path,
                        previous.get("pid"),
                        previous.get("purpose"),
                    )
                os.ftruncate(fd, 0)
                os.lseek(fd, 0, os.SEEK_SET)
                os.write(fd, json.dumps(me).encode())
            except BaseException:
                with contextlib.suppress(OSError):
                    self.path.unlink()
                os.close(fd)
                raise
            self._fd = fd
            return
        raise OutputBusyError(f"could not take the lock {self.path}: it kept being replaced")

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()  # removed while still held: see the class docstring
        finally:
            os.close(fd)

    def __enter__(self) -> OutputLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
