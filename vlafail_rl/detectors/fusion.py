"""FAIL: combining LLMD and ACC.

- Online, with calibrated thresholds: the OR rule, alarm at step ``k`` when
  ``s_ACC^k > tau_ACC`` or ``s_LLMD^k > tau_LLMD`` (:func:`or_alarm`).
- Threshold-free, for AUCPR/AUCPDT: rank fusion. Each detector's scores are mapped to their
  empirical CDF over all steps of all episodes of the evaluation set,
  ``r_X(v) = #{pooled X scores <= v} / #{pooled X scores}``, and the FAIL score of a step is
  the maximum of the detectors' ranks (:func:`rank_fusion`): the threshold-free counterpart
  of the OR rule. (The paper's text says "minimum" of ranks with higher-is-safer ranks; with
  higher-is-failure scores, as here, the OR corresponds to the maximum.)

Binding definition: ``docs/method.md``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from vlafail_rl._validation import as_episode_scores

__all__ = ["empirical_rank", "or_alarm", "rank_fusion"]


def empirical_rank(episodes: list[np.ndarray]) -> list[np.ndarray]:
    """Each score's pooled empirical CDF value ``#{pooled <= v} / N``, per episode."""
    pooled = np.sort(np.concatenate(episodes))
    n = pooled.size
    return [np.searchsorted(pooled, ep, side="right") / n for ep in episodes]


def rank_fusion(scores_a: Any, scores_b: Any, *more: Any) -> list[np.ndarray]:
    """FAIL's threshold-free score: per-step maximum of the detectors' pooled ranks.

    Args:
        scores_a: per-episode score arrays of one detector (e.g. LLMD).
        scores_b: per-episode score arrays of another (e.g. ACC), same episode lengths.
        *more: further detectors to fuse the same way.

    Returns:
        One float64 array per episode, values in ``(0, 1]``.

    Raises:
        ValueError: if the detectors' episodes differ in number or length, or on bad scores.

    Example:
        >>> fused = rank_fusion([[1.0, 5.0]], [[3.0, 2.0]])
        >>> fused[0].tolist()
        [1.0, 1.0]
    """
    detectors = [
        as_episode_scores(s, name)
        for s, name in zip(
            (scores_a, scores_b, *more),
            ("scores_a", "scores_b", *(f"more[{i}]" for i in range(len(more)))),
            strict=True,
        )
    ]
    ref = detectors[0]
    for d, det in enumerate(detectors[1:], start=1):
        if len(det) != len(ref):
            raise ValueError(f"detector {d} has {len(det)} episodes but detector 0 has {len(ref)}")
        for e, (x, y) in enumerate(zip(ref, det, strict=True)):
            if x.size != y.size:
                raise ValueError(
                    f"episode {e} has {x.size} steps for detector 0 but {y.size} for detector {d}"
                )
    ranks = [empirical_rank(det) for det in detectors]
    return [np.maximum.reduce([r[e] for r in ranks]) for e in range(len(ref))]


def or_alarm(
    acc: torch.Tensor, llmd: torch.Tensor, tau_acc: float, tau_llmd: float
) -> torch.Tensor:
    """FAIL's calibrated per-step alarm: ``acc > tau_acc or llmd > tau_llmd`` (elementwise).

    Example:
        >>> or_alarm(torch.tensor([0.1, 0.9]), torch.tensor([5.0, 1.0]), 0.5, 4.0).tolist()
        [True, True]
    """
    if acc.shape != llmd.shape:
        raise ValueError(
            f"ACC scores {tuple(acc.shape)} and LLMD scores {tuple(llmd.shape)} differ"
        )
    return (acc > tau_acc) | (llmd > tau_llmd)
