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

from pathlib import Path

import torch
from safetensors.torch import save_file
from tensordict import TensorDict
from tqdm.auto import tqdm

from vlafail_rl._io import OutputLock, atomic_write
from vlafail_rl.data.rollouts import Episode, load_rollouts
from vlafail_rl.detectors import ace_cell_size, ace_scores, stac_scores
from vlafail_rl.policies import (
    ChunkedFlowPolicy,
    ChunkedPolicy,
    as_chunked_policy,
    load_chunked_policy,
    require,
    sample_chunks,
)

__all__ = ["BASELINES", "episode_batch", "replay_scores", "score_rollouts"]

BASELINES = ("ace", "stac", "diff")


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


def replay_scores(
    policy: ChunkedPolicy | ChunkedFlowPolicy,
    episode: Episode,
    detectors: tuple[str, ...],
    samples: int,
    cell_size: torch.Tensor | None,
    seed: int,
) -> dict[str, torch.Tensor]:
    """Baseline scores ``[T, 1]`` of one episode, from its stored observations and chunks."""
    policy = as_chunked_policy(policy)
    batch = episode_batch(policy, episode)
    chunks = episode.steps["chunk"]
    steps = batch.batch_size[0]
    gen = torch.Generator().manual_seed(seed)
    out: dict[str, torch.Tensor] = {}
    if {"ace", "stac"} & set(detectors):
        sampled = sample_chunks(policy, batch, samples, gen)  # [T, n, H, D]
        if "ace" in detectors:
            if cell_size is None:
                raise ValueError("ACE needs a cell size (calibration episodes)")
            out["ace"] = ace_scores(sampled, cell_size).unsqueeze(-1)
        if "stac" in detectors:
            out["stac"] = stac_scores(sampled, executed=policy.executed).unsqueeze(-1)
    if "diff" in detectors:
        require(policy, "flow_loss", "the Diff baseline")
        t = torch.rand(steps, samples, generator=gen)
        noise = torch.randn(steps, samples, *policy.noise_shape, generator=gen)
        with torch.no_grad():
            out["diff"] = policy.flow_loss(batch, chunks, t, noise).unsqueeze(-1)
    return {k: v.float().contiguous() for k, v in out.items()}


def score_rollouts(
    rollouts: str | Path,
    ckpt: str | Path,
    detectors: tuple[str, ...] = BASELINES,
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
    if samples < 2:
        raise ValueError(f"samples must be >= 2 (the baselines compare samples), got {samples}")
    unknown = sorted(set(detectors) - set(BASELINES))
    if unknown:
        raise ValueError(f"unknown baseline detectors {unknown}; valid: {', '.join(BASELINES)}")
    policy, meta = load_chunked_policy(ckpt)
    if "diff" in detectors:
        require(policy, "flow_loss", "the Diff baseline")
    episodes = load_rollouts(rollouts)
    for e in episodes:
        if e.meta.get("fingerprint") != meta["fingerprint"]:
            raise ValueError(
                f"episode {e.index} of {rollouts} was collected by checkpoint "
                f"{e.meta.get('fingerprint')!r}, not {meta['fingerprint']!r}"
            )
    cell = cell_size
    if "ace" in detectors and cell is None:
        calib = [e for e in load_rollouts(calibration or rollouts) if e.success]
        if not calib:
            raise ValueError("ACE's cell size needs successful calibration episodes; none found")
        cell = ace_cell_size(
            torch.cat([e.steps["chunk"].reshape(-1, e.steps["chunk"].shape[-1]) for e in calib]),
            ace_alpha,
        )
    with OutputLock(rollouts, "vlafail score"):
        for e in tqdm(episodes, desc="replay baselines", unit="ep", disable=not progress):
            scores = replay_scores(policy, e, tuple(detectors), samples, cell, seed + e.index)
            tensors = {**e.steps, **scores}
            meta = {**e.meta, "baseline_samples": str(samples)}
            # back into the very file it was read from (its index is its file name)
            atomic_write(e.path, lambda tmp, t=tensors, m=meta: save_file(t, str(tmp), metadata=m))
    return len(episodes)
