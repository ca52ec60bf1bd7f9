"""Several collections through one TorchRL env: :class:`EnvSequence`.

A collector worker costs seconds to start (a process, its imports, the simulator), more than
a ten-episode test suite takes to run. :class:`EnvSequence` lets one worker run the episodes
of several envs in turn (a task's test suites, say): it holds one env at a time, built when
its block of episodes starts (the previous one closed), and passes every reset and step to
it. Every block's env must have the same specs (what a collector's buffers are built from);
a block whose env differs is refused, naming the spec.

An episode is counted as finished at the first reset after it took a step, so a reset
without a step in between (as collectors do at start) does not skip a block's episode.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from tensordict import TensorDictBase
from torchrl.envs import EnvBase

__all__ = ["EnvSequence"]

_SPECS = (
    "full_observation_spec",
    "full_action_spec",
    "full_reward_spec",
    "full_done_spec",
    "full_state_spec",
)


class EnvSequence(EnvBase):
    """The episodes of several envs, block after block, as one env.

    Args:
        blocks: ``(make_env, episodes)`` pairs: block ``i`` runs ``episodes`` episodes of
            ``make_env()``, built when the block starts. After the last block's episodes,
            further episodes come from the last env (a collector's padding).

    Raises:
        ValueError: for no blocks, a block of fewer than one episode, or (when its block
            starts) an env whose specs differ from the first one's.

    Example:
        >>> from vlafail_rl.envs import make_env
        >>> env = EnvSequence([
        ...     (lambda: make_env("PickCube", "id", seed_schedule=[1]), 1),
        ...     (lambda: make_env("PickCube", "heavy", seed_schedule=[2]), 1),
        ... ])
        >>> td = env.rand_step(env.reset())  # block 0's episode takes a step
        >>> td = env.reset()  # and ends: block 1's env is built
        >>> env.block, env.env.suite_spec.name, int(td["episode_seed"].reshape(-1)[0])
        (1, 'heavy', 2)
        >>> env.close()
    """

    def __init__(self, blocks: Sequence[tuple[Callable[[], EnvBase], int]]) -> None:
        blocks = list(blocks)
        if not blocks:
            raise ValueError("EnvSequence needs at least one (make_env, episodes) block")
        for _, n in blocks:
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise ValueError(f"every block must run at least one episode, got {n!r}")
        env = blocks[0][0]()
        super().__init__(device=env.device, batch_size=env.batch_size)
        self._blocks = blocks
        self._env = env
        self._block = 0
        self._finished = 0  # episodes of the current block that took a step and ended
        self._stepped = False
        self._seed: int | None = None
        for name in _SPECS:
            setattr(self, name, getattr(env, name).clone())

    @property
    def env(self) -> EnvBase:
        """The env of the current block."""
        return self._env

    @property
    def block(self) -> int:
        """The index of the current block."""
        return self._block

    def _next_block(self) -> None:
        env = self._blocks[self._block + 1][0]()
        for name in _SPECS:
            if getattr(env, name) != getattr(self, name):
                env.close()
                raise ValueError(
                    f"block {self._block + 1}'s env has another {name} than block 0's: "
                    "EnvSequence runs envs of identical specs only"
                )
        if self._seed is not None:
            env.set_seed(self._seed)
        self._env.close()
        self._env = env
        self._block += 1
        self._finished = 0

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        if self._stepped:
            self._finished += 1
            self._stepped = False
        if self._finished >= self._blocks[self._block][1] and self._block + 1 < len(self._blocks):
            self._next_block()
        return self._env._reset(tensordict, **kwargs)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._stepped = True
        return self._env._step(tensordict)

    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed
        self._env.set_seed(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self._env.close()
        super().close(raise_if_closed=raise_if_closed)
