"""Floating-point settings the heavy loops run under."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["flush_denormals"]


@contextmanager
def flush_denormals() -> Iterator[bool]:
    """Runs the block with denormal floats flushed to zero on the CPU, then turns that off.

    Trained image encoders produce denormals (a peaked spatial softmax underflows), and CPU
    arithmetic on them is slow: one training step of the default image encoder took 0.70 s
    with them and 0.24 s flushed (batch 128 at 64 x 64, one thread; docs/envs.md). Values
    below about 1e-38 become 0, which changes no result that matters. torch has no getter for
    the setting, so it is left off afterwards (torch's default).

    Yields:
        Whether this CPU supports flushing (x86 with SSE3; otherwise nothing changes).

    Example:
        >>> with flush_denormals() as supported:
        ...     tiny = torch.tensor([1e-40]) * 1.0
        >>> bool(tiny == 0) == supported
        True
    """
    supported = torch.set_flush_denormal(True)
    try:
        yield supported
    finally:
        if supported:
            torch.set_flush_denormal(False)
