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
    "first_success",
]


def first_success(success: Any) -> int | None:
    """Index of the first step whose success flag is set (None if it never is)."""
    flags = np.asarray(success, dtype=np.float64).reshape(len(success), -1)[:, 0] > 0.5
    hits = np.flatnonzero(flags)
    return int(hits[0]) if hits.size else None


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
    k = first_success(episode.steps["success"])
    if k is None:
        return replace(episode, success=False)
    if episode.meta.get("protocol") == "end-on-success":
        return replace(episode, success=True)  # already ends at its first success
    steps = {name: t[: k + 1] for name, t in episode.steps.items()}
    meta = {**episode.meta, "protocol": "end-on-success"}
    return replace(episode, success=True, steps=steps, meta=meta)
