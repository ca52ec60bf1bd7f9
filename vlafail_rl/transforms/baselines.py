"""The sampling baselines (ACE, STAC, Diff) as online TorchRL transforms.

Each re-queries the policy (any :class:`~vlafail_rl.policies.ChunkedPolicy`) at every step:
ACE and STAC draw ``samples`` chunks with :func:`~vlafail_rl.policies.sample_chunks`, Diff
evaluates the policy's optional ``flow_loss`` at ``samples`` random (flow time, noise) pairs
against the chunk the env executed (a policy without ``flow_loss`` gets a clear error). The
scores are those of the pure functions in :mod:`vlafail_rl.detectors.baselines` (see there
for the definitions)::

    env = TransformedEnv(
        ManiSkillEnv("PickCube", chunk=ChunkConfig(16, 8)),   # or SerialEnv / ParallelEnv(...)
        Compose(ACEScore(policy, cell_size), STACScore(policy), DiffScore(policy)),
    )

They hold the policy and call it at every step, so place them **outside** ``ParallelEnv``, in
the process that runs the policy (inside a worker each would need its own copy of the policy);
inside a collector worker's own env (``MultiSyncCollector``, ``RayCollector``) they are fine,
since that worker has the policy anyway.

Seeding (reproducible, independent of batching): every env of the batch has its own
``torch.Generator``, reseeded at each of its (partial) resets with
:func:`baseline_generator_seed` ``(seed, episode_seed)``, where ``episode_seed`` is the
ManiSkill seed the env wrote (``seed_key``; without it, a seed derived from the env's index
and episode count). With the same seed,
:func:`vlafail_rl.data.replay.replay_scores` ``(..., seed=baseline_generator_seed(seed,
episode_seed))`` reproduces ACE and STAC on the stored episode (it draws all steps' samples
in one batch, which consumes the generator in the same order), and Diff equals
``policy.flow_loss`` on :func:`~vlafail_rl.detectors.sample_diff_inputs` drawn step by step
from such a generator (replay draws all flow times before all noises, so its Diff differs).
Transforms with the same ``seed`` draw the same samples (ACE and STAC then score one sample
set, as replay does).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from vlafail_rl._seeds import baseline_episode_seed, unseeded_episode_seed
from vlafail_rl.detectors import ACCConfig, ace_scores, mmd_rbf_median, sample_diff_inputs
from vlafail_rl.policies import (
    ChunkedPolicy,
    FlowPolicy,
    as_chunked_policy,
    policy_batch,
    require,
    sample_chunks,
)
from vlafail_rl.transforms.scores import _reset_mask

__all__ = ["ACEScore", "DiffScore", "STACScore", "baseline_generator_seed"]


def baseline_generator_seed(seed: int, episode_seed: int) -> int:
    """The seed of a baseline transform's generator for one episode.

    Example:
        >>> baseline_generator_seed(0, 123) == baseline_generator_seed(0, 123)
        True
        >>> baseline_generator_seed(0, 123) != baseline_generator_seed(1, 123)
        True
    """
    return baseline_episode_seed(seed, episode_seed)


class _SampledBaseline(Transform):
    """Shared machinery: per-env generators, policy inputs, the score key and its spec."""

    def __init__(
        self,
        policy: ChunkedPolicy | FlowPolicy,
        samples: int,
        seed: int,
        observation_key: str,
        pixels_key: str,
        action_key: str,
        seed_key: str,
        score_key: str,
    ) -> None:
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise ValueError(f"samples must be a positive int, got {samples!r}")
        policy = as_chunked_policy(policy, observation_key, pixels_key)
        super().__init__(in_keys=list(policy.in_keys), out_keys=[score_key])
        self.policy = policy
        self.samples = samples
        self.seed = int(seed)
        self.observation_key = observation_key
        self.pixels_key = pixels_key
        self.action_key = action_key
        self.seed_key = seed_key
        self.score_key = score_key
        self._generators: list[torch.Generator] = []
        self._episodes: torch.Tensor = torch.zeros(0, dtype=torch.int64)

    # -------------------------------------------------------------------- state
    def _ensure_state(self, n: int) -> None:
        if len(self._generators) != n:
            self._episodes = torch.zeros(n, dtype=torch.int64)
            self._generators = [
                torch.Generator().manual_seed(self._generator_seed(i, None)) for i in range(n)
            ]
            self._init_state(n)

    def _init_state(self, n: int) -> None:
        """Allocates per-env detector state for ``n`` envs (subclasses with state)."""

    def _clear_state(self, mask: torch.Tensor) -> None:
        """Clears the per-env detector state of the envs in ``mask`` ``[n]``."""

    def _generator_seed(self, i: int, episode_seed: int | None) -> int:
        if episode_seed is None:  # the env writes no seed: use its index and episode count
            episode_seed = unseeded_episode_seed(i, int(self._episodes[i]))
        return baseline_generator_seed(self.seed, episode_seed)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        n = max(1, batch.numel())
        self._ensure_state(n)
        mask = _reset_mask(tensordict, batch)
        seeds = tensordict_reset.get(self.seed_key, None)
        seeds = None if seeds is None else seeds.reshape(n, -1)[:, 0].tolist()
        for i in mask.nonzero().flatten().tolist():
            episode_seed = None if seeds is None else int(seeds[i])
            self._generators[i].manual_seed(self._generator_seed(i, episode_seed))
            self._episodes[i] += 1
        self._clear_state(mask)
        tensordict_reset.set(self.score_key, torch.zeros(*batch, 1, device=tensordict_reset.device))
        return tensordict_reset

    def _inputs(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The policy's inputs of every env, ``[n, ...]``."""
        try:
            batch = policy_batch(self.policy, tensordict)
        except KeyError as err:
            raise ValueError(f"{type(self).__name__}: {err.args[0]} in the step's input") from None
        self._ensure_state(batch.batch_size[0])
        return batch

    def _write(self, next_tensordict: TensorDictBase, score: torch.Tensor) -> TensorDictBase:
        batch = next_tensordict.batch_size
        next_tensordict.set(
            self.score_key, score.reshape(*batch, 1).float().to(next_tensordict.device)
        )
        return next_tensordict

    def _sample(self, batch: TensorDictBase) -> torch.Tensor:
        """``samples`` chunks per env, each env from its own generator: ``[n, N, H, D]``."""
        out = [
            sample_chunks(self.policy, batch[i : i + 1], self.samples, self._generators[i])
            for i in range(batch.batch_size[0])
        ]
        return torch.cat(out)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.score_key] = Unbounded(
            (*observation_spec.shape, 1), device=observation_spec.device
        )
        return observation_spec


