"""ACC's hyperparameters, :class:`ACCConfig`: the one place their defaults are written.

Pure Python (no torch), so that the configs the command line builds its help from (the
pipeline's ``acc`` settings, the collection's) can name ACC's defaults without loading torch;
:mod:`vlafail_rl.detectors.acc` re-exports it beside the scores it parameterises.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

__all__ = ["EMA_STARTS", "ACCConfig"]

EMA_STARTS = ("zero", "debiased")


@dataclass(frozen=True)
class ACCConfig:
    """ACC hyperparameters, validated on construction.

    Args:
        executed: R, actions executed per policy query (``1 <= R < H``).
        overlap: O, compared actions (``1 <= O <= H - R``); None means ``H - R``.
        v_min: the velocity clamp (> 0 when ``velocity_norm``); 1e-3 by default (the
            pipeline's v_min comes from its demonstration rule).
        ema: the smoothing factor in ``[0, 1)`` (the paper's alpha): the weight of the
            previous smoothed score; 0 gives the raw scores.
        velocity_norm: divide by the clamped per-dimension range (the paper's ACC).
        start: ``"zero"`` (the EMA starts at 0, as the paper's equation) or ``"debiased"``
            (divided by ``1 - ema^k``).

    The class attributes (``ACCConfig.v_min``, ``ACCConfig.ema``, ``ACCConfig.start``) are the
    defaults: the pipeline's and the collection's settings read them instead of repeating them.
    """

    executed: int
    overlap: int | None = None
    v_min: float = 1e-3
    ema: float = 0.9
    velocity_norm: bool = True
    start: str = "zero"

    @property
    def alpha(self) -> float:
        """Deprecated name of :attr:`ema` (``alpha`` names the conformal level only)."""
        warnings.warn(
            "ACCConfig.alpha is deprecated and will be removed in 0.3; use ACCConfig.ema",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.ema

    def __post_init__(self) -> None:
        if isinstance(self.executed, bool) or not isinstance(self.executed, int):
            raise ValueError(f"executed must be an int, got {self.executed!r}")
        if self.executed < 1:
            raise ValueError(f"executed (R) must be >= 1, got {self.executed}")
        if self.overlap is not None and (not isinstance(self.overlap, int) or self.overlap < 1):
            raise ValueError(f"overlap (O) must be an int >= 1 or None, got {self.overlap!r}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"ema (ACC's smoothing factor) must lie in [0, 1), got {self.ema!r}")
        if self.velocity_norm and not self.v_min > 0.0:
            raise ValueError(f"v_min must be > 0 with velocity normalisation, got {self.v_min!r}")
        if self.start not in EMA_STARTS:
            raise ValueError(f"start must be one of {EMA_STARTS}, got {self.start!r}")

    def resolve_overlap(self, horizon: int) -> int:
        """O for chunks of length ``horizon`` (H), after checking ``R < H`` and ``O <= H - R``."""
        if self.executed >= horizon:
            raise ValueError(
                f"executed (R={self.executed}) must be smaller than the chunk length "
                f"(H={horizon}): with R >= H consecutive chunks do not overlap"
            )
        overlap = horizon - self.executed if self.overlap is None else self.overlap
        if overlap > horizon - self.executed:
            raise ValueError(
                f"overlap (O={overlap}) exceeds H - R = {horizon} - {self.executed} = "
                f"{horizon - self.executed}, the number of predicted but unexecuted actions"
            )
        return overlap
