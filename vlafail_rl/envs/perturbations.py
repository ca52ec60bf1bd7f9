"""The sensing and actuation perturbations of the OOD suites, as TorchRL transforms.

A suite's ``obs_noise_std``, ``action_noise_std`` and ``action_latency`` are applied around
the simulator, not in it: :func:`make_env` appends the transforms :func:`suite_transforms`
returns to a :class:`~vlafail_rl.envs.ManiSkillEnv`, which itself only simulates.

- :class:`ObservationNoise`: Gaussian noise on the observation, at reset and every step;
- :class:`ActionNoise`: Gaussian noise on every executed action;
- :class:`ActionLatency`: every executed action applied ``steps`` control steps late;
- the photometric corruptions of the camera images (``pixel_noise_std``, ``blur_sigma``,
  ``jpeg_quality``), in :mod:`vlafail_rl.envs.photometric`.

The two actuation transforms act on the *executed* actions only: with chunk execution, one
TorchRL step runs the chunk's first R actions, one control step each. They read ``action``
(the policy's chunk, ``[*, H, D]``, or one action ``[*, D]``) and write the actions to run to
``actuated_action`` (``[*, R, D]``, or ``[*, D]``), which :class:`ManiSkillEnv` executes when
it is present. ``action`` itself is left as the policy gave it, so everything computed from
the chunk (``chunk_ee_pos``, which ACC compares with the motion) sees the intended actions,
and the stored rollout holds the policy's chunk. A second actuation transform in the chain
reads the first one's ``actuated_action`` (noise is applied before latency, as the suites
always did). Like :class:`ManiSkillEnv`'s own chunk handling they must wrap the
``ManiSkillEnv`` directly (inside each ``ParallelEnv`` worker, as :func:`make_env` does): a
batched env sends its workers only the action and state entries.

Seeding: each noise transform draws from its own ``torch.Generator``, kept on the transform
and reseeded at every reset from the episode's seed (the ``episode_seed`` entry the env writes
at reset) XOR ``0x5EED``, so the same episode sees the same noise wherever it runs. Before
these transforms, one generator served both noises; a suite with observation *and* action
noise (none of the built-in ones) now draws different, still seeded, noise than it did then.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, Transform, TransformedEnv

from vlafail_rl._seeds import PERTURBATION_SALT
from vlafail_rl.envs._noise import _NoiseStream

if TYPE_CHECKING:
    from vlafail_rl.envs.chunking import ChunkConfig
    from vlafail_rl.envs.registry import SuiteSpec, TaskSpec
    from vlafail_rl.policies.text import Conditioning

__all__ = [
    "NOISE_SEED_XOR",
    "ActionLatency",
    "ActionNoise",
    "ObservationNoise",
    "make_env",
    "suite_transforms",
]

NOISE_SEED_XOR = PERTURBATION_SALT
"""An episode's noise generators are seeded with ``episode_seed ^ NOISE_SEED_XOR``."""


class ObservationNoise(_NoiseStream, Transform):
    """Adds Gaussian noise to the observation, at reset and at every step.

    The noise is drawn from a generator that lives on the transform and is reseeded at every
    reset from ``episode_seed ^ seed_xor`` of the first env reset; one draw of the
    observation's shape per entry, at the reset and after each step, in that order.

    Args:
        std: standard deviation of the noise (0 leaves the observation as it is and draws
            nothing).
        in_keys: the observation entries to perturb (defaults to ``["observation"]``).
        out_keys: where the noisy entries go (defaults to ``in_keys``).
        seed_key: the entry holding the episode seed at reset (``"episode_seed"``).
        seed_xor: XOR-ed with the episode seed to seed the generator (``0x5EED``).

    Example:
        >>> from vlafail_rl.envs import ManiSkillEnv
        >>> env = TransformedEnv(ManiSkillEnv("PickCube", seed=0), ObservationNoise(0.01))
        >>> td = env.reset()
        >>> env.base_env.seed_next_reset(int(td["episode_seed"]))  # the same episode, unperturbed
        >>> plain = env.base_env.reset()["observation"]
        >>> 0.002 < float((td["observation"] - plain).std()) < 0.02
        True
        >>> env.close()
    """

    def __init__(
        self,
        std: float,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        seed_key: NestedKey = "episode_seed",
        seed_xor: int = NOISE_SEED_XOR,
    ) -> None:
        in_keys = list(in_keys or ["observation"])
        super().__init__(in_keys=in_keys, out_keys=list(out_keys or in_keys))
        self._init_noise(std, seed_key, seed_xor)

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        if self.std == 0:
            return obs
        noise = self._randn(obs.shape, obs.device)
        return obs + self.std * noise

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        self._reseed(tensordict, tensordict_reset)
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            if out_key != in_key:
                observation_spec[out_key] = observation_spec[in_key].clone()
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(std={self.std}, keys={self.in_keys})"


