"""Atomic writes, one writer per folder and errors that name the file (vlafail_rl._io)."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vlafail_rl._io import (
    LOCK_NAME,
    OutputBusyError,
    OutputLock,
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
    assert "no longer runs" in caplog.text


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
