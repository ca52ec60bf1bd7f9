"""Receding-horizon chunks and their predicted absolute end-effector positions.

ACC compares consecutive chunks in absolute end-effector position space. A policy acting in an
absolute pose mode predicts those positions directly; one acting in a delta mode predicts
position increments, which are integrated from the end-effector position at query time:
``p_i = p_query + sum_{j <= i} scale * clip(a_j[:3], -1, 1)`` (ManiSkill's normalised delta
actions map ``[-1, 1]`` linearly onto ``[pos_lower, pos_upper]``, +-0.1 m for the Panda; the
deltas are in the robot base frame, which is world-aligned in the tabletop tasks).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = [
    "ABSOLUTE_POSITION_MODES",
    "DELTA_POSITION_MODES",
    "ChunkConfig",
    "chunk_to_ee_positions",
]

ABSOLUTE_POSITION_MODES = frozenset({"pd_ee_pose"})
DELTA_POSITION_MODES = frozenset(
    {"pd_ee_delta_pos", "pd_ee_delta_pose", "pd_ee_target_delta_pos", "pd_ee_target_delta_pose"}
)


@dataclass(frozen=True)
class ChunkConfig:
    """Receding-horizon execution: the policy predicts H actions, the first R are executed.

    Args:
        chunk_length: H, actions per predicted chunk.
        executed: R, actions executed before the next query (``1 <= R < H``, so that
            consecutive chunks overlap, as ACC needs).

    Example:
        >>> ChunkConfig(16, 8).overlap
        8
        >>> ChunkConfig(8, 8)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: executed (R=8) must be smaller than the chunk length (H=8) ...
    """

    chunk_length: int = 16
    executed: int = 8

    def __post_init__(self) -> None:
        for name in ("chunk_length", "executed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.executed >= self.chunk_length:
            raise ValueError(
                f"executed (R={self.executed}) must be smaller than the chunk length "
                f"(H={self.chunk_length}) so that consecutive chunks overlap"
            )

    @property
    def overlap(self) -> int:
        """H - R, the actions two consecutive chunks share."""
        return self.chunk_length - self.executed

    @property
    def horizon(self) -> int:
        """Deprecated name of :attr:`chunk_length` (it also meant the episode length)."""
        import warnings

        warnings.warn(
            "ChunkConfig.horizon is deprecated; use chunk_length", DeprecationWarning, stacklevel=2
        )
        return self.chunk_length


def chunk_to_ee_positions(
    chunk: torch.Tensor,
    ee_pos: torch.Tensor,
    control_mode: str,
    delta_scale: float | torch.Tensor = 0.1,
) -> torch.Tensor:
    """Predicted absolute end-effector positions of a chunk, ``[..., H, D]`` -> ``[..., H, 3]``.

    Args:
        chunk: the predicted actions; the first three dimensions are the position part.
        ee_pos: ``[..., 3]`` end-effector position at query time (delta modes start here).
        control_mode: the ManiSkill control mode the actions are in.
        delta_scale: metres per unit of normalised delta action (scalar or ``[3]``).

    Raises:
        ValueError: for a control mode without a position conversion (joint-space modes) or
            mismatched shapes.

    Example:
        >>> chunk = torch.tensor([[1.0, 0.0, 0.0, 1.0], [1.0, 0.0, -0.5, 1.0]])
        >>> chunk_to_ee_positions(chunk, torch.zeros(3), "pd_ee_delta_pos").tolist()
        [[0.10000000149011612, 0.0, 0.0], [0.20000000298023224, 0.0, -0.05000000074505806]]
    """
    if chunk.ndim < 2 or chunk.shape[-1] < 3:
        raise ValueError(f"chunk must have shape [..., H, D>=3], got {tuple(chunk.shape)}")
    if ee_pos.shape[-1] != 3 or ee_pos.shape[:-1] != chunk.shape[:-2]:
        raise ValueError(
            f"ee_pos must have shape {(*chunk.shape[:-2], 3)} to match the chunk "
            f"{tuple(chunk.shape)}, got {tuple(ee_pos.shape)}"
        )
    pos = chunk[..., :3]
    if control_mode in ABSOLUTE_POSITION_MODES:
        return pos.clone()
    if control_mode in DELTA_POSITION_MODES:
        scale = torch.as_tensor(delta_scale, dtype=chunk.dtype, device=chunk.device)
        steps = pos.clamp(-1.0, 1.0) * scale
        return ee_pos.to(chunk.dtype).unsqueeze(-2) + steps.cumsum(dim=-2)
    raise ValueError(
        f"control mode {control_mode!r} has no absolute end-effector position conversion; "
        f"use one of {sorted(ABSOLUTE_POSITION_MODES | DELTA_POSITION_MODES)}"
    )
