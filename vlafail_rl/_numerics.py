"""Floating-point settings the heavy loops run under."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["flush_denormals", "flush_denormals_in_process"]


@contextmanager
def flush_denormals() -> Iterator[bool]:
    """Runs the block with denormal floats flushed to zero on the CPU, then turns that off.

    Training an image encoder produces denormals (the backward pass of its GELUs, for very
    negative inputs), and CPU arithmetic on them is slow: one training step of the default
    image encoder took 1.25 s with them and 0.23 s flushed (batch 128 at 64 x 64, one
    thread; ``benchmarks/bench_denormals.py``). Values below about 1e-38 become 0, which
    changes no result that matters. The setting the thread had before is restored after.

    The setting is per thread (the x86 MXCSR register): it covers the calling thread, and
    threads started later inherit it, but threads of torch's pool started earlier in the
    process do not. The ``vlafail`` commands therefore call
    :func:`flush_denormals_in_process` before any work, so every thread of theirs flushes.

    Yields:
        Whether this CPU supports flushing (x86 with SSE3; otherwise nothing changes).

    Example:
        >>> with flush_denormals() as supported:
        ...     tiny = torch.tensor([1e-40]) * 1.0
        >>> bool(tiny == 0) == supported
        True
    """
    before = _flushing()
    _cache_float_limits()
    supported = torch.set_flush_denormal(True)
    try:
        yield supported
    finally:
        if supported and not before:
            torch.set_flush_denormal(False)


def _flushing() -> bool:
    """Whether the calling thread flushes denormals (torch has no getter: one is made)."""
    return bool(torch.tensor([1e-40]) * 1.0 == 0)


def flush_denormals_in_process() -> bool:
    """Flushes denormals in the calling thread for good, and so in every thread it starts
    afterwards (torch's pool, if not yet started): what an application calls first thing.

    Returns:
        Whether this CPU supports flushing.
    """
    _cache_float_limits()
    return torch.set_flush_denormal(True)


def _cache_float_limits() -> None:
    """Has numpy compute its float limits now: computed while flushing, they make it warn
    that the smallest subnormal is zero."""
    import numpy as np

    for dtype in (np.float16, np.float32, np.float64):
        np.finfo(dtype)
