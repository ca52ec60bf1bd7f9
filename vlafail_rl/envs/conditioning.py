"""The env side of instruction conditioning: the task's instruction in the observation.

:class:`InstructionObservation` pads the state observation to the policy's ``state_dim`` and
appends the instruction's bytes (:class:`~vlafail_rl.policies.text.Conditioning`), at reset
and after every step. :func:`~vlafail_rl.envs.make_env` appends it, after the suite's
perturbations (observation noise perturbs the state, never the instruction), when it is given
a policy's ``conditioning``; a language suite decides the instruction
(:func:`~vlafail_rl.envs.instructions.suite_instruction`) and changes nothing else.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from vlafail_rl.policies.text import Conditioning, encode_bytes

__all__ = ["InstructionObservation"]


class InstructionObservation(Transform):
    """Pads the state observation and appends an instruction's UTF-8 bytes.

    Args:
        instruction: what the policy is told (it may be empty).
        conditioning: the policy's state size and instruction field size.
        in_keys: the observation entry (``["observation"]``).

    Example:
        >>> from vlafail_rl.envs import ManiSkillEnv
        >>> from torchrl.envs import TransformedEnv
        >>> env = TransformedEnv(ManiSkillEnv("PickCube", seed=0),
        ...     InstructionObservation("pick up the cube", Conditioning(64)))
        >>> env.reset()["observation"].shape
        torch.Size([160])
        >>> env.close()
    """

    def __init__(
        self,
        instruction: str,
        conditioning: Conditioning,
        in_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        in_keys = list(in_keys or ["observation"])
        super().__init__(in_keys=in_keys, out_keys=in_keys)
        encode_bytes(instruction, conditioning.instruction_bytes)  # refuses it here, not later
        self.instruction = instruction
        self.conditioning = conditioning

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        return self.conditioning.observation(obs, self.instruction)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            spec = observation_spec[key]
            d = spec.shape[-1]
            if d > self.conditioning.state_dim:
                raise ValueError(
                    f"the env's {key!r} has {d} dimensions, more than the policy's state_dim "
                    f"({self.conditioning.state_dim}): the policy was not trained on this task"
                )
            shape = (*spec.shape[:-1], self.conditioning.obs_dim)
            observation_spec[key] = Unbounded(shape, device=spec.device, dtype=spec.dtype)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(instruction={self.instruction!r})"
