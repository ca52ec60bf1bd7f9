"""Closing TorchRL collectors so that the interpreter can exit.

TorchRL 0.15's ``MultiSyncCollector.shutdown()`` stops the worker processes but not the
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

import logging
from typing import Any

__all__ = ["close_collector"]

logger = logging.getLogger(__name__)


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
