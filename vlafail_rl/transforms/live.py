"""The built-in live detectors' transforms, as the detector registry builds them.

The registry (:mod:`vlafail_rl.detectors.registry`, pure Python) names these factories by
import path, so that it imports no TorchRL code; collection calls
:meth:`~vlafail_rl.detectors.registry.Detector.live_transform`, which imports them.
"""

from __future__ import annotations

from typing import Any

from vlafail_rl.detectors import LiveContext
from vlafail_rl.transforms.scores import ACCScore, LLMDScore

__all__ = ["acc_transform", "llmd_transform"]


def llmd_transform(ctx: LiveContext) -> LLMDScore:
    """LLMD's transform on the collection's statistics."""
    return LLMDScore(ctx.llmd_stats)


def acc_transform(ctx: LiveContext) -> ACCScore:
    """ACC's transform with the collection's ACC settings (``v_min``, ``ema``, ``start``)."""
    s: dict[str, Any] = ctx.acc_settings
    return ACCScore(
        executed=ctx.executed,
        v_min=s.get("v_min", 1e-3),
        ema=s.get("ema", 0.9),
        start=s.get("start", "zero"),
    )