class ACEScore(_SampledBaseline):
    """Action-chunk entropy (FIPER) of ``samples`` policy samples at every step.

    Calls the policy (``sample_chunks``) at every step: place it outside ``ParallelEnv``, in
    the process that runs the policy. Seeding: see :mod:`vlafail_rl.transforms.baselines`.

    Args:
        policy: the flow policy that acts in the env.
        cell_size: ``[D]`` grid cell sizes (:func:`~vlafail_rl.detectors.ace_cell_size` of
            successful calibration actions).
        samples: sampled chunks per step (the paper: 32).
        seed: base seed of the per-env generators.
        observation_key, pixels_key: where a :class:`~vlafail_rl.policies.FlowPolicy`
            reads its inputs (any other ``ChunkedPolicy`` reads its own ``in_keys``).
        seed_key: the episode seed the env writes at reset.
        score_key: output (``[*, 1]`` float in ``next``; 0 at reset).

    Example:
        >>> import torch
        >>> from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer
        >>> cfg = FlowPolicyConfig(obs_dim=6, action_dim=4, width=32, depth=1, heads=2)
        >>> pol = FlowPolicy(cfg, Normalizer.fit(torch.randn(9, 6), torch.rand(9, 4)))
        >>> t = ACEScore(pol, cell_size=torch.full((4,), 0.1), samples=8)
        >>> t.score_key, t.samples
        ('ace_score', 8)
    """

    def __init__(
        self,
        policy: ChunkedPolicy | FlowPolicy,
        cell_size: torch.Tensor,
        samples: int = 32,
        seed: int = 0,
        observation_key: str = "observation",
        pixels_key: str = "pixels",
        seed_key: str = "episode_seed",
        score_key: str = "ace_score",
    ) -> None:
        super().__init__(
            policy, samples, seed, observation_key, pixels_key, "action", seed_key, score_key
        )
        cell = torch.as_tensor(cell_size, dtype=torch.float32).reshape(-1)
        d = self.policy.action_dim
        if cell.shape != (d,) or not bool((cell > 0).all()):
            raise ValueError(
                f"cell_size must be [D] = [{d}] positive values, got "
                f"{tuple(torch.as_tensor(cell_size).shape)}"
            )
        self.register_buffer("cell_size", cell)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        sampled = self._sample(self._inputs(tensordict))
        return self._write(next_tensordict, ace_scores(sampled, self.cell_size))