class _Actuation(Transform):
    """Common part of the transforms that change the executed actions of a step."""

    def __init__(
        self,
        executed: int | None,
        action_key: NestedKey,
        actuated_key: NestedKey,
    ) -> None:
        if executed is not None and executed < 1:
            raise ValueError(f"executed must be None or >= 1, got {executed!r}")
        # in_keys_inv: the parent env's entry (what it executes); out_keys_inv: the outside's
        super().__init__(in_keys=[], in_keys_inv=[actuated_key], out_keys_inv=[action_key])
        self.executed = executed
        self.action_key = action_key
        self.actuated_key = actuated_key

    def _executed_actions(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The actions the step runs so far, ``[*, R, D]``: a previous actuation transform's
        ``actuated_action``, or the executed head of the policy's ``action``."""
        actions = tensordict.get(self.actuated_key, None)
        if actions is None:
            actions = tensordict.get(self.action_key)
            if self.executed is None:
                return actions.unsqueeze(-2)
            return actions[..., : self.executed, :]
        return actions.unsqueeze(-2) if self.executed is None else actions

    def _set_actuated(self, tensordict: TensorDictBase, actions: torch.Tensor) -> None:
        tensordict.set(self.actuated_key, actions.squeeze(-2) if self.executed is None else actions)


class ActionNoise(_NoiseStream, _Actuation):
    """Adds Gaussian noise to every executed action.

    One draw of shape ``[num_envs, D]`` per control step (R per chunk query), from a
    generator that lives on the transform and is reseeded at every reset from
    ``episode_seed ^ seed_xor``. The noisy actions go to ``actuated_key``; ``action`` (and
    so ``chunk_ee_pos``) keeps the policy's chunk.

    Args:
        std: standard deviation, in the action space's normalised units (0 executes the
            actions as they are and draws nothing).
        executed: R, the actions of a chunk ``[*, H, D]`` each step executes; None (the
            default) for one action ``[*, D]`` per step.
        action_key: the policy's action (``"action"``).
        actuated_key: the actions the env executes (``"actuated_action"``).
        seed_key: the entry holding the episode seed at reset (``"episode_seed"``).
        seed_xor: XOR-ed with the episode seed to seed the generator (``0x5EED``).

    Example:
        >>> from vlafail_rl.envs import ChunkConfig, ManiSkillEnv
        >>> env = TransformedEnv(
        ...     ManiSkillEnv("PickCube", chunk=ChunkConfig(16, 8), seed=0),  # suite "id"
        ...     ActionNoise(0.25, executed=8),
        ... )
        >>> td = env.rollout(2)  # each query runs its chunk's first 8 actions plus noise
        >>> td["action"].shape  # the policy's chunks, as they were
        torch.Size([2, 16, 4])
        >>> env.close()
    """

    def __init__(
        self,
        std: float,
        executed: int | None = None,
        action_key: NestedKey = "action",
        actuated_key: NestedKey = "actuated_action",
        seed_key: NestedKey = "episode_seed",
        seed_xor: int = NOISE_SEED_XOR,
    ) -> None:
        super().__init__(executed, action_key, actuated_key)
        self._init_noise(std, seed_key, seed_xor)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        self._reseed(tensordict, tensordict_reset)
        return tensordict_reset

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = self._executed_actions(tensordict)
        if self.std > 0:
            flat = actions.reshape(-1, *actions.shape[-2:])  # [num_envs, R, D]
            # one draw per control step, as the env drew them: a single [R, D] draw would
            # give other values (torch.randn's stream depends on the size of each draw)
            steps = [
                flat[:, i] + self.std * self._randn(flat[:, i].shape, flat.device)
                for i in range(flat.shape[1])
            ]
            actions = torch.stack(steps, dim=1).reshape(actions.shape)
        self._set_actuated(tensordict, actions)
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(std={self.std}, executed={self.executed})"


class ActionLatency(_Actuation):
    """Executes every action ``steps`` control steps late.

    A delay queue of the ``steps`` actions still to run is part of the env's state: it is an
    entry of the tensordict (``queue_key``, ``[*, steps, D]``), declared in the observation
    and state specs as TorchRL's stateful transforms (e.g. ``StepCounter``) do, so that it
    travels with the data through batched envs and partial resets. After a reset it holds
    ``steps`` copies of the episode's first executed action (``fill_key`` marks the envs
    whose queue the next step fills); each control step then executes the action from
    ``steps`` steps earlier, across chunk boundaries: per query
    ``seq = queue ++ executed``, the step runs ``seq[:R]`` and keeps ``seq[R:]`` (any
    ``steps``, also ``steps >= R``).

    Args:
        steps: the delay k in control steps (0 executes the actions as they are).
        executed: R, the actions of a chunk ``[*, H, D]`` each step executes; None (the
            default) for one action ``[*, D]`` per step.
        action_key: the policy's action (``"action"``).
        actuated_key: the actions the env executes (``"actuated_action"``).
        queue_key: the delay queue entry (``"latency_queue"``).
        fill_key: the entry marking a queue to fill with the next action (``"latency_fill"``).

    Example:
        >>> from vlafail_rl.envs import ChunkConfig, ManiSkillEnv
        >>> env = TransformedEnv(
        ...     ManiSkillEnv("PickCube", chunk=ChunkConfig(16, 8), seed=0),  # suite "id"
        ...     ActionLatency(2, executed=8),
        ... )
        >>> td = env.rollout(2)
        >>> td["next", "latency_queue"].shape  # the last 2 actions of each query, still to run
        torch.Size([2, 2, 4])
        >>> torch.equal(td["next", "latency_queue"][0], td["action"][0, 6:8])
        True
        >>> env.close()
    """

    def __init__(
        self,
        steps: int,
        executed: int | None = None,
        action_key: NestedKey = "action",
        actuated_key: NestedKey = "actuated_action",
        queue_key: NestedKey = "latency_queue",
        fill_key: NestedKey = "latency_fill",
    ) -> None:
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"steps must be an int >= 0, got {steps!r}")
        super().__init__(executed, action_key, actuated_key)
        self.steps = steps
        self.queue_key = queue_key
        self.fill_key = fill_key

    # ----------------------------------------------------------------------- specs
    def _state_specs(self, action_spec: Any, batch: torch.Size, device: Any) -> dict:
        dim = action_spec.shape[-1]
        return {
            self.queue_key: Unbounded(
                (*batch, self.steps, dim), dtype=action_spec.dtype, device=device
            ),
            self.fill_key: Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
        }

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        action_spec = self.parent.full_action_spec[self.action_key]
        specs = self._state_specs(action_spec, observation_spec.shape, observation_spec.device)
        for key, spec in specs.items():
            observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        action_spec = input_spec["full_action_spec", self.action_key]
        if input_spec.get("full_state_spec", None) is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        specs = self._state_specs(action_spec, input_spec.shape, input_spec.device)
        for key, spec in specs.items():
            input_spec["full_state_spec"][key] = spec
        return input_spec

    # ------------------------------------------------------------------ reset/step
    def _zero_queue(self, like: TensorDictBase) -> torch.Tensor:
        action_spec = self.parent.full_action_spec[self.action_key]
        return torch.zeros(
            (*like.batch_size, self.steps, action_spec.shape[-1]),
            dtype=action_spec.dtype,
            device=like.device,
        )

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        reset = (
            torch.ones((*batch, 1), dtype=torch.bool, device=tensordict_reset.device)
            if reset is None
            else reset.reshape(*batch, 1).bool()
        )
        queue = tensordict.get(self.queue_key, None) if tensordict is not None else None
        fill = tensordict.get(self.fill_key, None) if tensordict is not None else None
        if queue is None:
            queue = self._zero_queue(tensordict_reset)
        if fill is None:
            fill = torch.ones_like(reset)
        # the envs not being reset keep their queue (and its fill mark)
        tensordict_reset.set(self.queue_key, torch.where(reset.unsqueeze(-1), 0, queue))
        tensordict_reset.set(self.fill_key, fill | reset)
        return tensordict_reset

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.steps == 0:
            self._set_actuated(tensordict, self._executed_actions(tensordict))
            return tensordict
        actions = self._executed_actions(tensordict)  # [*, R, D]
        queue = tensordict.get(self.queue_key, None)
        fill = tensordict.get(self.fill_key, None)
        if queue is None:  # stepped without a reset through this transform
            queue = actions.new_zeros((*actions.shape[:-2], self.steps, actions.shape[-1]))
            fill = torch.ones((*actions.shape[:-2], 1), dtype=torch.bool, device=actions.device)
        queue = queue.to(actions.dtype)
        first = actions[..., :1, :].expand_as(queue)
        queue = torch.where(fill.unsqueeze(-1).to(queue.device), first, queue)
        seq = torch.cat([queue, actions], dim=-2)
        r = actions.shape[-2]
        self._set_actuated(tensordict, seq[..., :r, :])
        # The state after this step: TorchRL merges the "next" entries of the inverted data
        # into the step's output; a shallow copy leaves the caller's own "next" untouched.
        nxt = tensordict.get("next", None)
        nxt = (
            TensorDict(batch_size=tensordict.batch_size, device=tensordict.device)
            if nxt is None
            else nxt.clone(False)
        )
        nxt.set(self.queue_key, seq[..., r:, :].contiguous())
        nxt.set(self.fill_key, torch.zeros_like(fill))
        tensordict.set("next", nxt)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # ``tensordict`` is the inverted input: it holds the queue after this step
        for key in (self.queue_key, self.fill_key):
            value = tensordict.get(("next", key), None)
            if value is not None:
                next_tensordict.set(key, value)
        return next_tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(steps={self.steps}, executed={self.executed})"


