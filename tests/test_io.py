"""Atomic writes, one writer per folder and errors that name the file (vlafail_rl._io)."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from vlafail_rl._io import (
    LOCK_NAME,
    OutputBusyError,
    OutputLock,
    atomic_write,
    atomic_write_text,
    check_output_dir,
    check_output_file,
    read_json,
    temp_path,
)


def _hammer(path: str, n: int, tag: int) -> int:
    errors = 0
    for i in range(n):
        try:
            atomic_write_text(path, f"{tag}-{i}")
        except OSError:
            errors += 1
    return errors


def test_two_writers_never_share_a_temporary_name(tmp_path):
    target = tmp_path / "shared.json"
    with mp.get_context("spawn").Pool(2) as pool:
        errors = pool.starmap(_hammer, [(str(target), 300, 0), (str(target), 300, 1)])
    assert errors == [0, 0]
    assert target.read_text().split("-")[0] in {"0", "1"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared.json"]  # no temp left behind
    assert temp_path(target) != temp_path(target)


def test_interrupted_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    from vlafail_rl._io import atomic_write

    target = tmp_path / "x.txt"
    target.write_text("old")

    def boom(tmp: Path) -> None:
        tmp.write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, boom)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.txt"]


def test_second_writer_of_a_folder_fails_naming_the_owner(tmp_path):
    with OutputLock(tmp_path, "collect PickCube/id"):
        owner = json.loads((tmp_path / LOCK_NAME).read_text())
        assert owner["pid"] == os.getpid()
        code = (
            "import sys; from vlafail_rl._io import OutputLock\n"
            f"OutputLock({str(tmp_path)!r}, 'second').acquire()\n"
        )
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert proc.returncode != 0
        assert "OutputBusyError" in proc.stderr
        assert f"pid {os.getpid()}" in proc.stderr and "collect PickCube/id" in proc.stderr
        with pytest.raises(OutputBusyError, match="one writer per folder"):
            OutputLock(tmp_path).acquire()  # nested writer in the same process
    assert not (tmp_path / LOCK_NAME).exists()


def test_lock_of_a_dead_process_is_taken_over(tmp_path, caplog):
    proc = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    dead = int(proc.stdout)
    import socket

    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": dead, "host": socket.gethostname()}))
    with OutputLock(tmp_path, "resume"):
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert "no longer holds it" in caplog.text


@pytest.mark.parametrize("content", ["", "{garbled", "[1, 2]"])
def test_empty_or_garbled_lock_file_is_never_stuck(tmp_path, content):
    """A kill between creating the lock file and writing its owner, or a full disk, leaves an
    empty or garbled file: nobody holds the OS lock, so the next writer takes it at once."""
    (tmp_path / LOCK_NAME).write_text(content)
    with OutputLock(tmp_path, "after a crash"):
        assert json.loads((tmp_path / LOCK_NAME).read_text())["purpose"] == "after a crash"
    assert not (tmp_path / LOCK_NAME).exists()


def test_lock_held_by_a_process_killed_with_sigkill_is_taken_over(tmp_path):
    code = (
        "import sys, time; from vlafail_rl._io import OutputLock\n"
        f"OutputLock({str(tmp_path)!r}, 'doomed').acquire(); print('held', flush=True)\n"
        "time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(OutputBusyError, match="doomed"):
            OutputLock(tmp_path).acquire()
        proc.kill()
        proc.wait(timeout=30)
        with OutputLock(tmp_path, "next"):  # the kernel dropped the dead process's lock
            assert json.loads((tmp_path / LOCK_NAME).read_text())["purpose"] == "next"
    finally:
        proc.kill()
        proc.wait(timeout=30)


_CONTENDER = """
import os, sys, time
from vlafail_rl._io import OutputBusyError, OutputLock
folder, log, start, rounds = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
while time.time() < start:
    time.sleep(0.001)
held = 0
for _ in range(rounds):
    try:
        with OutputLock(folder, "contender"):
            held += 1
            fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
            os.write(fd, f"enter {os.getpid()}\\n".encode())
            time.sleep(0.002)
            os.write(fd, f"exit {os.getpid()}\\n".encode())
            os.close(fd)
    except OutputBusyError:
        pass
print(held)
"""


@pytest.mark.parametrize("stale", ["dead-owner", "empty"])
def test_many_contenders_never_hold_the_lock_together(tmp_path, stale):
    """Eight processes race for one folder whose lock file was left stale, many times over:
    the log of who held the lock must alternate enter/exit of one process at a time."""
    import time

    folder, log = tmp_path / "out", tmp_path / "log.txt"
    folder.mkdir()
    stale_doc = (
        json.dumps({"pid": 2**22 + 1, "host": socket.gethostname()})
        if stale == "dead-owner"
        else ""
    )
    (folder / LOCK_NAME).write_text(stale_doc)
    start = time.time() + 3.0
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _CONTENDER, str(folder), str(log), str(start), "40"],
            stdout=subprocess.PIPE,
            text=True,
        )
        for _ in range(8)
    ]
    held = [int(p.communicate(timeout=120)[0]) for p in procs]
    assert all(p.returncode == 0 for p in procs)
    lines = log.read_text().splitlines()
    assert sum(held) >= 8 and len(lines) == 2 * sum(held)
    for enter, leave in zip(lines[::2], lines[1::2], strict=True):
        assert enter.startswith("enter ") and leave == "exit " + enter.split()[1], (enter, leave)
    assert not (folder / LOCK_NAME).exists()


def test_output_paths_that_are_files_are_refused_before_work(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(ValueError, match="is an existing file"):
        check_output_dir(f, "--out")
    with pytest.raises(ValueError, match="is an existing file"):
        check_output_dir(f / "sub", "--out")
    with pytest.raises(ValueError, match="existing folder"):
        check_output_file(tmp_path, "--out")


def test_read_json_names_the_file(tmp_path):
    bad = tmp_path / "config.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=str(bad)):
        read_json(bad, "policy config")
    bad.write_text("[1, 2]")
    with pytest.raises(ValueError, match="JSON object"):
        read_json(bad)
    with pytest.raises(FileNotFoundError, match="no policy config"):
        read_json(tmp_path / "missing.json", "policy config")


def test_files_are_written_with_the_users_umask_not_0600(tmp_path):
    """The failure prevented: episode files were written with mode 0600 (safetensors' own
    temporary-file mode), so the other members of a lab could not read a shared run folder."""
    import torch
    from safetensors.torch import save_file

    old = os.umask(0o022)
    try:
        path = atomic_write(
            tmp_path / "ep.safetensors", lambda t: save_file({"x": torch.ones(2)}, str(t))
        )
        assert path.stat().st_mode & 0o777 == 0o644
        os.umask(0o007)
        path = atomic_write_text(tmp_path / "t.json", "{}")
        assert path.stat().st_mode & 0o777 == 0o660
    finally:
        os.umask(old)