class STACScore(_SampledBaseline):
    """STAC (Sentinel): MMD between consecutive steps' sampled chunks on their overlap.

    At step k of an env it draws ``samples`` chunks and scores the biased squared MMD
    (median-heuristic RBF kernel) between the previous step's samples' actions ``R+1..R+O``
    and the current samples' actions ``1..O``, exactly as
    :func:`~vlafail_rl.detectors.stac_scores`: 0 at the first step of an episode (no previous
    samples), and the running sum with ``cumulative=True``. The previous samples are kept per
    env and cleared by that env's reset. Calls the policy at every step: place it outside
    ``ParallelEnv``. Seeding: see :mod:`vlafail_rl.transforms.baselines`.

    Args:
        policy: the flow policy that acts in the env.
        samples: sampled chunks per step (the paper: 32).
        overlap: O (default ``H - R``).
        cumulative: Sentinel's running sum over the episode.
        seed, observation_key, pixels_key, seed_key: as :class:`ACEScore`.
        score_key: output (``[*, 1]`` float in ``next``; 0 at reset).

    Example:
        >>> import torch
        >>> from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer
        >>> cfg = FlowPolicyConfig(obs_dim=6, action_dim=4, width=32, depth=1, heads=2)
        >>> pol = FlowPolicy(cfg, Normalizer.fit(torch.randn(9, 6), torch.rand(9, 4)))
        >>> STACScore(pol, samples=8).overlap
        8
    """

    def __init__(
        self,
        policy: ChunkedPolicy | FlowPolicy,
        samples: int = 32,
        overlap: int | None = None,
        cumulative: bool = False,
        seed: int = 0,
        observation_key: str = "observation",
        pixels_key: str = "pixels",
        seed_key: str = "episode_seed",
        score_key: str = "stac_score",
    ) -> None:
        super().__init__(
            policy, samples, seed, observation_key, pixels_key, "action", seed_key, score_key
        )
        p = self.policy
        self.executed = p.executed
        self.overlap = ACCConfig(p.executed, overlap).resolve_overlap(p.chunk_length)
        self.cumulative = cumulative
        self._prev: torch.Tensor | None = None
        self._has_prev = torch.zeros(0, dtype=torch.bool)
        self._total = torch.zeros(0)

    def _init_state(self, n: int) -> None:
        self._prev = None
        self._has_prev = torch.zeros(n, dtype=torch.bool)
        self._total = torch.zeros(n)

    def _clear_state(self, mask: torch.Tensor) -> None:
        self._has_prev = self._has_prev & ~mask
        self._total = self._total.masked_fill(mask, 0.0)
        if self._prev is not None:
            self._prev[mask] = 0.0

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        cur = self._sample(self._inputs(tensordict))  # [n, N, H, D]
        r, o = self.executed, self.overlap
        raw = torch.zeros(cur.shape[0], dtype=cur.dtype)
        if self._prev is not None and bool(self._has_prev.any()):
            mmd = mmd_rbf_median(self._prev[:, :, r : r + o].flatten(-2), cur[:, :, :o].flatten(-2))
            raw = torch.where(self._has_prev, mmd, raw)
        self._prev = cur
        self._has_prev = torch.ones_like(self._has_prev)
        self._total = self._total + raw.to(self._total)
        return self._write(next_tensordict, self._total if self.cumulative else raw)


class DiffScore(_SampledBaseline):
    """Diff (Diff-DAgger, for flow matching): the policy's loss against its executed chunk.

    At every step it draws ``samples`` (flow time, prior noise) pairs with
    :func:`~vlafail_rl.detectors.sample_diff_inputs` and writes
    ``policy.flow_loss(observation, chunk, t, noise)``, the mean squared velocity error with
    the chunk the env executed (``action_key``) as the pseudo-label. Calls the policy at every
    step: place it outside ``ParallelEnv``. Seeding: see :mod:`vlafail_rl.transforms.baselines`.

    Args:
        policy: the flow policy that acts in the env.
        samples: (flow time, noise) pairs per step (the paper: 32).
        action_key: the executed chunk ``[*, H, D]`` in the step's input.
        seed, observation_key, pixels_key, seed_key: as :class:`ACEScore`.
        score_key: output (``[*, 1]`` float in ``next``; 0 at reset).

    Example:
        >>> import torch
        >>> from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer
        >>> cfg = FlowPolicyConfig(obs_dim=6, action_dim=4, width=32, depth=1, heads=2)
        >>> pol = FlowPolicy(cfg, Normalizer.fit(torch.randn(9, 6), torch.rand(9, 4)))
        >>> DiffScore(pol).score_key
        'diff_score'
    """

    def __init__(
        self,
        policy: ChunkedPolicy | FlowPolicy,
        samples: int = 32,
        seed: int = 0,
        observation_key: str = "observation",
        pixels_key: str = "pixels",
        action_key: str = "action",
        seed_key: str = "episode_seed",
        score_key: str = "diff_score",
    ) -> None:
        super().__init__(
            policy, samples, seed, observation_key, pixels_key, action_key, seed_key, score_key
        )
        require(self.policy, "flow_loss", "DiffScore")
        self.in_keys = [*self.in_keys, action_key]

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch = self._inputs(tensordict)
        n = batch.batch_size[0]
        chunk = tensordict.get(self.action_key, None)
        if chunk is None:
            raise ValueError(f"DiffScore needs the executed chunk {self.action_key!r}")
        p = self.policy
        chunk = chunk.reshape(n, p.chunk_length, p.action_dim).float()
        h, d_noise = p.noise_shape
        scores = []
        with torch.no_grad():
            for i in range(n):
                t, eps = sample_diff_inputs(
                    1, self.samples, h, d_noise, generator=self._generators[i]
                )
                scores.append(p.flow_loss(batch[i : i + 1], chunk[i : i + 1], t, eps))
        return self._write(next_tensordict, torch.cat(scores))
