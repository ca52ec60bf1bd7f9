"""LLMD, ACC and FAIL as TorchRL transforms: every collected step carries failure scores.

Append them to the environment of a collector::

    env = TransformedEnv(
        ParallelEnv(2, make_env),        # or a single ManiSkillEnv, or a GPU-batched one
        Compose(LLMDScore(stats), ACCScore(executed=8), FailureMonitor(thresholds)),
    )

- :class:`LLMDScore` reads the LLMD features the policy module wrote next to its action (so
  it must sit *outside* ``ParallelEnv``, in the process that runs the policy) and writes the
  score of that policy query into the step's ``next`` data.
- :class:`ACCScore` reads the predicted absolute end-effector positions of the chunk the env
  executed (``chunk_ee_pos``, written by :class:`~vlafail_rl.envs.ManiSkillEnv` itself, so it
  also works inside workers), carries per-env state (previous chunk, EMA, query count) and
  writes the raw and smoothed scores.
- :class:`FailureMonitor` turns calibrated thresholds into the per-step alarm, the latched
  episode alarm and the first alarm step, for FAIL (the OR of its members) or one detector.

Per-env state lives in the tensordict, as TorchRL's ``StepCounter`` keeps its count: ACC's
previous chunk, EMA and query count (``acc_prev_chunk``, ``acc_ema``, ``acc_queries``) and the
monitor's latched alarm, first alarm step, step and step count. A reset writes it, cleared for
the envs being reset and kept for the others (the ``_reset`` mask of a partial reset); a step
reads it from its input (where ``step_mdp`` carried it from the previous ``next``) and writes
the new state into ``next``. The transform objects hold settings only, so one object serves
any batch, and a batched env, collector or worker carries the state with the data. Every key
written, state included, is declared in the observation spec, the state also in the state
spec (so batched envs hand it to transforms in their workers), the LLMD features read in the
action spec (the policy writes them with the action, so ``check_env_specs``, ``rand_step``
and ``rollout()`` without a policy work on scored envs), and key names are constructor
arguments.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Compose, Transform

from vlafail_rl.calibration import ThresholdSet
from vlafail_rl.detectors import ACCConfig, LLMDStatistics, acc_update, or_alarm

__all__ = ["ACCScore", "FailureMonitor", "LLMDScore", "scored_transforms"]


def _reset_mask(tensordict: TensorDictBase, batch: torch.Size) -> torch.Tensor:
    """The envs being reset, flattened to ``[B]`` (all of them on a full reset)."""
    n = max(1, batch.numel())
    mask = tensordict.get("_reset", None) if tensordict is not None else None
    if mask is None:
        return torch.ones(n, dtype=torch.bool)
    return mask.reshape(n).cpu()


class LLMDScore(Transform):
    """Writes the LLMD score of each policy query.

    Args:
        stats: fitted :class:`~vlafail_rl.detectors.LLMDStatistics`.
        features_key: where the policy module wrote its features ``[*, H, F]``; declared in
            the action spec (float32, F and H from the statistics, H from the env's chunk
            where the statistics do not record it), so that random actions include features.
        score_key: where the score goes (``[*, 1]`` float, in the step's ``next`` data; 0 at
            reset, before any query).
        expected_fingerprint: if given, the policy checkpoint the statistics must belong to.

    Raises:
        ValueError: at the first step without features (a policy that writes none), or when
            the features do not match the statistics.

    Example:
        >>> import torch
        >>> from vlafail_rl.detectors import LLMDStatistics
        >>> stats = LLMDStatistics.fit([torch.randn(64, 16, 8)])
        >>> t = LLMDScore(stats)
        >>> t.score_key
        'llmd_score'
    """

    def __init__(
        self,
        stats: LLMDStatistics,
        features_key: str = "llmd_features",
        score_key: str = "llmd_score",
        expected_fingerprint: str | None = None,
    ) -> None:
        super().__init__(in_keys=[features_key], out_keys=[score_key])
        if expected_fingerprint is not None:
            stats.check_compatible(fingerprint=expected_fingerprint)
        self.stats = stats
        self.features_key = features_key
        self.score_key = score_key

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        feats = tensordict.get(self.features_key, None)
        if feats is None:
            raise ValueError(
                f"no {self.features_key!r} in the step's input: the policy writes no LLMD "
                "features (use FlowPolicyActor(features=True)), or LLMDScore sits inside a "
                "ParallelEnv worker, where keys the policy writes never arrive"
            )
        batch = next_tensordict.batch_size
        flat = feats.reshape(-1, *feats.shape[-2:])
        score = self.stats.score(flat).to(torch.float32)
        next_tensordict.set(self.score_key, score.reshape(*batch, 1).to(next_tensordict.device))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        tensordict_reset.set(
            self.score_key,
            torch.zeros(*tensordict_reset.batch_size, 1, device=tensordict_reset.device),
        )
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.score_key] = Unbounded(
            (*observation_spec.shape, 1), device=observation_spec.device
        )
        return observation_spec

    def _feature_shape(self, action_spec: Composite) -> tuple[int, int]:
        """``(H, F)`` of the features: F from the statistics; H from them too where they know
        it, else the env's chunk length (the policy writes one feature token per action)."""
        stats = self.stats
        tokens = stats.num_tokens or (stats.mean.shape[0] if stats.token_wise else 0)
        if not tokens:
            action = action_spec.get("action", None) if action_spec is not None else None
            if action is None or len(action.shape) < len(action_spec.shape) + 2:
                raise ValueError(
                    "LLMDScore cannot tell the number of feature tokens H: the statistics do "
                    "not record it (global statistics with num_tokens=0) and the env's action "
                    "is not a chunk [*, H, D]"
                )
            tokens = int(action.shape[-2])
        return int(tokens), int(stats.feature_dim)

    def transform_action_spec(self, action_spec: Composite) -> Composite:
        """Declares the features among the step's inputs, as the policy writes them.

        They sit in the action spec because the policy writes them next to the action at every
        step: ``rand_action`` / ``rand_step`` (and so ``check_env_specs`` and ``rollout()``
        without a policy) then draw random features, which give finite scores, and the key is
        part of every spec-driven buffer. The base env ignores the entry.
        """
        h, f = self._feature_shape(action_spec)
        action_spec[self.features_key] = Unbounded(
            (*action_spec.shape, h, f), dtype=torch.float32, device=action_spec.device
        )
        return action_spec


