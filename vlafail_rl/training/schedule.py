"""The learning-rate schedule of the trainers: linear warm-up, then cosine decay to 0."""

from __future__ import annotations

import math

__all__ = ["warmup_cosine_lr"]


def warmup_cosine_lr(step: int, steps: int, lr: float, warmup: int) -> float:
    """The learning rate at ``step`` (0-based) of ``steps``: ``lr (k + 1) / warmup`` for the
    first ``warmup`` steps, then ``lr (1 + cos(pi p)) / 2`` with ``p`` the fraction of the
    remaining steps done.

    Example:
        >>> [round(warmup_cosine_lr(k, 10, 1.0, 2), 3) for k in (0, 1, 2, 6, 9)]
        [0.5, 1.0, 1.0, 0.5, 0.038]
    """
    if step < warmup:
        return lr * (step + 1) / warmup
    return lr * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, steps - warmup))))
