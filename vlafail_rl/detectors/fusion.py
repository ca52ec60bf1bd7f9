"""FAIL: combining LLMD and ACC.

- Online, with calibrated thresholds: the OR rule, alarm at step ``k`` when any member's
  score is strictly above its threshold, ``s_ACC^k > tau_ACC`` or ``s_LLMD^k > tau_LLMD``
  (:func:`or_alarm`).
- Threshold-free, for AUCPR/AUCPDT: rank fusion. Each detector's scores are mapped to their
  empirical CDF over all steps of all episodes of the evaluation set,
  ``r_X(v) = #{pooled X scores <= v} / #{pooled X scores}``, and the FAIL score of a step is
  the maximum of the detectors' ranks (:func:`rank_fusion`): the threshold-free counterpart
  of the OR rule. (The paper's text says "minimum" of ranks with higher-is-safer ranks; with
  higher-is-failure scores, as here, the OR corresponds to the maximum.)

Binding definition: ``docs/method.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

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


def or_alarm(scores: Sequence[Any], thresholds: Sequence[float]) -> Any:
    """FAIL's calibrated alarm, elementwise: any member's score strictly above its threshold.

    The one definition of FAIL's alarm: the live :class:`~vlafail_rl.transforms.FailureMonitor`
    (torch, per step of a batch of envs), the thresholded metrics and the report's readings
    (numpy, per episode) all call it.

    Args:
        scores: one array per FAIL member (torch tensors or numpy arrays of one shape).
        thresholds: the members' thresholds, in the same order.

    Returns:
        A boolean array of that shape and kind.

    Example:
        >>> import torch
        >>> or_alarm([torch.tensor([0.1, 0.9]), torch.tensor([5.0, 1.0])], [0.5, 4.0]).tolist()
        [True, True]
        >>> or_alarm([np.array([0.1, 0.2])], [0.5]).tolist()
        [False, False]
    """
    if len(scores) != len(thresholds) or not scores:
        raise ValueError(
            f"or_alarm needs one threshold per member score, got {len(scores)} scores and "
            f"{len(thresholds)} thresholds"
        )
    shapes = {tuple(s.shape) for s in scores}
    if len(shapes) > 1:
        raise ValueError(f"FAIL's member scores differ in shape: {sorted(shapes)}")
    alarm = scores[0] > thresholds[0]
    for s, tau in zip(scores[1:], thresholds[1:], strict=True):
        alarm = alarm | (s > tau)
    return alarm