def _reset_flags(
    tensordict: TensorDictBase | None, batch: torch.Size, device: torch.device | None
) -> torch.Tensor | None:
    """The envs being reset, shaped as the batch (``[]`` for one env); None when the input
    carries no ``_reset`` (a full reset)."""
    mask = tensordict.get("_reset", None) if tensordict is not None else None
    if mask is None:
        return None
    mask = mask.to(device)
    if mask.ndim > len(batch):  # the done-shaped [*batch, 1] reset signal
        mask = mask.flatten(len(batch), -1).any(-1)
    return mask.reshape(batch)


def _carried(
    tensordict: TensorDictBase | None, keys: tuple[str, ...]
) -> tuple[torch.Tensor, ...] | None:
    """The state entries ``keys`` of ``tensordict``, or None if it is None or lacks one."""
    if tensordict is None:
        return None
    values = tuple(tensordict.get(k, None) for k in keys)
    return None if any(v is None for v in values) else values


def _missing_state(owner: str, keys: tuple[str, ...], tensordict: TensorDictBase) -> ValueError:
    lacking = [k for k in keys if k not in tensordict.keys()]
    return ValueError(
        f"{owner}: no {lacking} in the step's input: the transform keeps its per-env state in "
        "the tensordict (declared in the observation and state specs) and reads the previous "
        "one there; step the env with the tensordict its reset or previous step (through "
        "step_mdp) returned, and let the policy write into that tensordict"
    )


