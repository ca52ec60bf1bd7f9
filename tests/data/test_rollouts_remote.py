"""Collection through a policy server (``vlafail serve`` in its own process): the same
episodes as in-process, bit for bit; a server killed mid-collection is a one-line error
naming it, and the collection resumed once a server is back equals an uninterrupted one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts, load_rollouts

pytestmark = pytest.mark.slow


def _serve(ckpt: Path, address: Path) -> subprocess.Popen:
    """``vlafail serve`` on a free loopback port; returns once its address folder is written."""
    (address / "config.json").unlink(missing_ok=True)
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "vlafail_rl.cli.main", "serve", "--ckpt", str(ckpt)),
            *("--address", str(address), "--port", "0", "--max-batch", "1"),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    deadline = time.time() + 60
    while not (address / "config.json").is_file():
        if proc.poll() is not None or time.time() > deadline:
            proc.kill()
            raise AssertionError(f"vlafail serve did not start: {proc.stderr.read()}")
        time.sleep(0.1)
    return proc


def _stop(proc: subprocess.Popen) -> None:
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _same_episodes(a_dir: Path, b_dir: Path, n: int) -> None:
    a, b = load_rollouts(a_dir), load_rollouts(b_dir)
    assert [e.index for e in a] == [e.index for e in b] == list(range(n))
    for x, y in zip(a, b, strict=True):
        assert x.seed == y.seed and x.success == y.success and x.steps.keys() == y.steps.keys()
        for key in x.steps:
            assert torch.equal(x.steps[key], y.steps[key]), (x.index, key)


def test_collection_through_a_server_equals_in_process_and_resumes_after_a_kill(ckpt, tmp_path):
    path, stats = ckpt
    address = tmp_path / "served"
    local = tmp_path / "local"
    collect_rollouts(CollectConfig(ckpt=path, stats=stats, episodes=4, out=local), progress=False)

    server = _serve(path, address)
    try:
        remote = tmp_path / "remote"
        cfg = CollectConfig(ckpt=address, stats=stats, episodes=2, workers=2, out=remote)
        collect_rollouts(cfg, progress=False)  # two workers, two connections
        for x, y in zip(load_rollouts(remote), load_rollouts(local)[:2], strict=True):
            for key in x.steps:
                assert torch.equal(x.steps[key], y.steps[key]), (x.index, key)
        meta = json.loads((address / "config.json").read_text())
        assert meta["format"] == "vlafail-remote"

        # The server dies while a collection runs: the collection stops with one line that
        # names the server, and keeps what it finished.
        killed = tmp_path / "killed"
        cmd = [sys.executable, "-m", "vlafail_rl.cli.main", "collect", "--ckpt", str(address)]
        cmd += ["--stats", str(stats), "--episodes", "4", "--out", str(killed)]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 180
        while time.time() < deadline and not list((killed / "episodes").glob("*.safetensors")):
            time.sleep(0.05)
        _stop(server)
        err = proc.communicate(timeout=120)[1]
        assert proc.returncode == 2, err
        last = err.strip().splitlines()[-1]
        assert f"the policy server at {meta['url']}" in last and "Traceback" not in err
        kept = len(list((killed / "episodes").glob("*.safetensors")))
        assert 1 <= kept < 4

        server = _serve(path, address)  # back, on another port: the address folder says which
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        _same_episodes(killed, local, 4)
    finally:
        _stop(server)
