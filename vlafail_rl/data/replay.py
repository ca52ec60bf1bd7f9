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
from tqdm.auto import tqdm

from vlafail_rl._io import OutputLock, atomic_write
from vlafail_rl.data.rollouts import Episode, load_rollouts
from vlafail_rl.detectors import ace_cell_size, ace_scores, stac_scores
from vlafail_rl.policies import ChunkedFlowPolicy, load_policy

__all__ = ["BASELINES", "replay_scores", "score_rollouts"]

BASELINES = ("ace", "stac", "diff")


def replay_scores(
    policy: ChunkedFlowPolicy,
    episode: Episode,
    detectors: tuple[str, ...],
    samples: int,
    cell_size: torch.Tensor | None,
    seed: int,
) -> dict[str, torch.Tensor]:
    """Baseline scores ``[T, 1]`` of one episode, from its stored observations and chunks."""
    obs = episode.steps["observation"]
    chunks = episode.steps["chunk"]
    gen = torch.Generator().manual_seed(seed)
    out: dict[str, torch.Tensor] = {}
    if {"ace", "stac"} & set(detectors):
        sampled = policy.sample_chunks(obs, samples, generator=gen)  # [T, n, H, D]
        if "ace" in detectors:
            if cell_size is None:
                raise ValueError("ACE needs a cell size (calibration episodes)")
            out["ace"] = ace_scores(sampled, cell_size).unsqueeze(-1)
        if "stac" in detectors:
            out["stac"] = stac_scores(sampled, executed=policy.config.executed).unsqueeze(-1)
    if "diff" in detectors:
        t = torch.rand(obs.shape[0], samples, generator=gen)
        noise = torch.randn(obs.shape[0], samples, *chunks.shape[1:], generator=gen)
        with torch.no_grad():
            out["diff"] = policy.flow_loss(obs, chunks, t, noise).unsqueeze(-1)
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
    policy, meta = load_policy(ckpt)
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
