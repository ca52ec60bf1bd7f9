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
  also works inside workers), keeps per-env state (previous chunk, EMA) and writes the raw and
  smoothed scores.
- :class:`FailureMonitor` turns calibrated thresholds into the per-step alarm, the latched
  episode alarm and the first alarm step, for FAIL (the OR of its members) or one detector.

State lives in each transform and is reset per env on (partial) resets; every key written is
declared in the observation spec, the LLMD features read in the action spec (the policy writes
them with the action, so ``check_env_specs``, ``rand_step`` and ``rollout()`` without a policy
work on scored envs), and key names are constructor arguments.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Compose, Transform

from vlafail_rl.calibration import ThresholdSet
from vlafail_rl.detectors import ACCConfig, ACCState, LLMDStatistics, acc_step, or_alarm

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

    Example:
        >>> t = ACCScore(executed=8)
        >>> t.score_key, t.raw_key
        ('acc_score', 'acc_raw')
    """

    def __init__(
        self,
        executed: int,
        overlap: int | None = None,
        v_min: float = 1e-3,
        ema: float = 0.9,
        velocity_norm: bool = True,
        positions_key: str = "chunk_ee_pos",
        raw_key: str = "acc_raw",
        score_key: str = "acc_score",
        start: str = "zero",
        *,
        alpha: float | None = None,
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
        self._state: ACCState | None = None
        self.chunk_length: int | None = None
        """H, once the first chunk was seen."""

    def settings(self) -> dict[str, Any]:
        """The settings scores depend on, named as a thresholds file's ``bound_to.acc``."""
        c = self.config
        out: dict[str, Any] = {"executed": c.executed, "v_min": c.v_min, "ema": c.ema}
        out["start"] = c.start
        if self.chunk_length is not None:
            out["chunk_length"] = self.chunk_length
        return out

    def _ensure_state(self, positions: torch.Tensor) -> ACCState:
        flat = positions.reshape(-1, *positions.shape[-2:])
        if self._state is None or self._state.prev_chunk.shape != flat.shape:
            self._state = ACCState.zeros(
                flat.shape[0], flat.shape[1], flat.shape[2], flat.dtype, flat.device
            )
            self.config.resolve_overlap(flat.shape[1])  # fail early on a bad overlap
            self.chunk_length = int(flat.shape[1])
        return self._state

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        positions = next_tensordict.get(self.positions_key, None)
        if positions is None:
            raise ValueError(
                f"no {self.positions_key!r} in the env's output: ACCScore needs an env with "
                "chunk execution (ManiSkillEnv(chunk=ChunkConfig(H, R)))"
            )
        state = self._ensure_state(positions)
        raw, smoothed = acc_step(state, positions.reshape(state.prev_chunk.shape), self.config)
        batch = next_tensordict.batch_size
        next_tensordict.set(self.raw_key, raw.reshape(*batch, 1).float())
        next_tensordict.set(self.score_key, smoothed.reshape(*batch, 1).float())
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        if self._state is not None:
            self._state.reset_(_reset_mask(tensordict, tensordict_reset.batch_size))
        zeros = torch.zeros(*tensordict_reset.batch_size, 1, device=tensordict_reset.device)
        tensordict_reset.set(self.raw_key, zeros)
        tensordict_reset.set(self.score_key, zeros.clone())
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in (self.raw_key, self.score_key):
            observation_spec[key] = Unbounded(
                (*observation_spec.shape, 1), device=observation_spec.device
            )
        return observation_spec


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
        self._latched: torch.Tensor | None = None
        self._first: torch.Tensor | None = None
        self._steps: torch.Tensor | None = None

    def _init_state(self, n: int, device: torch.device) -> None:
        self._latched = torch.zeros(n, dtype=torch.bool, device=device)
        self._first = torch.full((n,), -1, dtype=torch.int64, device=device)
        self._steps = torch.zeros(n, dtype=torch.int64, device=device)

    def _write(self, td: TensorDictBase, alarm: torch.Tensor) -> None:
        batch = td.batch_size
        td.set(self.alarm_key, alarm.reshape(*batch, 1))
        td.set(self.latched_key, self._latched.reshape(*batch, 1).clone())
        td.set(self.first_alarm_key, self._first.reshape(*batch, 1).clone())
        td.set(self.step_key, self._steps.reshape(*batch, 1).clone())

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
        n = max(1, next_tensordict.batch_size.numel())
        scores = []
        for key in self.score_keys.values():
            score = next_tensordict.get(key, None)
            if score is None:
                raise ValueError(
                    f"FailureMonitor needs {key!r}; place its score transform before it"
                )
            scores.append(score.reshape(n))
        alarm = or_alarm(scores, [self.taus[name] for name in self.score_keys])
        if self._latched is None or self._latched.numel() != n:
            self._init_state(n, next_tensordict.device)
        new = alarm & ~self._latched
        self._first = torch.where(new, self._steps, self._first)
        self._latched |= alarm
        self._write(next_tensordict, alarm)
        self._steps += 1
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        self._check_stack()
        n = max(1, tensordict_reset.batch_size.numel())
        if self._latched is None or self._latched.numel() != n:
            self._init_state(n, tensordict_reset.device)
        else:
            mask = _reset_mask(tensordict, tensordict_reset.batch_size).to(self._latched.device)
            self._latched.masked_fill_(mask, False)
            self._first.masked_fill_(mask, -1)
            self._steps.masked_fill_(mask, 0)
        self._write(
            tensordict_reset, torch.zeros(n, dtype=torch.bool, device=tensordict_reset.device)
        )
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._check_stack()
        shape, dev = (*observation_spec.shape, 1), observation_spec.device
        observation_spec[self.alarm_key] = Categorical(2, shape=shape, dtype=torch.bool, device=dev)
        observation_spec[self.latched_key] = Categorical(
            2, shape=shape, dtype=torch.bool, device=dev
        )
        observation_spec[self.first_alarm_key] = Unbounded(shape, dtype=torch.int64, device=dev)
        observation_spec[self.step_key] = Unbounded(shape, dtype=torch.int64, device=dev)
        return observation_spec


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
        ACCScore(
            executed=int(acc["executed"]),
            overlap=overlap,
            v_min=float(acc["v_min"]),
            ema=float(acc["ema"]),
            start=str(acc.get("start", "zero")),
        ),
        FailureMonitor(thresholds, **monitor_kwargs),
    )