def suite_transforms(
    suite: SuiteSpec,
    chunk: ChunkConfig | None = None,
    *,
    observation_key: NestedKey = "observation",
    seed_key: NestedKey = "episode_seed",
    action_key: NestedKey = "action",
    actuated_key: NestedKey = "actuated_action",
    pixels_key: NestedKey = "pixels",
) -> list[Transform]:
    """The perturbation transforms ``suite`` needs, in the order to append them (empty for
    every suite but the sensing, actuation and photometric ones).

    Observation noise comes first (the transforms after it, scores included, see the noisy
    observation), then the photometric corruptions of ``pixels`` in a camera's order (blur,
    pixel noise, JPEG); of the actuation transforms the inverse pass runs the last one
    first, so latency is listed before noise: the noisy actions are delayed, as the suites
    define it.

    Args:
        suite: the suite (its ``obs_noise_std``, ``action_noise_std``, ``action_latency``,
            ``blur_sigma``, ``pixel_noise_std``, ``jpeg_quality``).
        chunk: the env's chunk execution (R executed actions per step); None for one action
            per step.
        observation_key, seed_key, action_key, actuated_key, pixels_key: the env's entry
            names.

    Example:
        >>> from vlafail_rl.envs import ChunkConfig, get_suite
        >>> suite_transforms(get_suite("PickCube", "latency"), ChunkConfig(16, 8))
        [ActionLatency(steps=2, executed=8)]
    """
    executed = None if chunk is None else chunk.executed
    out: list[Transform] = []
    if suite.obs_noise_std > 0:
        out.append(
            ObservationNoise(suite.obs_noise_std, in_keys=[observation_key], seed_key=seed_key)
        )
    out += _photometric_transforms(suite, pixels_key, seed_key)
    if suite.action_latency > 0:
        out.append(
            ActionLatency(
                suite.action_latency, executed, action_key=action_key, actuated_key=actuated_key
            )
        )
    if suite.action_noise_std > 0:
        out.append(
            ActionNoise(
                suite.action_noise_std,
                executed,
                action_key=action_key,
                actuated_key=actuated_key,
                seed_key=seed_key,
            )
        )
    return out


