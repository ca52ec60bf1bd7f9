"""Constant conformal band: thresholds from successful calibration rollouts.

With ``n`` successful in-distribution calibration episodes and their maxima
``m_i = max_k s[i][k]``, the threshold is the ``k*``-th smallest ``m_i`` with
``k* = ceil((n + 1)(1 - alpha))``, or ``+inf`` when ``k* > n`` (too few episodes for that
``alpha``). An episode is flagged at its first step with score strictly greater than the
threshold. For an exchangeable new successful episode this bounds the false-alarm
probability by ``alpha`` (split conformal prediction; FIPER, Römer et al. 2025).

FAIL raises an alarm when *either* LLMD or ACC crosses its threshold, so with both calibrated
at ``alpha`` its false-alarm rate can reach ``2 alpha``. ``alpha_split="bonferroni"``
calibrates each detector at ``alpha / 2`` so that the union bound keeps FAIL's combined false
alarm rate at most ``alpha``. This goes beyond the paper, which calibrates each at ``alpha``
(``alpha_split="none"``, the default).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

__all__ = [
    "DetectorThreshold",
    "ThresholdSet",
    "calibrate",
    "conformal_rank",
    "conformal_threshold",
    "min_calibration_size",
]

LATER_BINDINGS = ("task", "noise", "protocol")
"""Binding entries that files of vlafail 0.2 and earlier do not record: checked only where
the file records them."""

THRESHOLDS_FORMAT = "vlafail-thresholds"
THRESHOLDS_VERSION = 1


def _check_alpha(alpha: float) -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha!r}")
    return float(alpha)


def conformal_rank(n: int, alpha: float) -> int:
    """``k* = ceil((n + 1)(1 - alpha))``, the rank of the conformal quantile.

    Computed in exact rational arithmetic where ``alpha`` is a short decimal, so that
    ``(n + 1)(1 - alpha)`` landing on an integer is not pushed up by rounding error.
    """
    alpha = _check_alpha(alpha)
    from fractions import Fraction

    a = Fraction(repr(alpha))  # 0.05 -> 1/20 exactly, not the nearest binary double
    return math.ceil((n + 1) * (1 - a))


def min_calibration_size(alpha: float) -> int:
    """The fewest calibration episodes for which the threshold at ``alpha`` is finite.

    ``k* <= n`` holds from ``n = ceil((1 - alpha) / alpha)`` on (19 at ``alpha = 0.05``, 9 at
    0.1); with fewer episodes the threshold is infinite and never alarms.

    Example:
        >>> min_calibration_size(0.05), min_calibration_size(0.1), min_calibration_size(0.5)
        (19, 9, 1)
    """
    alpha = _check_alpha(alpha)
    from fractions import Fraction

    a = Fraction(repr(alpha))
    return max(1, math.ceil((1 - a) / a))


def conformal_threshold(calibration_scores: Any, alpha: float = 0.05) -> float:
    """Constant conformal threshold over successful calibration episodes.

    Args:
        calibration_scores: a sequence of per-episode score arrays (successful ID rollouts).
        alpha: the target false-alarm rate, in (0, 1).

    Returns:
        The ``k*``-th smallest episode maximum, or ``math.inf`` when ``k* > n``.

    Raises:
        ValueError: on a bad ``alpha`` or malformed scores (NaN/inf, empty episodes).

    Example:
        >>> conformal_threshold([[0.1, 0.3], [0.2], [0.5, 0.1]], alpha=0.5)
        0.3
        >>> conformal_threshold([[0.1], [0.2]], alpha=0.05)
        inf
    """
    from vlafail_rl._validation import as_episode_scores  # imports torch: only when used

    episodes = as_episode_scores(calibration_scores, "calibration_scores")
    maxima = np.sort([float(e.max()) for e in episodes])
    k = conformal_rank(maxima.size, alpha)
    return math.inf if k > maxima.size else float(maxima[k - 1])


@dataclass(frozen=True)
class DetectorThreshold:
    """One detector's calibrated threshold."""

    detector: str
    threshold: float
    alpha: float
    num_calibration: int

    def to_json(self) -> dict[str, Any]:
        return {
            "threshold": None if math.isinf(self.threshold) else self.threshold,
            "alpha": self.alpha,
            "n": self.num_calibration,
        }