class ACCScore(Transform):
    """Writes ACC's raw and smoothed score of each policy query, with per-env state.

    Args:
        executed: R, actions executed per query.
        overlap, v_min, ema, velocity_norm, start: as
            :func:`vlafail_rl.detectors.acc_scores` (``start="debiased"`` divides the EMA by
            ``1 - ema^k``; the default ``"zero"`` is the paper's equation); ``alpha`` is the
            deprecated name of ``ema``.
        positions_key: the chunk's predicted absolute end-effector positions ``[*, H, 3]``.
        raw_key, score_key: output keys (``[*, 1]`` float; 0 at reset).
        prev_chunk_key, ema_key, count_key: the per-env state (the fields of
            :class:`~vlafail_rl.detectors.ACCState`): the last chunk ``[*, H, 3]`` (zeros
            after a reset), the EMA ``[*, 1]`` (in the chunk's dtype) and the queries since
            the reset ``[*, 1]`` int64 (an env has a previous chunk when it is > 0).

    The state travels in the tensordict like TorchRL's ``StepCounter``: written at reset (kept
    for the envs a partial reset leaves running, cleared for the others) and into each step's
    ``next`` data, declared in the observation spec (so ``step_mdp`` carries it to the next
    step's input) and in the state spec (so batched envs hand it to their workers); H and the
    dtype come from the env's ``positions_key`` spec.

    Example:
        >>> t = ACCScore(executed=8)
        >>> t.score_key, t.raw_key
        ('acc_score', 'acc_raw')
        >>> t.state_keys
        ('acc_prev_chunk', 'acc_ema', 'acc_queries')
    """

    def __init__(
        self,
        executed: int,
        overlap: int | None = None,
        v_min: float = ACCConfig.v_min,
        ema: float = ACCConfig.ema,
        velocity_norm: bool = True,
        positions_key: str = "chunk_ee_pos",
        raw_key: str = "acc_raw",
        score_key: str = "acc_score",
        start: str = ACCConfig.start,
        *,
        alpha: float | None = None,
        prev_chunk_key: str = "acc_prev_chunk",
        ema_key: str = "acc_ema",
        count_key: str = "acc_queries",
    ) -> None:
        super().__init__(in_keys=[positions_key], out_keys=[raw_key, score_key])
        if alpha is not None:
            import warnings

            warnings.warn(
                "ACCScore(alpha=...) is deprecated and will be removed in 0.3; use ema=",
                DeprecationWarning,
                stacklevel=2,
            )
            ema = alpha
        self.config = ACCConfig(executed, overlap, v_min, ema, velocity_norm, start)
        self.positions_key = positions_key
        self.raw_key = raw_key
        self.score_key = score_key
        self.prev_chunk_key = prev_chunk_key
        self.ema_key = ema_key
        self.count_key = count_key
        self.chunk_length: int | None = None
        """H, once the env's specs or its first chunk were seen."""

    @property
    def state_keys(self) -> tuple[str, str, str]:
        """The keys of the per-env state: previous chunk, EMA, query count."""
        return (self.prev_chunk_key, self.ema_key, self.count_key)

    @classmethod
    def from_config(cls, config: ACCConfig, **keys: Any) -> ACCScore:
        """The transform of one :class:`~vlafail_rl.detectors.ACCConfig`; ``keys`` are the
        key-name arguments (``positions_key``, ``raw_key``, ``score_key``, ...).

        Example:
            >>> from vlafail_rl.detectors import ACCConfig
            >>> ACCScore.from_config(ACCConfig(executed=8, v_min=0.01)).config.v_min
            0.01
        """
        c = config
        return cls(c.executed, c.overlap, c.v_min, c.ema, c.velocity_norm, start=c.start, **keys)

    def settings(self) -> dict[str, Any]:
        """The settings scores depend on, named as a thresholds file's ``bound_to.acc``."""
        c = self.config
        out: dict[str, Any] = {"executed": c.executed, "v_min": c.v_min, "ema": c.ema}
        out["start"] = c.start
        if self.chunk_length is not None:
            out["chunk_length"] = self.chunk_length
        return out

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        positions = next_tensordict.get(self.positions_key, None)
        if positions is None:
            raise ValueError(
                f"no {self.positions_key!r} in the env's output: ACCScore needs an env with "
                "chunk execution (ManiSkillEnv(chunk=ChunkConfig(H, R)))"
            )
        state = _carried(tensordict, self.state_keys)
        if state is None:
            raise _missing_state("ACCScore", self.state_keys, tensordict)
        batch = next_tensordict.batch_size
        chunk = positions.reshape(max(1, batch.numel()), *positions.shape[-2:])
        if self.chunk_length is None:
            self.chunk_length = int(chunk.shape[1])
        prev_chunk, ema, count = state
        raw, smoothed, score = acc_update(prev_chunk, ema, count, chunk, self.config)
        next_tensordict.set(self.raw_key, raw.reshape(*batch, 1).float())
        next_tensordict.set(self.score_key, score.reshape(*batch, 1).float())
        # a copy: the state must not share its storage with the env's output
        next_tensordict.set(self.prev_chunk_key, positions.clone())
        next_tensordict.set(self.ema_key, smoothed.reshape(*batch, 1))
        next_tensordict.set(self.count_key, (state[2] + 1).reshape(*batch, 1))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        zeros = torch.zeros(*batch, 1, device=tensordict_reset.device)
        tensordict_reset.set(self.raw_key, zeros)
        tensordict_reset.set(self.score_key, zeros.clone())
        positions = tensordict_reset.get(self.positions_key, None)
        if positions is None:  # not a chunked env: the first step says so
            return tensordict_reset
        reset = _reset_flags(tensordict, batch, positions.device)
        state = _carried(tensordict, self.state_keys) if reset is not None else None
        if state is None:  # a full reset, or nothing to carry
            prev_chunk = torch.zeros_like(positions)
            ema = torch.zeros(*batch, 1, dtype=positions.dtype, device=positions.device)
            count = torch.zeros(*batch, 1, dtype=torch.int64, device=positions.device)
        else:  # keep the state of the envs not being reset
            prev_chunk, ema, count = (s.to(positions.device) for s in state)
            prev_chunk = prev_chunk.masked_fill(reset[..., None, None], 0.0)
            ema = ema.masked_fill(reset[..., None], 0.0)
            count = count.masked_fill(reset[..., None], 0)
        tensordict_reset.set(self.prev_chunk_key, prev_chunk)
        tensordict_reset.set(self.ema_key, ema)
        tensordict_reset.set(self.count_key, count)
        return tensordict_reset

    def _state_specs(self, chunk: TensorSpec, shape: torch.Size, device: Any) -> dict[str, Any]:
        self.chunk_length = int(chunk.shape[-2])
        return {
            self.prev_chunk_key: Unbounded(
                (*shape, *chunk.shape[-2:]), dtype=chunk.dtype, device=device
            ),
            self.ema_key: Unbounded((*shape, 1), dtype=chunk.dtype, device=device),
            self.count_key: Unbounded((*shape, 1), dtype=torch.int64, device=device),
        }

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape, device = observation_spec.shape, observation_spec.device
        for key in (self.raw_key, self.score_key):
            observation_spec[key] = Unbounded((*shape, 1), device=device)
        chunk = observation_spec.get(self.positions_key, None)
        if chunk is not None:  # else not a chunked env: the first step says so
            for key, spec in self._state_specs(chunk, shape, device).items():
                observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        """Declares the state among the env's inputs too (as ``StepCounter`` does), so that a
        batched env holding this transform in its workers hands each its previous state."""
        input_spec = super().transform_input_spec(input_spec)
        parent = self.parent
        if parent is None:
            return input_spec
        chunk = parent.output_spec["full_observation_spec"].get(self.positions_key, None)
        if chunk is None:
            return input_spec
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        state_spec = input_spec["full_state_spec"]
        for key, spec in self._state_specs(chunk, state_spec.shape, state_spec.device).items():
            state_spec[key] = spec
        return input_spec


