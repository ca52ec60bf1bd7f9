"""Every seed the pipeline derives from its base seed, in one place.

- the calibration rollouts: ``1000 * base + 1``;
- the test rollouts of a suite: ``1000 * base + 100 + digest(suite) % 100000`` (stable
  whatever other suites are run);
- replay sampling of episode ``k`` (in scoring order) under seed ``s``: ``1000003 * s + k``;
- LLMD's ``a0*`` under seed ``s``: the policy's ``noise_seed + s`` (seed 0: its own).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PipelineSeeds"]


@dataclass(frozen=True)
class PipelineSeeds:
    """The seeds derived from the run's base ``seed`` (``PipelineConfig.seed``)."""

    base: int

    def calibration(self) -> int:
        """The base rollout seed of the ID calibration rollouts."""
        return 1000 * self.base + 1

    def suite(self, suite: str) -> int:
        """The base rollout seed of a test suite: stable whatever other suites are run."""
        from vlafail_rl.pipeline.cache import digest

        return 1000 * self.base + 100 + int(digest(suite), 16) % 100_000

    @staticmethod
    def replay(seed: int, episode: int) -> int:
        """Baseline sampling of the ``episode``-th scored episode under pipeline seed ``seed``."""
        return 1_000_003 * seed + episode

    @staticmethod
    def noise(policy_noise_seed: int | None, offset: int) -> int | None:
        """LLMD's prior-noise seed under seed ``offset`` (None: the policy has none)."""
        return None if policy_noise_seed is None else policy_noise_seed + offset
