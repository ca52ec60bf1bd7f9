"""The seeded noise stream of the noise transforms (observation, action and pixel noise) and
the ``_reset`` mask they read: below :mod:`~vlafail_rl.envs.perturbations` and
:mod:`~vlafail_rl.envs.photometric`, which both build on it."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from vlafail_rl._seeds import perturbation_seed

__all__: list[str] = []


def _reset_mask(tensordict: TensorDictBase | None, batch_size: torch.Size) -> torch.Tensor | None:
    """The ``_reset`` entry as a flat bool mask over the batch, or None (every env resets)."""
    reset = None if tensordict is None else tensordict.get("_reset", None)
    if reset is None or not batch_size:
        return None
    return reset.reshape(-1).bool()


class _NoiseStream:
    """The generator of a noise transform, reseeded at every reset from the episode's seed.

    The generator lives on the transform (it is no per-env state: one stream serves the
    whole batch, as the env's own generator did). Its seed is ``episode_seed ^ seed_xor`` of
    the first env being reset (read from ``seed_key`` of the reset's output, where ``_reset``
    is set); it is created on the device of the first tensor it draws for after a reset.
    """

    std: float
    seed_key: NestedKey
    seed_xor: int
    _seed: int | None
    _generator: torch.Generator | None

    def _init_noise(self, std: float, seed_key: NestedKey, seed_xor: int) -> None:
        if not float(std) >= 0:
            raise ValueError(f"std must be >= 0, got {std!r}")
        self.std = float(std)
        self.seed_key = seed_key
        self.seed_xor = int(seed_xor)
        self._seed = None
        self._generator = None

    def _reseed(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> None:
        seeds = tensordict_reset.get(self.seed_key, None)
        if seeds is None:
            raise KeyError(
                f"{type(self).__name__} seeds its noise from {self.seed_key!r}, which the reset "
                "did not write (ManiSkillEnv writes it; pass seed_key= for another name)"
            )
        seeds = seeds.reshape(-1)
        mask = _reset_mask(tensordict, tensordict_reset.batch_size)
        if mask is not None and bool(mask.any()):
            seeds = seeds[mask.to(seeds.device)]
        self._seed = perturbation_seed(int(seeds[0]), self.seed_xor)
        self._generator = None  # made on the device of the next draw, with this seed

    def _randn(self, shape: Sequence[int], device: torch.device) -> torch.Tensor:
        gen = self._generator
        if gen is None or gen.device != torch.device(device):
            gen = torch.Generator(device=device)
            if self._seed is not None:
                gen.manual_seed(self._seed)
            self._generator = gen
        return torch.randn(tuple(shape), generator=gen, device=device)
