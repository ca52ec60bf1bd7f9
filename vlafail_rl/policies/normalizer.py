"""Normalisation statistics of observations and actions, kept outside the model.

As in LeRobot, the network works in normalised units and the statistics live beside it (saved
with a checkpoint as their own safetensors file), so that they are never trained and a policy
can be re-normalised for a new dataset without touching its weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

__all__ = ["Normalizer"]


@dataclass
class Normalizer:
    """Per-dimension mean and standard deviation of observations and actions.

    Example:
        >>> obs, act = torch.randn(100, 5) * 3 + 1, torch.rand(100, 2)
        >>> norm = Normalizer.fit(obs, act)
        >>> torch.allclose(norm.unnormalize_action(norm.normalize_action(act)), act, atol=1e-6)
        True
    """

    obs_mean: torch.Tensor
    obs_std: torch.Tensor
    action_mean: torch.Tensor
    action_std: torch.Tensor

    @classmethod
    def fit(cls, obs: torch.Tensor, actions: torch.Tensor, min_std: float = 1e-2) -> Normalizer:
        """Statistics over ``[..., obs_dim]`` observations and ``[..., action_dim]`` actions.

        ``min_std`` floors the deviation of near-constant dimensions (e.g. a flag that never
        changes in the demonstrations), so that they are not blown up at test time.
        """
        o = obs.reshape(-1, obs.shape[-1]).double()
        a = actions.reshape(-1, actions.shape[-1]).double()
        return cls(
            obs_mean=o.mean(0).float(),
            obs_std=o.std(0).clamp_min(min_std).float(),
            action_mean=a.mean(0).float(),
            action_std=a.std(0).clamp_min(min_std).float(),
        )

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean.to(obs)) / self.obs_std.to(obs)

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.action_mean.to(action)) / self.action_std.to(action)

    def unnormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return action * self.action_std.to(action) + self.action_mean.to(action)

    def save(self, path: str | Path) -> None:
        save_file(
            {
                k: getattr(self, k).contiguous()
                for k in ("obs_mean", "obs_std", "action_mean", "action_std")
            },
            str(path),
        )

    @classmethod
    def load(cls, path: str | Path) -> Normalizer:
        from safetensors import SafetensorError

        try:
            t = load_file(str(path))
        except (SafetensorError, OSError) as err:
            raise ValueError(f"normaliser {path} is missing, corrupt or truncated: {err}") from None
        return cls.from_tensors(t, path)

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor], source: object) -> Normalizer:
        """From the tensors of a normaliser file; errors name ``source``."""
        keys = ("obs_mean", "obs_std", "action_mean", "action_std")
        missing = [k for k in keys if k not in tensors]
        if missing:
            raise ValueError(f"normaliser {source} lacks the tensors {missing}")
        return cls(*(tensors[k] for k in keys))
