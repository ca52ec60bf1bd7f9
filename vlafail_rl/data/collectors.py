"""Worker processes of collectors: how they start, how a Ctrl-C reaches them, how they close.

- :func:`worker_context`: workers forked from a preloaded fork server (or spawned);
- :func:`workers_without_sigint`: starting workers so that a Ctrl-C stops them cleanly;
- :func:`exit_with_parent`: a pool worker that ends when the process that started it dies;
- :func:`close_collector`: closing TorchRL collectors so that the interpreter can exit.

Closing. TorchRL 0.15's ``MultiSyncCollector.shutdown()`` stops the worker processes but not the
collector's weight-sync schemes (``SharedMemWeightSyncScheme``, the default one as well as one
passed in ``weight_sync_schemes``). A scheme shuts itself down only in ``__del__``, which for a
collector that lives until the end of the script runs during interpreter finalization: there
``SharedMemWeightSyncScheme.shutdown()`` puts ``"stop"`` on its multiprocessing instruction
queues, the first ``put`` starts the queue's feeder thread, and ``Thread.start()`` waits forever
for a thread that a finalizing interpreter no longer runs. The process hangs after the last
line of the script.

:func:`close_collector` shuts the collector down and then its schemes while the interpreter is
still fully alive (their queues are flushed and closed, and their ``__del__`` is a no-op
afterwards). Use it in place of ``collector.shutdown()`` for any collector you build::

    collector = MultiSyncCollector(makers, policy, frames_per_batch=..., total_frames=...)
    try:
        for batch in collector:
            ...
    finally:
        close_collector(collector)
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time
from collections.abc import Iterator
from typing import Any

from vlafail_rl.data.config import START_METHODS

__all__ = [
    "START_METHODS",
    "close_collector",
    "exit_with_parent",
    "worker_context",
    "workers_without_sigint",
]

logger = logging.getLogger(__name__)

WORKER_PRELOAD = (
    "__main__",  # as spawn does: functions of the user's script unpickle in the workers
    "torch",
    "tensordict",
    "torchrl.envs",
    "torchrl.collectors",
    "mani_skill.envs",
    "vlafail_rl.envs",
    "vlafail_rl.policies",
    "vlafail_rl.transforms",
    "vlafail_rl.data.collecting",
)
"""What the fork server imports once, before it forks any worker."""


def worker_context(start_method: str = "forkserver") -> Any:
    """The multiprocessing context worker processes start from.

    A spawned worker is a fresh interpreter that imports torch, TorchRL, ManiSkill and
    vlafail-rl before it builds its simulator: about 10 s on a 2-core machine, longer than a
    ten-episode suite takes to collect. With ``"forkserver"`` (the default, where the
    platform has it: Linux) one server process imports :data:`WORKER_PRELOAD` once, and
    every worker is forked from it, imports done, in well under a second. The server never
    builds a simulator, renders or runs torch, so no simulator state, renderer or thread pool
    crosses the fork; workers build their env after it, as spawned ones do, and collect the
    same episodes bit for bit. The server lives as long as this process. ``"spawn"`` (or a
    platform without fork servers) starts every worker fresh.

    Raises:
        ValueError: for another ``start_method``, naming the valid ones.
    """
    import multiprocessing as mp

    if start_method not in START_METHODS:
        raise ValueError(
            f"start_method must be one of {', '.join(START_METHODS)}; got {start_method!r}"
        )
    if start_method == "forkserver" and "forkserver" in mp.get_all_start_methods():
        from multiprocessing import forkserver

        if not _forkserver_running(forkserver):  # preloads count only before it starts
            mp.set_forkserver_preload(list(WORKER_PRELOAD))
        return mp.get_context("forkserver")
    return mp.get_context("spawn")


def _forkserver_running(forkserver: Any) -> bool:
    server = getattr(forkserver, "_forkserver", None)
    return getattr(server, "_forkserver_pid", None) is not None


def exit_with_parent(parent: int, poll_seconds: float = 1.0) -> None:
    """Ends this worker process soon after ``parent``, the process that started its pool,
    dies (killed or terminated, it cannot shut its pool down, and the workers would go on
    working as orphans). A worker forked from a fork server is that server's child, and the
    server lives as long as its children: so the watch is on ``parent`` itself, not on this
    process's parent."""
    server = os.getppid()

    def alive() -> bool:
        try:
            os.kill(parent, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # it exists, under another user (a reused pid)
            return True
        return os.getppid() == server  # a spawned worker's parent is ``parent``

    def watch() -> None:
        while alive():
            time.sleep(poll_seconds)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _weight_sync_schemes(collector: Any) -> list[Any]:
    """The weight-sync schemes a TorchRL collector holds (none for a plain local one)."""
    schemes = getattr(collector, "_weight_sync_schemes", None) or {}
    return list(schemes.values()) if isinstance(schemes, dict) else list(schemes)


def close_collector(collector: Any) -> None:
    """Shuts down a TorchRL collector and releases its weight-sync schemes.

    Safe to call more than once and on any collector (``Collector``, ``MultiSyncCollector``,
    ``MultiAsyncCollector``, ``RayCollector``); a scheme that fails to shut down is logged and
    does not stop the others from being released.

    Args:
        collector: the collector.

    Example:
        >>> class Stub:  # any object with shutdown(); a real collector in practice
        ...     def shutdown(self):
        ...         print("shut down")
        >>> close_collector(Stub())
        shut down
    """
    try:
        collector.shutdown()
    finally:
        for scheme in _weight_sync_schemes(collector):
            try:
                scheme.shutdown()
            except Exception as err:  # release the other schemes whatever happens
                logger.warning("could not shut down weight-sync scheme %r: %s", scheme, err)


@contextlib.contextmanager
def workers_without_sigint() -> Iterator[None]:
    """Starts worker processes (within the block) so that a Ctrl-C stops them cleanly.

    A Ctrl-C in a terminal goes to every process of the foreground group: workers that are
    still importing torch would each print a KeyboardInterrupt traceback, and a parent that
    gives up while they start leaves them failing on its removed semaphores. So within the
    block the fork and exec of each ``spawn`` start runs with SIGINT blocked (the child
    inherits the blocked signal mask across exec, so a Ctrl-C stays pending there and is
    never delivered, and nothing in the workers unblocks it), and an interrupt of this
    process is held back until the block ends, where it is raised as KeyboardInterrupt: the
    workers are started by then, and the collector's shutdown stops them.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    from multiprocessing import util

    held: list[int] = []

    def hold(signum: int, frame: Any) -> None:
        if not held:
            logger.warning("interrupted: stopping as soon as the workers have started")
        held.append(signum)

    spawnv = util.spawnv_passfds

    def spawnv_blocking_sigint(path: Any, args: Any, passfds: Any) -> int:
        # Blocked in this thread, not ignored: an ignored Ctrl-C that another thread of this
        # process (torch's, the progress bar's) dequeues is discarded, and was lost. Blocked,
        # it reaches ``hold`` through another thread or once unblocked here, while the child
        # inherits the blocked mask across fork and exec.
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            return spawnv(path, args, passfds)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)

    previous = signal.signal(signal.SIGINT, hold)
    util.spawnv_passfds = spawnv_blocking_sigint
    try:
        yield
    finally:
        util.spawnv_passfds = spawnv
        signal.signal(signal.SIGINT, previous)
    if held:
        if callable(previous):
            previous(signal.SIGINT, None)  # the command's own handler (it notes the interrupt)
        raise KeyboardInterrupt
