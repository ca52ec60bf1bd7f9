"""Stored per-step scores of a pipeline task: every detector on the calibration and test
episodes, in one safetensors file (``scores.safetensors``, written by the pipeline's scores
stage; loading runs no code)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from vlafail_rl._io import atomic_write

__all__ = ["TaskScores", "load_scores", "save_scores"]


class TaskScores:
    """Per-step scores of every detector on a task's calibration and test episodes.

    Attributes:
        calibration: detector -> per-episode score arrays of the successful calibration
            episodes (in collection order).
        test: detector -> per-episode score arrays of the test episodes.
        failed: per test episode, whether it failed.
        test_meta: per test episode, ``{"suite", "index", "seed", "success"}`` and, from
            version 0.4, ``"length"``, ``"horizon_queries"`` and ``"first_success"`` (the
            first successful query, None if none), which the protocol readings need.
        calibration_meta: the same per calibration episode.
    """

    def __init__(
        self,
        calibration: dict[str, list[np.ndarray]],
        test: dict[str, list[np.ndarray]],
        test_meta: list[dict[str, Any]],
        calibration_meta: list[dict[str, Any]] | None = None,
    ) -> None:
        self.calibration = calibration
        self.test = test
        self.test_meta = test_meta
        self.calibration_meta = calibration_meta or []
        self.failed = np.array([not m["success"] for m in test_meta], dtype=bool)


def save_scores(
    path: str | Path, scores: list[dict[str, torch.Tensor]], meta: list[dict[str, Any]]
) -> Path:
    """Writes one dict of ``[T]`` score tensors per episode with its metadata (``split``:
    ``"calibration"`` or ``"test"``, ``suite``, ``index``, ``seed``, ``success``)."""
    tensors = {
        f"{k}/{name}": v.detach().double().cpu().contiguous()
        for k, s in enumerate(scores)
        for name, v in s.items()
    }
    doc = {"episodes": json.dumps(meta)}
    return atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=doc))


def load_scores(path: str | Path) -> TaskScores:
    """Reads a file written by :func:`save_scores`.

    Raises:
        ValueError: naming the file, if it is corrupt, truncated or malformed.
    """
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = json.loads((fh.metadata() or {})["episodes"])
        tensors = load_file(str(path))
    except (SafetensorError, OSError, KeyError, json.JSONDecodeError) as err:
        raise ValueError(f"scores file {path} is corrupt or malformed: {err!r}") from None
    calibration: dict[str, list[np.ndarray]] = {}
    test: dict[str, list[np.ndarray]] = {}
    test_meta, calibration_meta = [], []
    for k, m in enumerate(meta):
        target = calibration if m["split"] == "calibration" else test
        prefix = f"{k}/"
        for key, v in tensors.items():
            if key.startswith(prefix):
                target.setdefault(key[len(prefix) :], []).append(v.numpy())
        (test_meta if m["split"] == "test" else calibration_meta).append(m)
    return TaskScores(calibration, test, test_meta, calibration_meta)