@dataclass(frozen=True)
class ThresholdSet:
    """Calibrated thresholds of several detectors, plus FAIL's composition.

    Attributes:
        detectors: per-detector thresholds, keyed by detector name.
        alpha: the requested overall false-alarm rate.
        alpha_split: ``"none"`` (paper: each detector at ``alpha``) or ``"bonferroni"``
            (each FAIL member at ``alpha / len(fail_members)``).
        fail_members: detectors OR-ed by FAIL (empty when FAIL was not calibrated).
    """

    detectors: Mapping[str, DetectorThreshold]
    alpha: float
    alpha_split: Literal["none", "bonferroni"] = "none"
    fail_members: tuple[str, ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)
    bound_to: Mapping[str, Any] = field(default_factory=dict)
    """What the thresholds are valid for (checkpoint fingerprint, LLMD statistics digest,
    ACC settings, ...): scores computed otherwise are on another scale."""

    def digest(self) -> str:
        """A digest (16 hex digits) of the thresholds and what they are bound to."""
        import hashlib

        doc = {
            "detectors": {n: d.to_json() for n, d in sorted(self.detectors.items())},
            "fail": list(self.fail_members),
            "bound_to": dict(self.bound_to),
        }
        return hashlib.sha256(_canonical(doc).encode()).hexdigest()[:16]

    def check_binding(self, expected: Mapping[str, Any], source: object = "the thresholds") -> None:
        """Raises a ValueError naming every entry of ``expected`` these thresholds differ in.

        Example:
            >>> ts = ThresholdSet({}, 0.05, bound_to={"checkpoint": "ab12", "acc": {"v_min": 1}})
            >>> ts.check_binding({"checkpoint": "ab12"})
            >>> ts.check_binding({"acc": {"v_min": 2}})  # doctest: +ELLIPSIS
            Traceback (most recent call last):
            ...
            ValueError: the thresholds were calibrated for acc={'v_min': 1}, not {'v_min': 2}; ...
        """
        diffs = [
            f"{key}={self.bound_to.get(key)!r}, not {value!r}"
            for key, value in expected.items()
            if not (key in LATER_BINDINGS and key not in self.bound_to)  # an older file
            and _canonical(self.bound_to.get(key)) != _canonical(value)
        ]
        if diffs:
            raise ValueError(
                f"{source} were calibrated for {'; '.join(diffs)}; recalibrate with "
                "`vlafail calibrate` on rollouts collected with these settings"
            )

    def acc_settings(self) -> dict[str, Any]:
        """The ACC settings the thresholds were calibrated with (``chunk_length``,
        ``executed``, ``v_min``, ``ema``, ``start``), to build a matching ACC transform.

        Raises:
            ValueError: if the thresholds record none (a file written by hand).

        Example:
            >>> acc = {"chunk_length": 16, "executed": 8, "v_min": 0.011, "ema": 0.9}
            >>> ThresholdSet({}, 0.05, bound_to={"acc": acc}).acc_settings()["v_min"]
            0.011
        """
        acc = self.bound_to.get("acc")
        if not isinstance(acc, Mapping) or not {"executed", "v_min", "ema"} <= set(acc):
            raise ValueError(
                "the thresholds record no ACC settings (bound_to.acc with executed, v_min and "
                f"ema); got {acc!r}: calibrate with `vlafail calibrate` on collected rollouts"
            )
        return dict(acc)

    def __getitem__(self, name: str) -> float:
        try:
            return self.detectors[name].threshold
        except KeyError:
            raise KeyError(
                f"no threshold for detector {name!r}; calibrated: {sorted(self.detectors)}"
            ) from None

    def require(self, names: tuple[str, ...] | list[str]) -> None:
        """Raises a ValueError unless every detector in ``names`` has a threshold."""
        missing = sorted(set(names) - set(self.detectors))
        if missing:
            raise ValueError(
                f"the thresholds file has no threshold for {missing}; it calibrates "
                f"{sorted(self.detectors)}"
            )

    def save(self, path: str | Path, allow_infinite: bool = False) -> Path:
        """Writes the JSON thresholds file (``null`` encodes an infinite threshold).

        Raises:
            ValueError: for a NaN threshold, or an infinite one (too few calibration episodes
                for its alpha: it would never alarm) unless ``allow_infinite``.
        """
        from vlafail_rl import __version__
        from vlafail_rl._io import atomic_write_text

        for d in self.detectors.values():
            _check_threshold(
                d.detector, d.threshold, d.alpha, allow_infinite, path, d.num_calibration
            )
        doc = {
            "format": THRESHOLDS_FORMAT,
            "version": THRESHOLDS_VERSION,
            "library_version": __version__,
            "alpha": self.alpha,
            "alpha_split": self.alpha_split,
            "n": max((d.num_calibration for d in self.detectors.values()), default=0),
            "detectors": {name: d.to_json() for name, d in sorted(self.detectors.items())},
            "fail": {"members": list(self.fail_members), "rule": "any score > its threshold"}
            if self.fail_members
            else None,
            "extra": dict(self.extra),
            "bound_to": dict(self.bound_to),
        }
        return atomic_write_text(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")

    @classmethod
    def load(
        cls,
        path: str | Path,
        require: tuple[str, ...] | list[str] = (),
        expected: Mapping[str, Any] | None = None,
        allow_infinite: bool = False,
    ) -> ThresholdSet:
        """Reads a thresholds file as untrusted input.

        Args:
            path: the JSON file.
            require: detectors that must be present.
            expected: if given, what the thresholds must be bound to (see
                :meth:`check_binding`).
            allow_infinite: accept ``null`` (infinite) thresholds, which never alarm.

        Raises:
            FileNotFoundError: if the file is missing.
            ValueError: naming the file, if it is not a valid thresholds file, holds a
                non-finite or negative threshold, lacks a required detector or was calibrated
                for something else than ``expected``.
        """
        from vlafail_rl._io import read_json

        path = Path(path)
        doc = read_json(path, "thresholds file")
        if doc.get("format") != THRESHOLDS_FORMAT:
            raise ValueError(f"{path} is not a vlafail thresholds file")
        if doc.get("version") != THRESHOLDS_VERSION:
            raise ValueError(
                f"{path} has thresholds format version {doc.get('version')!r}; expected "
                f"{THRESHOLDS_VERSION}"
            )
        try:
            detectors = {
                name: DetectorThreshold(
                    detector=name,
                    threshold=_threshold_value(name, d["threshold"], path),
                    alpha=float(d["alpha"]),
                    num_calibration=int(d["n"]),
                )
                for name, d in doc["detectors"].items()
            }
            fail = doc.get("fail") or {}
            out = cls(
                detectors=detectors,
                alpha=float(doc["alpha"]),
                alpha_split=doc.get("alpha_split", "none"),
                fail_members=tuple(fail.get("members", ())),
                extra=doc.get("extra") or {},
                bound_to=doc.get("bound_to") or {},
            )
            _check_alpha(out.alpha)
            for d in detectors.values():
                _check_threshold(
                    d.detector, d.threshold, d.alpha, allow_infinite, path, d.num_calibration
                )
            out.require(list(out.fail_members))
            out.require(list(require))
            if expected is not None:
                out.check_binding(expected, path)
        except (KeyError, TypeError, AttributeError) as err:
            raise ValueError(f"thresholds file {path} is malformed: {err!r}") from None
        except ValueError as err:
            msg = str(err)
            raise ValueError(
                msg if str(path) in msg else f"thresholds file {path}: {msg}"
            ) from None
        return out


def _threshold_value(name: str, value: Any, source: object) -> float:
    """A stored threshold: ``null`` (infinite) or a finite number."""
    if value is None:
        return math.inf
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{source}: the threshold of {name!r} must be a number, got {value!r}")
    if math.isnan(value):
        raise ValueError(f"{source}: the threshold of {name!r} is NaN")
    if not math.isfinite(value):
        raise ValueError(
            f"{source}: the threshold of {name!r} is {value!r}, not a finite number (an "
            "infinite threshold is written null)"
        )
    return float(value)


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def _check_threshold(
    name: str, value: float, alpha: float, allow_infinite: bool, source: object, n: int
) -> None:
    _check_alpha(alpha)
    if math.isnan(value):
        raise ValueError(f"{source}: the threshold of {name!r} is NaN")
    if value < 0:
        raise ValueError(
            f"{source}: the threshold of {name!r} is negative ({value!r}); detector scores are "
            "non-negative, so it would alarm at every step"
        )
    if math.isinf(value) and not allow_infinite:
        need = min_calibration_size(alpha)
        if n >= need:
            raise ValueError(
                f"{source}: the threshold of {name!r} is infinite, but its {n} calibration "
                f"episodes are enough for a finite one at alpha={alpha:g} (at least {need}): "
                "the file is inconsistent (edited by hand?); recalibrate with `vlafail calibrate`"
            )
        raise ValueError(
            f"{source}: the threshold of {name!r} is infinite, so it never alarms: {n} "
            f"calibration episode(s), but alpha={alpha:g} needs at least {need} successful ones; "
            "collect more calibration rollouts or raise the conformal level (--cp-alpha)"
        )


def calibrate(
    calibration_scores: Mapping[str, Any],
    alpha: float = 0.05,
    fail_members: tuple[str, ...] | Literal["registry"] | None = "registry",
    alpha_split: Literal["none", "bonferroni"] = "none",
) -> ThresholdSet:
    """Calibrates every detector on the same successful calibration episodes.

    Args:
        calibration_scores: detector name -> per-episode scores of the calibration episodes.
        alpha: the target false-alarm rate.
        fail_members: the detectors FAIL OR-s together: ``"registry"`` (the default) takes
            the detector registry's FAIL members; None or empty: no FAIL. Each must be among
            ``calibration_scores``.
        alpha_split: ``"none"`` (the paper) or ``"bonferroni"``: FAIL's members get
            ``alpha / len(fail_members)`` each, bounding FAIL's false-alarm rate by ``alpha``;
            detectors outside FAIL keep ``alpha``.

    Example:
        >>> ts = calibrate({"llmd": [[1.0], [2.0], [3.0]], "acc": [[0.1], [0.2], [0.3]]}, 0.5)
        >>> ts["llmd"], ts["acc"]
        (2.0, 0.2)
    """
    alpha = _check_alpha(alpha)
    if alpha_split not in ("none", "bonferroni"):
        raise ValueError(f"alpha_split must be 'none' or 'bonferroni', got {alpha_split!r}")
    if not calibration_scores:
        raise ValueError("calibration_scores names no detector")
    if fail_members == "registry":
        from vlafail_rl.detectors.registry import fail_members as registered

        fail_members = registered()
    members = tuple(fail_members or ())
    missing = sorted(set(members) - set(calibration_scores))
    if missing:
        raise ValueError(f"FAIL members {missing} have no calibration scores")
    from vlafail_rl._validation import as_episode_scores

    counts = {name: len(as_episode_scores(s, name)) for name, s in calibration_scores.items()}
    if len(set(counts.values())) > 1:
        raise ValueError(f"detectors were scored on different numbers of episodes: {counts}")
    detectors = {}
    for name, scores in calibration_scores.items():
        a = alpha / len(members) if alpha_split == "bonferroni" and name in members else alpha
        detectors[name] = DetectorThreshold(name, conformal_threshold(scores, a), a, counts[name])
    return ThresholdSet(detectors, alpha, alpha_split, members)