class FailureMonitor(Transform):
    """Calibrated alarms: per step, latched per episode, and the first alarm step.

    With several detectors the alarm is FAIL's OR rule: any score strictly above its
    calibrated threshold. Hand ``alarm_key`` / ``latched_key`` to your own reaction (stop the
    robot, call a human); ``scripts/`` shows one.

    Args:
        thresholds: the calibrated :class:`~vlafail_rl.calibration.ThresholdSet`.
        detectors: detector names to OR (default: the set's FAIL members, else all).
        score_keys: detector name -> score key (default ``"<name>_score"``).
        alarm_key, latched_key, first_alarm_key, step_key: output keys.
        check_binding: check the score transforms of the same env against what the
            thresholds are bound to (see below); False only for thresholds written by hand.
        count_key: the steps since the reset (``[*, 1]`` int64; ``step_key`` + 1 after a
            step, 0 after a reset), the one state entry that is no output.

    The monitor's state is its outputs ``latched_key``, ``first_alarm_key`` and ``step_key``
    with ``count_key``; they travel in the tensordict as ``StepCounter``'s count does (written
    at reset, kept for the envs a partial reset leaves running, read from each step's input
    and written into its ``next`` data), declared in the observation and state specs.

    The thresholds hold only for scores computed as during calibration. When the env is
    built (its specs) and at the first reset and step, the monitor compares the
    :class:`ACCScore` and :class:`LLMDScore` of its env with the thresholds' ``bound_to``:
    ACC's ``executed``, ``v_min``, ``ema``, ``start`` and chunk length, the LLMD statistics'
    digest and their checkpoint. A difference is a ValueError naming the field and both
    values. :func:`scored_transforms` builds a matching stack from the thresholds.

    Raises:
        ValueError: if the thresholds file lacks one of ``detectors``, or (at build, reset or
            the first step) a score transform of the env differs from the thresholds' binding.

    Example:
        >>> from vlafail_rl.calibration import calibrate
        >>> ts = calibrate({"llmd": [[1.0], [2.0]], "acc": [[0.1], [0.2]]}, alpha=0.5)
        >>> FailureMonitor(ts).detectors
        ('acc', 'llmd')
        >>> FailureMonitor(ts).state_keys
        ('fail_alarm_latched', 'fail_first_alarm_step', 'fail_step', 'fail_step_count')
    """

    def __init__(
        self,
        thresholds: ThresholdSet,
        detectors: tuple[str, ...] | list[str] | None = None,
        score_keys: dict[str, str] | None = None,
        alarm_key: str = "fail_alarm",
        latched_key: str = "fail_alarm_latched",
        first_alarm_key: str = "fail_first_alarm_step",
        step_key: str = "fail_step",
        check_binding: bool = True,
        *,
        count_key: str = "fail_step_count",
    ) -> None:
        names = tuple(detectors or thresholds.fail_members or tuple(thresholds.detectors))
        thresholds.require(names)
        self.bound_to = dict(thresholds.bound_to)
        self.check_binding = check_binding
        self._checked: set[str] = set()
        self._step_checked = False
        keys = {n: (score_keys or {}).get(n, f"{n}_score") for n in names}
        super().__init__(
            in_keys=list(keys.values()),
            out_keys=[alarm_key, latched_key, first_alarm_key, step_key],
        )
        self.detectors = names
        self.score_keys = keys
        self.taus = {n: float(thresholds[n]) for n in names}
        self.alarm_key = alarm_key
        self.latched_key = latched_key
        self.first_alarm_key = first_alarm_key
        self.step_key = step_key
        self.count_key = count_key

    @property
    def state_keys(self) -> tuple[str, str, str, str]:
        """The keys of the per-env state: latched alarm, first alarm step, step, count."""
        return (self.latched_key, self.first_alarm_key, self.step_key, self.count_key)

    def _score_transforms(self) -> list[Transform]:
        """The transforms of the env this monitor sits in (outermost TransformedEnv first)."""
        from torchrl.envs import TransformedEnv

        env = self.container
        found: list[Transform] = []
        while isinstance(env, TransformedEnv):
            stack = [env.transform]
            while stack:
                t = stack.pop(0)
                if isinstance(t, Compose):
                    stack = list(t.transforms) + stack
                else:
                    found.append(t)
            env = env.base_env
        return found

    def _check_stack(self) -> None:
        """Compares the env's score transforms with the thresholds' binding (once each)."""
        if not self.check_binding or not self.bound_to or self.container is None:
            return
        for t in self._score_transforms():
            diffs: list[str] = []
            if isinstance(t, ACCScore) and "acc" in self.bound_to and "acc" in self.detectors:
                bound, have = self.bound_to["acc"], t.settings()
                if "acc" + str(have.get("chunk_length")) in self._checked:
                    continue
                diffs = [
                    f"ACC {k}={have[k]!r} (the thresholds were calibrated with {bound[k]!r})"
                    for k in ("executed", "v_min", "ema", "start", "chunk_length")
                    if k in have and k in bound and have[k] != bound[k]
                ]
                self._checked.add("acc" + str(have.get("chunk_length")))
            elif (
                isinstance(t, LLMDScore)
                and "llmd" in self.detectors
                and "llmd" not in self._checked
            ):
                want = self.bound_to.get("llmd_stats")
                if want is not None and t.stats.digest() != want:
                    diffs.append(
                        f"LLMD statistics {t.stats.digest()!r} (the thresholds were calibrated "
                        f"with statistics {want!r})"
                    )
                ckpt, fp = self.bound_to.get("checkpoint"), t.stats.checkpoint_fingerprint
                if ckpt is not None and fp and fp != ckpt:
                    diffs.append(
                        f"statistics of checkpoint {fp!r} (the thresholds belong to checkpoint "
                        f"{ckpt!r})"
                    )
                self._checked.add("llmd")
            if diffs:
                raise ValueError(
                    "FailureMonitor: the score transforms do not compute the scores its "
                    f"thresholds were calibrated on: {'; '.join(diffs)}. Build the transforms "
                    "from the thresholds (vlafail_rl.transforms.scored_transforms) or "
                    "recalibrate on rollouts scored with these settings"
                )

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if not self._step_checked:  # once, at the first step (ACC's chunk length is known)
            self._check_stack()
            self._step_checked = True
        batch = next_tensordict.batch_size
        n = max(1, batch.numel())
        scores = []
        for key in self.score_keys.values():
            score = next_tensordict.get(key, None)
            if score is None:
                raise ValueError(
                    f"FailureMonitor needs {key!r}; place its score transform before it"
                )
            scores.append(score.reshape(n))
        alarm = or_alarm(scores, [self.taus[name] for name in self.score_keys])
        state = _carried(tensordict, self.state_keys)
        if state is None:
            raise _missing_state("FailureMonitor", self.state_keys, tensordict)
        latched, first, _, count = (s.reshape(n) for s in state)
        new = alarm & ~latched
        next_tensordict.set(self.alarm_key, alarm.reshape(*batch, 1))
        next_tensordict.set(self.latched_key, (latched | alarm).reshape(*batch, 1))
        next_tensordict.set(self.first_alarm_key, torch.where(new, count, first).reshape(*batch, 1))
        next_tensordict.set(self.step_key, count.reshape(*batch, 1).clone())
        next_tensordict.set(self.count_key, (count + 1).reshape(*batch, 1))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        self._check_stack()
        batch, device = tensordict_reset.batch_size, tensordict_reset.device
        shape = (*batch, 1)
        tensordict_reset.set(self.alarm_key, torch.zeros(shape, dtype=torch.bool, device=device))
        reset = _reset_flags(tensordict, batch, device)
        state = _carried(tensordict, self.state_keys) if reset is not None else None
        if state is None:  # a full reset, or nothing to carry
            state = (
                torch.zeros(shape, dtype=torch.bool, device=device),
                torch.full(shape, -1, dtype=torch.int64, device=device),
                torch.zeros(shape, dtype=torch.int64, device=device),
                torch.zeros(shape, dtype=torch.int64, device=device),
            )
        else:  # keep the state of the envs not being reset
            mask = reset[..., None]
            latched, first, step, count = (s.to(device) for s in state)
            state = (
                latched.masked_fill(mask, False),
                first.masked_fill(mask, -1),
                step.masked_fill(mask, 0),
                count.masked_fill(mask, 0),
            )
        for key, value in zip(self.state_keys, state, strict=True):
            tensordict_reset.set(key, value)
        return tensordict_reset

    def _state_specs(self, shape: torch.Size, device: Any) -> dict[str, Any]:
        shape = (*shape, 1)
        return {
            self.latched_key: Categorical(2, shape=shape, dtype=torch.bool, device=device),
            self.first_alarm_key: Unbounded(shape, dtype=torch.int64, device=device),
            self.step_key: Unbounded(shape, dtype=torch.int64, device=device),
            self.count_key: Unbounded(shape, dtype=torch.int64, device=device),
        }

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._check_stack()
        shape, dev = observation_spec.shape, observation_spec.device
        observation_spec[self.alarm_key] = Categorical(
            2, shape=(*shape, 1), dtype=torch.bool, device=dev
        )
        for key, spec in self._state_specs(shape, dev).items():
            observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        """Declares the state among the env's inputs too (as ``StepCounter`` does), so that a
        batched env holding this transform in its workers hands each its previous state."""
        input_spec = super().transform_input_spec(input_spec)
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        state_spec = input_spec["full_state_spec"]
        for key, spec in self._state_specs(state_spec.shape, state_spec.device).items():
            state_spec[key] = spec
        return input_spec


