"""Every seed the package derives from another, in one place.

A run is reproducible from its base seed alone: each derived seed is a pure function of the
seed it comes from and of a fixed salt naming its use, so two uses never draw from the same
stream and adding a use never shifts another. The derivations mix with numpy's
``SeedSequence`` (hashing, not arithmetic: neighbouring base seeds give unrelated streams),
except :func:`suite_seed`, which keeps its readable ``1000 * base + 100 + ...`` form.

| seed | of | used by |
|---|---|---|
| :func:`env_episode_seed` | a ManiSkillEnv's base seed, env index, episode count | ``ManiSkillEnv`` resets |
| :func:`collection_episode_seed` | a collection's base seed, episode index | scored collection |
| :func:`suite_seed` | the pipeline's base seed, a suite name | the pipeline's test collections |
| :func:`baseline_episode_seed` | a baseline transform's seed, the episode's ManiSkill seed | ACE / STAC sampling, live and replayed |
| :func:`unseeded_episode_seed` | an env index, its episode count | baselines on an env that writes no seed |
| :func:`perturbation_seed` | the episode's ManiSkill seed | a suite's observation / action noise; pixel noise (``PIXEL_NOISE_SALT``) |
| :class:`PipelineSeeds` | the pipeline's base seed | its calibration / test collections, replay sampling, LLMD's a0* |
"""  # noqa: E501

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PERTURBATION_SALT",
    "PIXEL_NOISE_SALT",
    "PipelineSeeds",
    "baseline_episode_seed",
    "collection_episode_seed",
    "env_episode_seed",
    "mix",
    "perturbation_seed",
    "suite_seed",
    "unseeded_episode_seed",
]

_MASK = 0xFFFFFFFF
_COLLECTION_SALT = 7
_BASELINE_SALT = 0xBA5E
PERTURBATION_SALT = 0x5EED
"""XOR-ed with an episode's ManiSkill seed to seed a suite's noise in that episode."""
PIXEL_NOISE_SALT = PERTURBATION_SALT ^ 0x9A1E
"""The same for a suite's pixel noise (its own stream, apart from the observation noise's)."""


def mix(*parts: int) -> int:
    """A 32-bit seed hashed from non-negative ``parts`` (each taken modulo 2^32)."""
    return int(np.random.SeedSequence([int(p) & _MASK for p in parts]).generate_state(1)[0])


def env_episode_seed(base: int, env: int, count: int) -> int:
    """The ManiSkill seed of episode ``count`` of env ``env`` of a ManiSkillEnv seeded
    ``base`` (below 2^31, as ManiSkill takes it).

    Example:
        >>> env_episode_seed(0, 0, 0) == env_episode_seed(0, 0, 0) != env_episode_seed(0, 0, 1)
        True
    """
    return mix(base, env, count) % 2**31


def collection_episode_seed(base: int, index: int) -> int:
    """The ManiSkill seed of episode ``index`` of a collection seeded ``base``: fixed by the
    index alone, whatever worker runs it or in what order (so resumed collections match)."""
    return mix(base, _COLLECTION_SALT, index) % 2**31


def suite_seed(base: int, suite: str) -> int:
    """The base rollout seed of the pipeline's test suite ``suite``: stable whatever other
    suites run, and apart from the calibration rollouts (seeded ``base``)."""
    text = json.dumps(suite, sort_keys=True, default=str, allow_nan=True)
    return 1000 * base + 100 + int(hashlib.sha256(text.encode()).hexdigest()[:16], 16) % 100_000


def baseline_episode_seed(seed: int, episode_seed: int) -> int:
    """The seed of a sampling baseline's generator for one episode: live transforms and the
    replay of a stored episode draw the same samples from it."""
    return mix(seed, _BASELINE_SALT, episode_seed)


def unseeded_episode_seed(env: int, count: int) -> int:
    """A stand-in episode seed for an env that writes none: its index and episode count."""
    return mix(env, count)


def perturbation_seed(episode_seed: int, salt: int = PERTURBATION_SALT) -> int:
    """The seed of a suite's observation / action noise in one episode."""
    return int(episode_seed) ^ int(salt)


@dataclass(frozen=True)
class PipelineSeeds:
    """The seeds the pipeline derives from its base seed (``PipelineConfig.seed``).

    - the calibration rollouts: ``1000 * base + 1``;
    - the test rollouts of a suite: :func:`suite_seed`;
    - replay sampling of episode ``k`` (in scoring order) under seed ``s``:
      ``1000003 * s + k``;
    - LLMD's ``a0*`` under seed ``s``: the policy's ``noise_seed + s`` (seed 0: its own).
    """

    base: int

    def calibration(self) -> int:
        """The base rollout seed of the ID calibration rollouts."""
        return 1000 * self.base + 1

    def suite(self, suite: str) -> int:
        """The base rollout seed of a test suite (:func:`suite_seed`)."""
        return suite_seed(self.base, suite)

    @staticmethod
    def replay(seed: int, episode: int) -> int:
        """Baseline sampling of the ``episode``-th scored episode under pipeline seed ``seed``."""
        return 1_000_003 * seed + episode

    @staticmethod
    def noise(policy_noise_seed: int | None, offset: int) -> int | None:
        """LLMD's prior-noise seed under seed ``offset`` (None: the policy has none)."""
        return None if policy_noise_seed is None else policy_noise_seed + offset
