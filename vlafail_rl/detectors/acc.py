"""ACC: action chunk consistency under receding-horizon control.

Consecutive chunks ``a^{k-1}, a^k`` in ``R^{H x D}`` (absolute end-effector positions; delta
actions integrated first) overlap in ``O <= H - R`` actions when ``R`` actions are executed per
step. With 1-based ``i``:

- ``v^k_d = max(max_{i<=O} a^k_{i,d} - min_{i<=O} a^k_{i,d}, v_min)`` (1 when
  ``velocity_norm=False``, the ablation);
- ``raw^k = (1/D)(1/O) sum_d (1/v^k_d) sum_{i=1..O} |a^{k-1}_{R+i,d} - a^k_{i,d}|``,
  ``raw^0 = 0``;
- ``s^0 = 0``, ``s^k = ema s^{k-1} + (1 - ema) raw^k`` (``ema = 0.9``, the paper's alpha): the
  equation as written (``start="zero"``, the default). Started at 0, the average reaches only
  ``1 - ema^k`` of its level after ``k`` queries (72% after 12 queries at 0.9);
  ``start="debiased"`` reports ``s^k / (1 - ema^k)`` instead (``k >= 1``; 0 at ``k = 0``),
  the weighted mean of ``raw^1 .. raw^k``.

Two forms compute the same numbers: :func:`acc_scores` over whole episodes (batched over any
leading dimensions), and :class:`ACCState` with :func:`acc_step`, one policy query at a time
with explicit per-env state, for the online TorchRL transform. Binding definition:
``docs/method.md``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch

from vlafail_rl._validation import check_float_tensor
from vlafail_rl.detectors.acc_config import EMA_STARTS, ACCConfig

__all__ = [
    "EMA_STARTS",
    "ACCConfig",
    "ACCState",
    "acc_raw",
    "acc_scores",
    "acc_step",
    "acc_update",
    "vmin_from_demos",
]


def _raw_pair(prev: torch.Tensor, cur: torch.Tensor, cfg: ACCConfig, overlap: int) -> torch.Tensor:
    """Raw ACC of ``cur`` against ``prev``; both ``[..., H, D]`` -> ``[...]``."""
    r = cfg.executed
    head = cur[..., :overlap, :]
    err = (prev[..., r : r + overlap, :] - head).abs().mean(dim=-2)  # [..., D]
    if cfg.velocity_norm:
        speed = (head.amax(dim=-2) - head.amin(dim=-2)).clamp_min(cfg.v_min)
        err = err / speed
    return err.mean(dim=-1)


def acc_raw(chunks: torch.Tensor, config: ACCConfig) -> torch.Tensor:
    """Unsmoothed ACC per step, ``[..., T, H, D]`` -> ``[..., T]`` (``raw^0 = 0``)."""
    check_float_tensor(chunks, "chunks", 3, "[..., T, H, D]")
    overlap = config.resolve_overlap(chunks.shape[-2])
    raw = torch.zeros(chunks.shape[:-2], dtype=chunks.dtype, device=chunks.device)
    if chunks.shape[-3] > 1:
        raw[..., 1:] = _raw_pair(chunks[..., :-1, :, :], chunks[..., 1:, :, :], config, overlap)
    return raw


def acc_scores(
    chunks: torch.Tensor,
    executed: int,
    overlap: int | None = None,
    v_min: float = ACCConfig.v_min,
    ema: float = ACCConfig.ema,
    velocity_norm: bool = True,
    start: str = ACCConfig.start,
    *,
    alpha: float | None = None,
) -> torch.Tensor:
    """Smoothed ACC scores of consecutive chunks of an episode.

    Args:
        chunks: ``[..., T, H, D]`` consecutive predicted chunks in absolute positions; leading
            dimensions batch episodes or envs (T >= 1).
        executed: R, actions executed per step.
        overlap: O, compared actions; defaults to ``H - R``.
        v_min: the velocity clamp (this default is the function's only; the pipeline's
            v_min comes from its demonstration rule).
        ema: the smoothing factor (the paper's alpha); 0 returns the raw scores.
        velocity_norm: divide by the clamped per-dimension range of each chunk's overlap.
        start: ``"zero"`` (``s^0 = 0``, the default) or ``"debiased"`` (``s^k / (1 -
            ema^k)``).
        alpha: deprecated name of ``ema`` (until 0.3).

    Returns:
        ``[..., T]`` scores, in the dtype of ``chunks``.

    Raises:
        ValueError: on ``executed >= H``, ``overlap > H - executed``, a bad ``ema`` or
            ``v_min``, non-floating or non-finite chunks, or a wrong shape.

    Example:
        >>> t = torch.arange(12.0).reshape(12, 1).expand(12, 3)  # a straight line
        >>> chunks = torch.stack([t[k : k + 4] for k in range(0, 8, 2)])  # R = 2, H = 4
        >>> acc_scores(chunks, executed=2).tolist()
        [0.0, 0.0, 0.0, 0.0]
    """
    if alpha is not None:
        warnings.warn(
            "acc_scores(alpha=...) is deprecated and will be removed in 0.3; use ema=",
            DeprecationWarning,
            stacklevel=2,
        )
        ema = alpha
    cfg = ACCConfig(executed, overlap, v_min, ema, velocity_norm, start)
    raw = acc_raw(chunks, cfg)
    if cfg.ema == 0.0:
        return raw
    out = torch.empty_like(raw)
    prev = torch.zeros_like(raw[..., 0])
    for k in range(raw.shape[-1]):
        prev = cfg.ema * prev + (1.0 - cfg.ema) * raw[..., k]
        out[..., k] = prev
    if cfg.start == "debiased" and out.shape[-1] > 1:
        k = torch.arange(1, out.shape[-1], dtype=out.dtype, device=out.device)
        out[..., 1:] = out[..., 1:] / (1.0 - cfg.ema**k)
    return out


@dataclass
class ACCState:
    """Per-env state of the incremental ACC: the previous chunk and the smoothed score.

    Buffers are allocated once (:meth:`zeros`) and updated in place by :func:`acc_step`. (The
    TorchRL transform carries the same state in the tensordict instead and calls
    :func:`acc_update`.)

    Attributes:
        prev_chunk: ``[B, H, D]`` last chunk seen by each env.
        smoothed: ``[B]`` current EMA score.
        has_prev: ``[B]`` whether each env has a previous chunk since its last reset.
        steps: ``[B]`` queries since the last reset (for the debiased start).
    """

    prev_chunk: torch.Tensor
    smoothed: torch.Tensor
    has_prev: torch.Tensor
    steps: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.steps is None:
            self.steps = torch.zeros_like(self.smoothed)

    @classmethod
    def zeros(
        cls,
        batch_size: int,
        horizon: int,
        dim: int,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> ACCState:
        return cls(
            prev_chunk=torch.zeros(batch_size, horizon, dim, dtype=dtype, device=device),
            smoothed=torch.zeros(batch_size, dtype=dtype, device=device),
            has_prev=torch.zeros(batch_size, dtype=torch.bool, device=device),
        )

    def reset_(self, mask: torch.Tensor | None = None) -> None:
        """Clears the state of the envs where ``mask`` is True (all envs when None)."""
        if mask is None:
            self.smoothed.zero_()
            self.has_prev.fill_(False)
            self.steps.zero_()
            return
        mask = mask.reshape(-1).to(self.has_prev.device)
        if mask.shape != self.has_prev.shape:
            raise ValueError(
                f"reset mask has {mask.numel()} entries but the state holds "
                f"{self.has_prev.numel()} envs"
            )
        self.smoothed.masked_fill_(mask, 0.0)
        self.has_prev.masked_fill_(mask, False)
        self.steps.masked_fill_(mask, 0.0)


def acc_update(
    prev_chunk: torch.Tensor,
    smoothed: torch.Tensor,
    queries: torch.Tensor,
    chunk: torch.Tensor,
    config: ACCConfig,
    has_prev: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One policy query of ACC for a batch of envs, as a pure function of the carried state.

    Args:
        prev_chunk: ``[B, H, D]`` each env's previous chunk (any values where ``queries`` is 0).
        smoothed: ``[B]`` the EMA after the previous query (0 after a reset).
        queries: ``[B]`` queries since the env's reset (0: no previous chunk, so ``raw = 0``,
            as ``raw^0``); any numeric dtype.
        chunk: ``[B, H, D]`` the chunk each env just predicted.
        config: the ACC hyperparameters.
        has_prev: ``[B]`` bool, whether each env has a previous chunk (default
            ``queries > 0``).

    Returns:
        ``(raw, new_smoothed, score)``, each ``[B]``: the raw disagreement, the EMA to carry
        to the next query, and the score (the EMA, divided by ``1 - ema^k`` with
        ``start="debiased"``). Nothing is modified in place; ``score`` never shares storage
        with ``new_smoothed``.

    Example:
        >>> cfg = ACCConfig(executed=2)
        >>> line = torch.arange(6.0).reshape(6, 1).expand(6, 3)
        >>> raw, ema, score = acc_update(line[None, 0:4], torch.zeros(1), torch.ones(1),
        ...                              line[None, 2:6], cfg)
        >>> float(raw), float(score)
        (0.0, 0.0)
    """
    check_float_tensor(chunk, "chunks", 3, "[B, H, D]")
    if prev_chunk.numel() != chunk.numel():
        raise ValueError(
            f"chunk has shape {tuple(chunk.shape)} but the ACC state holds "
            f"{tuple(prev_chunk.shape)}"
        )
    n = chunk.shape[0]
    overlap = config.resolve_overlap(chunk.shape[-2])
    steps = queries.reshape(n)
    raw = _raw_pair(prev_chunk.reshape(chunk.shape), chunk, config, overlap)
    raw = torch.where(steps > 0 if has_prev is None else has_prev, raw, torch.zeros_like(raw))
    new = smoothed.reshape(n).to(chunk.dtype).mul(config.ema).add_(raw, alpha=1.0 - config.ema)
    if config.start == "debiased" and config.ema > 0.0:
        # query k of the episode (0-based) is debiased by 1 - ema^k; k = 0 scores 0 anyway
        k = steps.to(new.dtype)
        bias = 1.0 - torch.pow(torch.full_like(k, config.ema), k)
        score = torch.where(k > 0, new / bias.clamp_min(1e-12), new)
    else:
        score = new.clone()
    return raw, new, score


def acc_step(
    state: ACCState, chunk: torch.Tensor, config: ACCConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """One policy query of ACC for a batch of envs, updating ``state`` in place
    (:func:`acc_update` on an :class:`ACCState`).

    Envs without a previous chunk (first step after a reset) get ``raw = 0``, as ``raw^0``.

    Args:
        state: the per-env state (see :class:`ACCState`).
        chunk: ``[B, H, D]`` the chunk each env just predicted.
        config: the ACC hyperparameters.

    Returns:
        ``(raw, smoothed)``, each ``[B]``.

    Example:
        >>> cfg = ACCConfig(executed=2)
        >>> state = ACCState.zeros(batch_size=1, horizon=4, dim=3)
        >>> line = torch.arange(8.0).reshape(8, 1).expand(8, 3)
        >>> [float(acc_step(state, line[None, k : k + 4], cfg)[1]) for k in (0, 2, 4)]
        [0.0, 0.0, 0.0]
    """
    check_float_tensor(chunk, "chunks", 3, "[B, H, D]")
    if chunk.shape != state.prev_chunk.shape:
        raise ValueError(
            f"chunk has shape {tuple(chunk.shape)} but the ACC state holds "
            f"{tuple(state.prev_chunk.shape)}"
        )
    raw, smoothed, out = acc_update(
        state.prev_chunk, state.smoothed, state.steps, chunk, config, has_prev=state.has_prev
    )
    state.smoothed.copy_(smoothed)
    state.prev_chunk.copy_(chunk)
    state.has_prev.fill_(True)
    state.steps.add_(1.0)
    return raw, out


def vmin_from_demos(
    positions: list[torch.Tensor] | torch.Tensor,
    chunk_length: int,
    executed: int,
    lengths: list[int] | torch.Tensor | None = None,
    quantile: float = 0.5,
    motion: float = 5e-3,
) -> float:
    """ACC's ``v_min`` from the demonstrations alone: the typical per-dimension motion over an
    overlap window while the robot moves.

    The rule (``docs/method.md``): cut each demonstration's end-effector path ``p_0 ..
    p_{L-1}`` into the windows a receding-horizon execution compares, ``O = H - R``
    consecutive positions starting every ``R`` steps (``p_{jR} .. p_{jR+O-1}``); keep the
    windows in which the robot moves (some dimension spans more than ``motion`` metres); return
    the ``quantile`` of the per-dimension spans ``max - min`` of the kept windows. Nothing
    but demonstrations enters, so test rollouts cannot move it.

    Args:
        positions: per demo ``[L, 3]`` end-effector positions, or ``[N, T, 3]``.
        chunk_length: H; executed: R (``1 <= R < H``).
        lengths: per demo, the steps before padding (default: all of them).
        quantile: which quantile of the spans (0.5: the median).
        motion: metres a window must span in some dimension to count as moving.

    Raises:
        ValueError: on bad arguments, or when no window of any demonstration moves.

    Example:
        >>> path = torch.zeros(40, 3, dtype=torch.float64)
        >>> path[:, 0] = torch.arange(40, dtype=torch.float64) * 0.01  # 1 cm a step along x
        >>> vmin_from_demos([path], chunk_length=16, executed=8, quantile=1.0)  # 7 steps x 1 cm
        0.07
    """
    if not 1 <= executed < chunk_length:
        raise ValueError(f"need 1 <= executed < chunk_length, got R={executed}, H={chunk_length}")
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile must lie in [0, 1], got {quantile!r}")
    if not motion > 0:
        raise ValueError(f"motion must be a positive number of metres, got {motion!r}")
    demos = list(positions.unbind(0)) if isinstance(positions, torch.Tensor) else list(positions)
    if lengths is not None:
        demos = [d[: int(n)] for d, n in zip(demos, lengths, strict=True)]
    overlap = chunk_length - executed
    spans = []
    for d in demos:
        d = torch.as_tensor(d, dtype=torch.float64)
        if d.ndim != 2:
            raise ValueError(f"each demo's positions must be [L, D], got {tuple(d.shape)}")
        if d.shape[0] < overlap:
            continue
        windows = d.unfold(0, overlap, executed)  # [W, D, O]
        span = windows.amax(-1) - windows.amin(-1)  # [W, D]
        spans.append(span[span.amax(-1) > motion])
    moving = torch.cat(spans) if spans else torch.empty(0, 3, dtype=torch.float64)
    if moving.numel() == 0:
        raise ValueError(
            f"found no motion in the demonstrations: no overlap window of {overlap} steps spans "
            f"more than motion={motion} m in any dimension; check the positions (metres) or "
            "lower motion"
        )
    return round(float(torch.quantile(moving.flatten(), quantile)), 12)
