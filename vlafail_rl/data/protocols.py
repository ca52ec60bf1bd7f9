"""Episode protocols: when an episode ends, and one collection read under both.

- ``fixed-horizon``: every episode runs to the horizon; its label is success at the last
  step. Episode length is the same for every episode and leaks nothing about the outcome.
- ``end-on-success``: an episode ends at the first policy query after which the task reports
  success; a failure runs to the horizon. Its label is whether it ever succeeded. This is how
  LIBERO and ManiSkill's own evaluation run, and it lets episode length leak the label (a
  detector that outputs elapsed time then scores well on AUCPR; see the Time control in
  ``docs/method.md``).

With a deterministic simulator and a causal policy and detectors (every score at query ``k``
depends only on queries ``0..k``), an end-on-success episode *is* the fixed-horizon episode of
the same seed cut after its first success, so :func:`end_on_success_view` turns a fixed-horizon
collection into an end-on-success one without collecting again (the tests check this on real
rollouts). Time in PDT stays normalised by the horizon under both protocols: only failed
episodes enter PDT, and they run to the horizon either way.

Pure Python and numpy/torch: no simulator or TorchRL import.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from vlafail_rl.data.config import PROTOCOLS, check_protocol

__all__ = [
    "PROTOCOLS",
    "check_protocol",
    "end_on_success_view",
    "episode_end",
    "first_success",
]


def first_success(success: Any) -> int | None:
    """Index of the first step whose success flag is set (None if it never is)."""
    flags = np.asarray(success, dtype=np.float64).reshape(len(success), -1)[:, 0] > 0.5
    hits = np.flatnonzero(flags)
    return int(hits[0]) if hits.size else None


def episode_end(
    protocol: str, length: int, success_at_horizon: bool, first: int | None
) -> tuple[int, bool]:
    """``(length, succeeded)`` of a stored fixed-horizon episode read under ``protocol``: the
    one definition of the end-on-success cut (episode objects and stored score tables both
    read it).

    Args:
        protocol: ``"fixed-horizon"`` or ``"end-on-success"``.
        length: the stored episode's number of queries.
        success_at_horizon: its success at the last query.
        first: the index of its first successful query (None: never).

    Example:
        >>> episode_end("fixed-horizon", 12, False, 4), episode_end("end-on-success", 12, False, 4)
        ((12, False), (5, True))
        >>> episode_end("end-on-success", 12, False, None)
        (12, False)
    """
    if check_protocol(protocol) == "fixed-horizon":
        return length, bool(success_at_horizon)
    return (length, False) if first is None else (int(first) + 1, True)


def end_on_success_view(episode: Any) -> Any:
    """The end-on-success episode contained in a fixed-horizon :class:`Episode`.

    Every per-step tensor is cut after the first step with ``success`` set; the label
    becomes "succeeded at some step". An episode that never succeeds is returned unchanged.

    Raises:
        ValueError: if the episode does not store per-step ``success`` (collected before
            version 0.4: recollect it).
    """
    if "success" not in episode.steps:
        raise ValueError(
            f"episode {episode.index} ({episode.path}) stores no per-step success; the "
            "end-on-success reading needs it: recollect with this version"
        )
    success = episode.steps["success"]
    n, ok = episode_end("end-on-success", len(success), episode.success, first_success(success))
    if not ok:
        return replace(episode, success=False)
    if episode.meta.get("protocol") == "end-on-success":
        return replace(episode, success=True)  # already ends at its first success
    steps = {name: t[:n] for name, t in episode.steps.items()}
    meta = {**episode.meta, "protocol": "end-on-success"}
    return replace(episode, success=True, steps=steps, meta=meta)
