"""Readings of one task's stored scores: per episode protocol, the Time control, the common
prefix, recall per OOD suite and the ACC ablation grid.

The pipeline collects every episode at the fixed horizon and stores per-step success, so each
protocol's episodes are views of the same scores (:mod:`vlafail_rl.data.protocols`):

- **fixed-horizon**: every episode whole; label: success at the horizon;
- **end-on-success**: each episode cut after its first successful query; label: a success at
  any query; calibration uses the episodes successful under this label, cut the same way.

The **Time control** scores query ``k`` with the elapsed fraction of the horizon; it knows
only the episode length, so whatever it achieves, the protocol's length leaks. The
**common-prefix** reading (SAFE's "by earliest stop") keeps, under a protocol, only the first
``L`` queries of every test episode, ``L`` the shortest test episode: later scores are replaced
by a value below every score, so no later step can raise an alarm, while time in PDT stays
normalised by the horizon (an episode undetected within the prefix counts as never detected).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlafail_rl.data.config import PROTOCOLS

__all__ = [
    "ProtocolView",
    "common_prefix",
    "per_suite_recall",
    "protocol_view",
    "time_scores",
]


@dataclass
class ProtocolView:
    """One protocol's reading of a task's scores.

    Attributes:
        calibration: detector -> per-episode scores of the episodes successful under it.
        test: detector -> per-episode test scores, cut to the protocol's episode lengths.
        failed: per test episode, its label under the protocol.
        horizon_queries: per test episode, the policy queries of a whole episode.
        suites: per test episode, its suite.
    """

    protocol: str
    calibration: dict[str, list[np.ndarray]]
    test: dict[str, list[np.ndarray]]
    failed: np.ndarray
    horizon_queries: np.ndarray
    suites: list[str]


def _end(meta: Mapping[str, Any], protocol: str, stored: int) -> tuple[int, bool]:
    """(length, succeeded) of an episode of ``stored`` scored queries under ``protocol``."""
    from vlafail_rl.data.protocols import episode_end

    n = int(meta.get("length", stored))
    if protocol == "fixed-horizon":
        return episode_end(protocol, n, bool(meta["success"]), None)
    return episode_end(protocol, n, False, meta["first_success"])


def available_protocols(metas: Sequence[Mapping[str, Any]]) -> list[str]:
    """The protocols the stored scores can be read under (end-on-success needs per-step
    success, stored by collections of version 0.4 on)."""
    known = all(m.get("first_success", "unknown") != "unknown" for m in metas)
    return list(PROTOCOLS) if known and metas else ["fixed-horizon"]


def protocol_view(
    calibration: Mapping[str, Sequence[np.ndarray]],
    calibration_meta: Sequence[Mapping[str, Any]],
    test: Mapping[str, Sequence[np.ndarray]],
    test_meta: Sequence[Mapping[str, Any]],
    protocol: str,
) -> ProtocolView:
    """The scores as ``protocol`` reads them (see the module docstring).

    Raises:
        ValueError: for an unknown protocol, or end-on-success on scores without per-step
            success.
    """
    if protocol not in available_protocols([*calibration_meta, *test_meta]):
        raise ValueError(
            f"protocol {protocol!r} cannot be read from these scores (valid: "
            f"{', '.join(available_protocols([*calibration_meta, *test_meta]))})"
        )

    def stored(scores: Mapping[str, Sequence[np.ndarray]], i: int) -> int:
        return len(next(iter(scores.values()))[i]) if scores else 0

    cal_ends = [_end(m, protocol, stored(calibration, i)) for i, m in enumerate(calibration_meta)]
    keep = [i for i, (_, ok) in enumerate(cal_ends) if ok]
    cal = {d: [np.asarray(v[i])[: cal_ends[i][0]] for i in keep] for d, v in calibration.items()}
    ends = [_end(m, protocol, stored(test, i)) for i, m in enumerate(test_meta)]
    cut = {
        d: [np.asarray(s)[:n] for s, (n, _) in zip(v, ends, strict=True)] for d, v in test.items()
    }
    return ProtocolView(
        protocol,
        cal,
        cut,
        np.array([not ok for _, ok in ends], dtype=bool),
        np.array(
            [int(m.get("horizon_queries", n)) for m, (n, _) in zip(test_meta, ends, strict=True)]
        ),
        [str(m["suite"]) for m in test_meta],
    )


def time_scores(view: ProtocolView) -> list[np.ndarray]:
    """The Time control's scores of every test episode of ``view``."""
    from vlafail_rl.detectors.registry import get_detector

    control = get_detector("time").control
    lengths = [len(s) for s in next(iter(view.test.values()))]
    return [control(n, int(q)) for n, q in zip(lengths, view.horizon_queries, strict=True)]


def common_prefix(scores: Mapping[str, Sequence[np.ndarray]]) -> tuple[dict, int]:
    """Every detector's scores with steps past the shortest episode's length ``L`` replaced by
    a value below all scores (so they never alarm, and lengths, hence PDT's time scale, stay);
    returns ``(scores, L)``."""
    first = next(iter(scores.values()))
    prefix = min(len(s) for s in first)
    out = {}
    for d, eps in scores.items():
        floor = min(float(np.min(e)) for e in eps) - 1.0
        out[d] = [np.concatenate([e[:prefix], np.full(len(e) - prefix, floor)]) for e in eps]
    return out, prefix


def per_suite_recall(
    view: ProtocolView,
    thresholds: Mapping[str, float],
    members: Sequence[str],
) -> dict[str, dict[str, dict[str, float]]]:
    """Per suite and detector: recall of the suite's failures at ``thresholds`` (an alarm:
    a score strictly above), their mean normalised detection time ``k / T`` and the false
    alarm rate of its successes; FAIL (``"fail"``) alarms when any member does.

    Returns:
        suite -> detector -> ``{"failures", "recall", "detection_time", "false_alarm"}``
        (NaN where the suite has no failure, or no detected one, or no success).
    """
    from vlafail_rl.metrics.summary import fail_alarm_indicator
    from vlafail_rl.metrics.thresholded import first_alarm_steps

    names = [d for d in thresholds if d in view.test]
    first = {d: first_alarm_steps(view.test[d], float(thresholds[d])) for d in names}
    if all(m in first for m in members):
        alarm = fail_alarm_indicator(
            [view.test[m] for m in members], [float(thresholds[m]) for m in members]
        )
        first["fail"] = first_alarm_steps(alarm, 0.5)
    lengths = np.array([len(s) for s in next(iter(view.test.values()))], dtype=np.float64)
    suites = np.array(view.suites)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for suite in dict.fromkeys(view.suites):
        fails = (suites == suite) & view.failed
        goods = (suites == suite) & ~view.failed
        out[suite] = {}
        for d, k in first.items():
            detected = fails & (k >= 0)
            out[suite][d] = {
                "failures": int(fails.sum()),
                "recall": float(detected.sum() / fails.sum()) if fails.any() else float("nan"),
                "detection_time": (
                    float(np.mean(k[detected] / lengths[detected]))
                    if detected.any()
                    else float("nan")
                ),
                "false_alarm": float(np.mean(k[goods] >= 0)) if goods.any() else float("nan"),
            }
    return out
