"""Replay scoring: add the sampling baselines (ACE, STAC, Diff) to stored scored episodes.

The baselines need many policy samples per step, far too slow to run live on this machine
(the paper scores them offline too). Each stored episode holds its observations and executed
chunks, so the policy can be re-queried on exactly what it saw:

- **ACE**: ``n`` sampled chunks per step, entropy on a grid whose cell size is ``ace_alpha``
  times the range of the executed chunks of the successful episodes in the calibration
  collection (FIPER's recipe);
- **STAC**: MMD between the ``n`` samples of consecutive steps' overlapping parts;
- **Diff**: flow-matching loss of the policy against its own executed chunk at ``n`` random
  (flow time, noise) pairs.

Scores are written back into each episode file (atomic rewrite; the other tensors are kept).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file
from tensordict import TensorDict

from vlafail_rl._io import OutputLock, atomic_write
from vlafail_rl._progress import progress as progress_bar
from vlafail_rl.data.rollouts import Episode, load_rollouts
from vlafail_rl.policies import (
    ChunkedPolicy,
    FlowPolicy,
    as_chunked_policy,
    load_chunked_policy,
    require,
    sample_chunks,
)

__all__ = ["ReplayContext", "episode_batch", "replay_scores", "score_rollouts"]


def episode_batch(policy: ChunkedPolicy, episode: Episode) -> TensorDict:
    """The policy's inputs at every stored step of an episode, ``[T, ...]``.

    Raises:
        ValueError: if the episode does not store an entry the policy reads.
    """
    missing = [k for k in policy.in_keys if k not in episode.steps]
    if missing:
        raise ValueError(
            f"episode {episode.index} ({episode.path}) stores no {missing}, which the policy "
            "reads: it cannot be replayed"
        )
    steps = {k: episode.steps[k] for k in policy.in_keys}
    return TensorDict(steps, batch_size=[next(iter(steps.values())).shape[0]])


@dataclass
class ReplayContext:
    """What a replay detector's function reads (see :mod:`vlafail_rl.detectors.registry`).

    Attributes:
        policy: the policy that collected the episode.
        batch: its inputs at every stored step ``[T, ...]``; chunks: the executed chunks
            ``[T, H, D]``; samples: policy samples per step; cell_size: ACE's grid cell size
            given directly (else ``calibration["ace"]``);
        generator: one generator per episode, consumed in registry order (shared samples
            first), so replayed scores do not depend on which other detectors run.
        calibration: what each calibrated replay detector's ``fit_from_calibration`` hook
            returned, by name (:func:`vlafail_rl.detectors.calibrate_replay`).
    """

    policy: ChunkedPolicy
    batch: TensorDict
    chunks: torch.Tensor
    samples: int
    cell_size: torch.Tensor | None
    generator: torch.Generator
    calibration: Mapping[str, Any] = field(default_factory=dict)
    _sampled: torch.Tensor | None = None

    def sampled(self) -> torch.Tensor:
        """``samples`` sampled chunks per step ``[T, n, H, D]``, drawn once and shared."""
        if self._sampled is None:
            self._sampled = sample_chunks(self.policy, self.batch, self.samples, self.generator)
        return self._sampled


def replay_scores(
    policy: ChunkedPolicy | FlowPolicy,
    episode: Episode,
    detectors: tuple[str, ...],
    samples: int,
    cell_size: torch.Tensor | None,
    seed: int,
    calibration: Mapping[str, Any] | None = None,
) -> dict[str, torch.Tensor]:
    """Replay-detector scores ``[T, 1]`` of one episode, from its stored inputs and chunks
    (``calibration``: the calibrated detectors' :func:`~vlafail_rl.detectors.calibrate_replay`).

    Raises:
        ValueError: for a detector that is not a registered replay detector, or one whose
            needed policy capability is missing.
    """
    from vlafail_rl.detectors import detectors as registered
    from vlafail_rl.detectors import get_detector

    policy = as_chunked_policy(policy)
    for name in detectors:
        if get_detector(name).kind != "replay":
            raise ValueError(f"{name!r} is not a replay detector")
    chosen = [d for d in registered("replay") if d.name in detectors]
    for d in chosen:
        for capability in d.needs:
            require(policy, capability, f"the {d.title} detector")
    ctx = ReplayContext(
        policy,
        episode_batch(policy, episode),
        episode.steps["chunk"],
        samples,
        cell_size,
        torch.Generator().manual_seed(seed),
        dict(calibration or {}),
    )
    if any(d.uses_samples for d in chosen):
        ctx.sampled()  # the shared samples are drawn first, whatever runs after them
    out = {d.name: d.replay(ctx).reshape(-1, 1) for d in chosen}
    return {k: v.float().contiguous() for k, v in out.items()}


def score_rollouts(
    rollouts: str | Path,
    ckpt: str | Path,
    detectors: tuple[str, ...] | None = None,
    samples: int = 32,
    ace_alpha: float = 0.1,
    calibration: str | Path | None = None,
    seed: int = 0,
    progress: bool = True,
    cell_size: torch.Tensor | None = None,
) -> int:
    """Adds baseline scores to every episode of ``rollouts``; returns how many were scored.

    ACE's cell size comes from ``cell_size`` if given, else from the successful episodes of
    ``calibration`` (default: the rollouts themselves) and ``ace_alpha``.

    Raises:
        ValueError: for an unknown detector, a checkpoint other than the one that collected
            the rollouts, or calibration rollouts without a successful episode.
    """
    from vlafail_rl.detectors import calibrate_replay, detector_names, get_detector

    if samples < 2:
        raise ValueError(f"samples must be >= 2 (the baselines compare samples), got {samples}")
    valid = detector_names("replay")
    detectors = tuple(valid if detectors is None else detectors)
    unknown = sorted(set(detectors) - set(valid))
    if unknown:
        raise ValueError(f"unknown replay detectors {unknown}; valid: {', '.join(valid)}")
    policy, meta = load_chunked_policy(ckpt)
    episodes = load_rollouts(rollouts)
    for e in episodes:
        if e.meta.get("fingerprint") != meta["fingerprint"]:
            raise ValueError(
                f"episode {e.index} of {rollouts} was collected by checkpoint "
                f"{e.meta.get('fingerprint')!r}, not {meta['fingerprint']!r}"
            )
    fitted: dict[str, Any] = {}
    uncalibrated = [d for d in detectors if not (d == "ace" and cell_size is not None)]
    if any(get_detector(d).fit_from_calibration for d in uncalibrated):
        calib = load_rollouts(calibration or rollouts)
        fitted = calibrate_replay(uncalibrated, calib, {"ace_alpha": ace_alpha})
    with OutputLock(rollouts, "vlafail score"):
        for e in progress_bar(episodes, desc="replay baselines", unit="ep", enabled=progress):
            scores = replay_scores(policy, e, detectors, samples, cell_size, seed + e.index, fitted)
            tensors = {**e.steps, **scores}
            meta = {**e.meta, "baseline_samples": str(samples)}
            # back into the very file it was read from (its index is its file name)
            atomic_write(e.path, lambda tmp, t=tensors, m=meta: save_file(t, str(tmp), metadata=m))
    return len(episodes)
