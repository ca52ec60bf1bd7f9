"""The built-in live detectors' transforms, as the detector registry builds them.

The registry (:mod:`vlafail_rl.detectors.registry`, pure Python) names these factories by
import path, so that it imports no TorchRL code; collection calls
:meth:`~vlafail_rl.detectors.registry.Detector.live_transform`, which imports them.
"""

from __future__ import annotations

from vlafail_rl.detectors import LiveContext
from vlafail_rl.transforms.scores import ACCScore, LLMDScore

__all__ = ["acc_transform", "llmd_transform"]


def llmd_transform(ctx: LiveContext) -> LLMDScore:
    """LLMD's transform on the collection's statistics."""
    return LLMDScore(ctx.llmd_stats)


def acc_transform(ctx: LiveContext) -> ACCScore:
    """ACC's transform with the collection's ACC settings (``ctx.acc``, an ``ACCConfig``)."""
    cfg = ctx.acc
    assert cfg is not None  # LiveContext fills it in
    return ACCScore.from_config(cfg)