def scored_transforms(
    thresholds: ThresholdSet,
    stats: LLMDStatistics,
    *,
    overlap: int | None = None,
    **monitor_kwargs: Any,
) -> Compose:
    """LLMD, ACC and FAIL's monitor with exactly the settings ``thresholds`` were calibrated
    with: ACC's ``executed``, ``v_min``, ``ema`` and ``start`` come from the thresholds'
    binding, and the statistics must be the ones they were calibrated on.

    Append the result to a chunked :class:`~vlafail_rl.envs.ManiSkillEnv` (in the process
    that runs the policy), e.g. ``TransformedEnv(env, scored_transforms(ts, stats))``.

    Raises:
        ValueError: if the thresholds record no ACC settings, or ``stats`` are not the
            statistics (or not of the checkpoint) the thresholds were calibrated with.

    Example:
        >>> import dataclasses, torch
        >>> from vlafail_rl.calibration import calibrate
        >>> from vlafail_rl.detectors import LLMDStatistics
        >>> stats = LLMDStatistics.fit([torch.randn(64, 16, 8)])
        >>> acc = {"chunk_length": 16, "executed": 8, "v_min": 0.011, "ema": 0.9, "start": "zero"}
        >>> ts = calibrate({"llmd": [[1.0], [2.0]], "acc": [[0.1], [0.2]]}, alpha=0.5)
        >>> ts = dataclasses.replace(ts, bound_to={"acc": acc, "llmd_stats": stats.digest()})
        >>> [type(t).__name__ for t in scored_transforms(ts, stats)]
        ['LLMDScore', 'ACCScore', 'FailureMonitor']
        >>> scored_transforms(ts, stats)[1].config.v_min
        0.011
    """
    acc = thresholds.acc_settings()
    want = thresholds.bound_to.get("llmd_stats")
    if want is not None and stats.digest() != want:
        raise ValueError(
            f"the LLMD statistics (digest {stats.digest()!r}) are not the ones the thresholds "
            f"were calibrated with ({want!r}): load the statistics of that calibration"
        )
    return Compose(
        LLMDScore(stats, expected_fingerprint=thresholds.bound_to.get("checkpoint")),
        ACCScore.from_config(
            ACCConfig(
                executed=int(acc["executed"]),
                overlap=overlap,
                v_min=float(acc["v_min"]),
                ema=float(acc["ema"]),
                start=str(acc.get("start", ACCConfig.start)),
            )
        ),
        FailureMonitor(thresholds, **monitor_kwargs),
    )