def _photometric_transforms(
    suite: SuiteSpec, pixels_key: NestedKey, seed_key: NestedKey
) -> list[Transform]:
    """Blur, pixel noise and JPEG compression of ``pixels_key``, those ``suite`` sets."""
    from vlafail_rl.envs.photometric import JpegCompression, PixelBlur, PixelNoise

    out: list[Transform] = []
    if suite.blur_sigma > 0:
        out.append(PixelBlur(suite.blur_sigma, in_keys=[pixels_key]))
    if suite.pixel_noise_std > 0:
        out.append(PixelNoise(suite.pixel_noise_std, in_keys=[pixels_key], seed_key=seed_key))
    if suite.jpeg_quality is not None:
        out.append(JpegCompression(suite.jpeg_quality, in_keys=[pixels_key]))
    return out


def make_env(
    task: str | TaskSpec = "PickCube",
    suite: str | SuiteSpec = "id",
    *,
    conditioning: Conditioning | None = None,
    **maniskill_kwargs: Any,
) -> EnvBase:
    """A task and suite as a TorchRL env: the :class:`~vlafail_rl.envs.ManiSkillEnv` wrapped
    with the suite's perturbation transforms (:func:`suite_transforms`), or the bare env where
    the suite perturbs no observation or action.

    With an instruction-conditioned policy's ``conditioning``
    (:class:`~vlafail_rl.policies.text.Conditioning`), the observation also carries the
    task's instruction (:class:`~vlafail_rl.envs.conditioning.InstructionObservation`, after
    the perturbations): the ID instruction, or what a language suite says instead.

    Append further transforms (scores, monitors) after the perturbations, e.g. with
    ``env.append_transform(...)`` (which works on both).

    Args:
        task: the task (name or :class:`TaskSpec`).
        suite: the suite (name or :class:`SuiteSpec`).
        conditioning: an instruction-conditioned policy's observation layout (None: the
            plain state; a language suite then raises ValueError).
        **maniskill_kwargs: the keyword arguments of :class:`ManiSkillEnv` (``chunk``,
            ``seed``, ``obs_mode``, ...).

    Example:
        >>> from vlafail_rl.envs import ChunkConfig
        >>> env = make_env("PickCube", "latency", chunk=ChunkConfig(16, 8), seed=0)
        >>> list(env.transform)
        [ActionLatency(steps=2, executed=8)]
        >>> env.close()
    """
    from vlafail_rl.envs.maniskill import ManiSkillEnv

    env = ManiSkillEnv(task, suite, external_perturbations=True, **maniskill_kwargs)
    transforms = suite_transforms(
        env.suite_spec,
        env.chunk,
        observation_key=env.keys["observation"],
        seed_key=env.keys["seed"],
        actuated_key=env.keys["actuated_action"],
        pixels_key=env.keys["pixels"],
    )
    spec = env.suite_spec
    if conditioning is not None:
        from vlafail_rl.envs.conditioning import InstructionObservation
        from vlafail_rl.envs.instructions import suite_instruction

        instruction = suite_instruction(env.task_spec.name, spec.language)
        d = env.observation_spec[env.keys["observation"]].shape[-1]
        if d > conditioning.state_dim:
            env.close()
            raise ValueError(
                f"{env.task_spec.name}'s state has {d} dimensions, more than the policy's "
                f"state_dim ({conditioning.state_dim}): the policy was not trained on this task"
            )
        transforms.append(
            InstructionObservation(instruction, conditioning, in_keys=[env.keys["observation"]])
        )
    elif spec.language is not None:
        env.close()
        raise ValueError(
            f"suite {spec.name!r} changes the instruction ({spec.language}), which only an "
            "instruction-conditioned policy reads: pass make_env(..., conditioning=...) with "
            "such a policy's conditioning"
        )
    if not transforms:
        return env
    return TransformedEnv(env, Compose(*transforms))
