"""Synthetic scored-rollout sets: the detector core exercised without a simulator.

A stand-in for a finetuned policy's rollouts, built so that each detector has something real
to find. Every episode is a fixed-horizon sequence of policy queries; at each query the
"policy" emits last-layer features ``[H, F]`` (a fixed random nonlinear map of a latent task
state, plus noise) and an action chunk ``[H, 3]`` of absolute end-effector positions cut from
a smooth reference path. Failed episodes start to fail at a random onset, in one of three
ways:

- ``shift``: the latent state drifts out of the training distribution (features become
  unlikely; actions stay smooth): LLMD's case;
- ``erratic``: consecutive chunks stop agreeing (replanning jitter), with in-distribution
  features: ACC's case;
- ``both``.

Nothing here is a result about robots: it only shows that the pipeline (fit, score,
calibrate, evaluate) computes what it should on data with known structure.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from vlafail_rl.data.config import SyntheticConfig

__all__ = ["SyntheticConfig", "SyntheticPolicyWorld", "SyntheticRollouts"]


@dataclass
class SyntheticRollouts:
    """Episodes of per-step features and chunks with labels."""

    features: list[torch.Tensor]  # each [T, H, F]
    chunks: list[torch.Tensor]  # each [T, H, 3]
    failed: np.ndarray  # [E] bool
    mode: list[str]  # "success", "shift", "erratic" or "both"


class SyntheticPolicyWorld:
    """A fixed random "policy" and task distribution, seeded by the config.

    Example:
        >>> world = SyntheticPolicyWorld(SyntheticConfig(steps=5))
        >>> roll = world.rollouts(4, generator_seed=1)
        >>> roll.features[0].shape, roll.chunks[0].shape
        (torch.Size([5, 16, 32]), torch.Size([5, 16, 3]))
    """

    def __init__(self, config: SyntheticConfig) -> None:
        self.config = config
        rng = np.random.default_rng(config.seed)
        c = config
        self._proj = rng.normal(size=(c.chunk_length, c.latent_dim, c.feature_dim)) / np.sqrt(
            c.latent_dim
        )
        self._bias = rng.normal(size=(c.chunk_length, c.feature_dim)) * 0.3
        self._mix = rng.normal(size=(c.chunk_length, c.feature_dim, c.feature_dim)) / np.sqrt(
            c.feature_dim
        )

    def _features(self, z: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Features of latent states ``z [N, L]`` -> ``[N, H, F]``."""
        pre = np.einsum("nl,hlf->nhf", z, self._proj) + self._bias
        feat = np.tanh(pre) + 0.3 * np.einsum("nhf,hfg->nhg", np.tanh(pre) ** 2, self._mix)
        return feat + 0.05 * rng.normal(size=feat.shape)

    def _latent_walk(self, rng: np.random.Generator, steps: int) -> np.ndarray:
        """An in-distribution latent trajectory (stationary AR(1), unit variance)."""
        z = np.empty((steps, self.config.latent_dim))
        z[0] = rng.normal(size=self.config.latent_dim)
        for t in range(1, steps):
            z[t] = 0.9 * z[t - 1] + np.sqrt(1 - 0.81) * rng.normal(size=self.config.latent_dim)
        return z

    def training_features(
        self, num_samples: int, batch_size: int = 256, seed: int = 0
    ) -> Iterator[torch.Tensor]:
        """The "finetuning dataset" pass: batches of ID features, generated lazily."""
        rng = np.random.default_rng([self.config.seed, seed, 1])
        done = 0
        while done < num_samples:
            n = min(batch_size, num_samples - done)
            z = rng.normal(size=(n, self.config.latent_dim))
            yield torch.from_numpy(self._features(z, rng)).float()
            done += n

    def rollouts(
        self, num_episodes: int, generator_seed: int, failure_rate: float | None = None
    ) -> SyntheticRollouts:
        """Episodes with labels; ``failure_rate=0`` gives successful calibration episodes."""
        c = self.config
        rate = c.failure_rate if failure_rate is None else failure_rate
        rng = np.random.default_rng([c.seed, generator_seed, 2])
        feats, chunks, failed, modes = [], [], [], []
        for _ in range(num_episodes):
            fails = bool(rng.random() < rate)
            mode = str(rng.choice(["shift", "erratic", "both"])) if fails else "success"
            onset = int(rng.uniform(0.15, 0.7) * c.steps)
            z = self._latent_walk(rng, c.steps)
            ramp = np.clip((np.arange(c.steps) - onset) / 4.0, 0.0, 1.0)[:, None]
            if mode in ("shift", "both"):
                direction = rng.normal(size=c.latent_dim)
                z = (
                    z
                    + ramp * c.shift_scale * 2.5 * direction / np.linalg.norm(direction)
                    + ramp * (c.shift_scale * 0.5 * rng.normal(size=z.shape))
                )
            feats.append(torch.from_numpy(self._features(z, rng)).float())
            # A smooth reference path through 3-D space, sampled per executed action.
            n_actions = c.steps * c.executed + c.chunk_length
            tau = np.linspace(0.0, 1.0, n_actions)[:, None]
            freq = rng.uniform(1.0, 3.0, size=3)
            path = 0.2 * np.sin(2 * np.pi * freq * tau + rng.uniform(0, 6.3, size=3))
            ep_chunks = np.stack(
                [path[k * c.executed : k * c.executed + c.chunk_length] for k in range(c.steps)]
            )
            ep_chunks = ep_chunks + 2e-4 * rng.normal(size=ep_chunks.shape)
            if mode in ("erratic", "both"):
                bend = np.cumsum(rng.normal(size=(c.steps, c.chunk_length, 3)), axis=1) / np.sqrt(
                    c.chunk_length
                )
                ep_chunks = ep_chunks + ramp[:, :, None] * c.jitter_scale * bend
            chunks.append(torch.from_numpy(ep_chunks).float())
            failed.append(fails)
            modes.append(mode)
        return SyntheticRollouts(feats, chunks, np.array(failed, dtype=bool), modes)
