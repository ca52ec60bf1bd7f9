"""close_collector: a script with a MultiSyncCollector over real ManiSkill workers exits;
workers_without_sigint: a Ctrl-C while workers start is held, not lost."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading

import pytest

pytestmark = pytest.mark.slow

EXIT_TIMEOUT_S = 120  # the whole script: two workers start, one batch, close, exit

SCRIPT = textwrap.dedent(
    """
    import functools
    import sys

    import torch
    from tensordict.nn import TensorDictModule
    from torchrl.collectors import MultiSyncCollector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    from vlafail_rl.data.collectors import close_collector
    from vlafail_rl.envs import ChunkConfig, ManiSkillEnv

    if __name__ == "__main__":
        make = functools.partial(
            ManiSkillEnv, "PickCube", chunk=ChunkConfig(16, 8), episode_length=16, seed=0
        )
        net = torch.nn.Sequential(
            torch.nn.Linear(42, 64), torch.nn.Unflatten(-1, (16, 4)), torch.nn.Tanh()
        )
        policy = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
        kwargs = {}
        if sys.argv[1] == "atomic":  # as vlafail_rl.data.rollouts builds it
            kwargs["weight_sync_schemes"] = {"policy": SharedMemWeightSyncScheme(atomic=True)}
        collector = MultiSyncCollector(
            [make, make], policy, frames_per_batch=4, total_frames=4, **kwargs
        )
        for batch in collector:
            print("batch", tuple(batch.shape), flush=True)
        close_collector(collector)
        close_collector(collector)  # a second call is harmless
        print("end of script", flush=True)
    """
)


@pytest.mark.parametrize("scheme", ["atomic", "default"])
def test_multisync_collector_script_exits_after_close_collector(scheme):
    try:
        done = subprocess.run(
            [sys.executable, "-c", SCRIPT, scheme],
            capture_output=True,
            text=True,
            timeout=EXIT_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired as err:
        out = (err.stdout or b"").decode() if isinstance(err.stdout, bytes) else err.stdout
        pytest.fail(f"the script did not exit within {EXIT_TIMEOUT_S} s; stdout: {out}")
    assert done.returncode == 0, done.stderr[-4000:]
    assert "batch (2, 2)" in done.stdout and "end of script" in done.stdout


def test_worker_start_methods_are_validated_and_the_fork_server_preloads():
    import multiprocessing as mp

    from vlafail_rl.data.collectors import WORKER_PRELOAD, worker_context
    from vlafail_rl.data.config import CollectConfig

    with pytest.raises(
        ValueError, match="start_method must be one of forkserver, spawn; got 'fork'"
    ):
        worker_context("fork")
    with pytest.raises(ValueError, match="start_method must be 'forkserver' or 'spawn', got 'x'"):
        CollectConfig(ckpt="c", stats="s", start_method="x")
    assert worker_context("spawn").get_start_method() == "spawn"
    ctx = worker_context()
    if "forkserver" not in mp.get_all_start_methods():  # not Linux: spawned workers
        assert ctx.get_start_method() == "spawn"
        return
    assert ctx.get_start_method() == "forkserver"
    from multiprocessing import forkserver

    server = forkserver._forkserver
    if server._forkserver_pid is None:  # not started yet in this process: it will preload
        assert server._preload_modules == list(WORKER_PRELOAD)


CHILD_REPORTS_SIGINT = (  # exit 7: the worker starts with SIGINT blocked
    "import signal, sys; sys.exit(7 if signal.SIGINT in signal.pthread_sigmask(0, []) else 1)"
)


def test_a_ctrl_c_while_a_worker_is_forked_is_held_not_lost(monkeypatch):
    """The failure prevented (a CI run): a Ctrl-C that arrived while a ``spawn`` worker was
    being forked was discarded, since SIGINT was ignored for the fork and another thread took
    it, and the collection ran to its end with exit 0. The Ctrl-C is sent from inside the
    fork wrapper, so it lands in that window every time, with a second thread running as in
    the command; the child is a real process."""
    from multiprocessing import util

    from vlafail_rl.data.collectors import workers_without_sigint

    real = util.spawnv_passfds

    def spawn_during_a_ctrl_c(path, args, passfds):
        os.kill(os.getpid(), signal.SIGINT)  # what the terminal sends, mid-fork
        return real(path, args, passfds)

    monkeypatch.setattr(util, "spawnv_passfds", spawn_during_a_ctrl_c)
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)  # torch's threads, in the command
    other.start()
    status = None
    with pytest.raises(KeyboardInterrupt), workers_without_sigint():
        args = [os.fsencode(a) for a in (sys.executable, "-c", CHILD_REPORTS_SIGINT)]
        pid = util.spawnv_passfds(args[0], args, ())
        _, status = os.waitpid(pid, 0)
    stop.set()
    assert status is not None and os.waitstatus_to_exitcode(status) == 7  # child: ignored
    assert util.spawnv_passfds is spawn_during_a_ctrl_c  # the wrapper is undone
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, set())
