"""Interrupts, full and read-only disks, failing plugins and oversized requests: one line
naming what happened, the right exit code, and nothing finished lost.

Each test is named after the failure a user met. The commands run as a user runs them (the
``vlafail`` console script in a subprocess, Ctrl-C sent to its process group as a terminal
does); full and read-only disks are real tmpfs mounts (these tests skip where mounting is not
allowed).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vlafail_rl._io import DiskFullError, atomic_write

VLAFAIL = Path(sys.executable).with_name("vlafail")


def _collect_args(ckpt, out: Path, episodes: int, workers: int) -> list[str]:
    path, stats = ckpt
    return [
        *(str(VLAFAIL), "collect", "--ckpt", str(path), "--stats", str(stats)),
        *("--episodes", str(episodes), "--workers", str(workers), "--out", str(out)),
        *("--v-min", "0.01"),
    ]


def _interrupt_when(proc: subprocess.Popen, ready, timeout: float = 120.0) -> None:
    start = time.time()
    while not ready():
        if proc.poll() is not None or time.time() - start > timeout:
            pytest.fail(f"the command ended or hung before the interrupt (rc {proc.returncode})")
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does


def _children(pid: int) -> list[str]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return out.split()


@pytest.mark.slow
def test_ctrl_c_during_collect_is_one_line_with_exit_130_and_the_rerun_resumes(ckpt, tmp_path):
    out = tmp_path / "r"
    args = _collect_args(ckpt, out, episodes=8, workers=1)
    proc = subprocess.Popen(args, stderr=subprocess.PIPE, text=True, start_new_session=True)
    _interrupt_when(proc, lambda: any((out / "episodes").glob("ep_*.safetensors")))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert f"interrupted; everything finished so far is kept in {out}" in err
    kept = sorted(p.name for p in (out / "episodes").glob("ep_*.safetensors"))
    assert kept and not (out / ".vlafail.lock").exists()
    done = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    files = sorted(p.name for p in (out / "episodes").glob("ep_*.safetensors"))
    assert len(files) == 8 and set(kept) <= set(files)


@pytest.mark.slow
def test_ctrl_c_while_collection_workers_start_is_one_line_without_worker_tracebacks(
    ckpt, tmp_path
):
    """The failure prevented: a Ctrl-C during worker start-up reported "Converting a
    tensordict to boolean value is not permitted", and each worker a traceback."""
    out = tmp_path / "r"
    proc = subprocess.Popen(
        _collect_args(ckpt, out, episodes=8, workers=2),
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    # workers are starting once the command has child processes and no episode is written
    _interrupt_when(proc, lambda: len(_children(proc.pid)) >= 2)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "tensordict to boolean" not in err, err
    assert "interrupted; everything finished so far is kept" in err


@pytest.mark.slow
@pytest.mark.parametrize("start_method", ["forkserver", "spawn"])
def test_collection_workers_exit_when_the_command_is_killed(ckpt, tmp_path, start_method):
    """SIGKILL of the command alone (not its group) leaves no worker behind: forked from a
    fork server, the workers (and the server) are not the command's children."""
    import psutil

    out = tmp_path / "r"
    args = [*_collect_args(ckpt, out, episodes=20, workers=2), "--start-method", start_method]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parent = psutil.Process(proc.pid)
    deadline = time.time() + 120
    while time.time() < deadline and not any((out / "episodes").glob("ep_*.safetensors")):
        time.sleep(0.2)  # the workers are collecting
    kids = parent.children(recursive=True)
    assert len(kids) >= 2, kids
    proc.kill()
    proc.wait()
    _, alive = psutil.wait_procs(kids, timeout=30)
    for p in alive:  # do not leave them behind if the test fails
        p.kill()
    assert not alive, [(p.pid, p.name()) for p in alive]


def test_a_plugin_that_raises_is_one_line_naming_it_and_plugins_load_from_the_working_dir(
    tmp_path,
):
    (tmp_path / "broken_tasks.py").write_text("raise RuntimeError('my registration failed')\n")
    (tmp_path / "my_tasks.py").write_text("print('my_tasks imported')\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VLAFAIL_PLUGINS")}
    bad, good = (
        subprocess.run(
            [str(VLAFAIL), "--plugin", module, "suites"],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
        )
        for module in ("broken_tasks", "my_tasks")
    )
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "'broken_tasks' raised RuntimeError: my registration failed" in bad.stderr
    assert good.returncode == 0, good.stderr
    assert "my_tasks imported" in good.stdout


def test_an_unknown_command_is_refused_with_exit_2_even_with_help():
    for args in (["serf", "--help"], ["serf"]):
        proc = subprocess.run([str(VLAFAIL), *args], capture_output=True, text=True)
        assert proc.returncode == 2
        assert "unknown command 'serf'" in proc.stderr and "collect" in proc.stderr


@contextlib.contextmanager
def _tmpfs(path: Path, size: str, read_only: bool = False):
    path.mkdir()
    opts = f"size={size}" + (",ro" if read_only else "")
    mount = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True
    )
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mount.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_a_write_into_a_full_disk_names_the_file_and_leaves_nothing_partial(tmp_path):
    """The failure prevented: `collect` and `score` into a full disk ended in
    "SafetensorError ... No space left", naming no file."""
    import torch
    from safetensors.torch import save_file

    with _tmpfs(tmp_path / "disk", "64k") as disk:
        (disk / "filler").write_bytes(b"x" * 60_000)
        target = disk / "episodes" / "ep_000000.safetensors"
        big = {"x": torch.zeros(50_000)}
        with pytest.raises(DiskFullError, match=f"cannot write {target}: the disk is full"):
            atomic_write(target, lambda tmp: save_file(big, str(tmp)))
        assert sorted(p.name for p in (disk / "episodes").iterdir()) == []


def test_collect_into_a_disk_too_small_is_refused_before_any_worker_starts(ckpt, tmp_path):
    with _tmpfs(tmp_path / "disk", "16k") as disk:
        proc = subprocess.run(
            _collect_args(ckpt, disk / "r", episodes=50, workers=1),
            capture_output=True,
            text=True,
        )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "collecting 50 episodes needs about" in proc.stderr and "MB free" in proc.stderr
    assert "collect PickCube/id" not in proc.stderr  # no progress: nothing started


def test_fit_llmd_into_a_read_only_folder_fails_before_the_fit(ckpt, tmp_path):
    """The failure prevented: a traceback after the whole fit, instead of a check before it."""
    path, _ = ckpt
    with _tmpfs(tmp_path / "ro", "64k", read_only=True) as ro:
        proc = subprocess.run(
            [
                *(str(VLAFAIL), "fit-llmd", "--ckpt", str(path), "--data", str(tmp_path)),
                *("--out", str(ro / "stats.safetensors")),
            ],
            capture_output=True,
            text=True,
        )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"the folder of --out {ro} cannot be written" in proc.stderr


def test_more_collection_workers_than_cpus_are_refused_before_any_worker_starts(ckpt, tmp_path):
    cpus = os.cpu_count() or 1
    proc = subprocess.run(
        _collect_args(ckpt, tmp_path / "r", episodes=100_000, workers=cpus + 1),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"--workers {cpus + 1}: this machine has {cpus} CPUs" in proc.stderr
