"""ManiSkill3 as a torch-native TorchRL environment, with receding-horizon chunk execution.

:class:`ManiSkillEnv` wraps one vlafail task and suite. On the CPU simulator
(``physx_cpu``) it is a single environment (``batch_size=[]``) to be batched with TorchRL's
``ParallelEnv`` or collector workers; on the GPU simulator (``physx_cuda``) one instance holds
``num_envs`` environments (``batch_size=[num_envs]``) with partial resets by env index.

Two episode protocols (``end_on_success``):

- **fixed horizon** (the default): an episode ends only at its horizon (``truncated``), never
  at success, so its length leaks nothing about the outcome; ``success`` at the final step is
  the label;
- **end on success** (how LIBERO and ManiSkill's own evaluation run): an episode ends at the
  first step whose ``success`` is true (``terminated``; with chunks, success is read after
  each policy query's R actions), and a failure runs to the horizon (``truncated``).

With a :class:`~vlafail_rl.envs.chunking.ChunkConfig` the action is a whole chunk
``[*, H, D]``: one TorchRL step is one policy query, executing the chunk's first R actions.
Each step then also writes, for transforms further down (inside worker processes too, since
they depend only on the env's own input and output):

- ``query_ee_pos``: the end-effector position at query time (before the R actions);
- ``chunk_ee_pos``: ``[*, H, 3]`` the chunk's predicted absolute end-effector positions.

The env is the simulator only: the sensing and actuation perturbations of a suite
(observation noise, action noise, latency) are TorchRL transforms
(:mod:`vlafail_rl.envs.perturbations`) that :func:`~vlafail_rl.envs.make_env` appends. They
hand the env the actions to run as ``actuated_action`` (``[*, R, D]``, or ``[*, D]``), which
it executes in place of the chunk's first R actions; ``chunk_ee_pos`` is always computed from
``action``, the policy's own chunk.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from vlafail_rl._seeds import env_episode_seed
from vlafail_rl.envs.chunking import ChunkConfig, chunk_to_ee_positions
from vlafail_rl.envs.layout import ActionLayout
from vlafail_rl.envs.obs_modes import has_images, maniskill_obs_mode, validate_obs_mode
from vlafail_rl.envs.registry import SuiteSpec, TaskSpec, get_suite, get_task, register_tasks

__all__ = ["ManiSkillEnv", "reset_with_fresh_contacts"]

logger = logging.getLogger(__name__)

_SIM_BACKENDS = ("physx_cpu", "physx_cuda")


class _NoFullCollection:
    """Stands in for the ``gc`` module in ManiSkill's scene teardown (see below)."""

    @staticmethod
    def collect(*args: Any, **kwargs: Any) -> int:
        return 0


@contextlib.contextmanager
def _without_forced_gc() -> Iterator[None]:
    """ManiSkill's scene teardown calls ``gc.collect()`` to release GPU memory: a full
    collection, about 200 ms in a process that holds torch (``benchmarks/bench_env.py``). On
    the CPU backend the old scene goes by reference counting and Python's own collector, so
    within this block ManiSkill's module sees a ``gc`` whose ``collect`` does nothing."""
    from mani_skill.envs import sapien_env

    original = sapien_env.gc
    sapien_env.gc = _NoFullCollection
    try:
        yield
    finally:
        sapien_env.gc = original


def reset_with_fresh_contacts(
    env: Any,
    seed: int | list[int] | None = None,
    options: dict[str, Any] | None = None,
    fresh_scene: bool = True,
) -> tuple[Any, dict[str, Any]]:
    """``env.reset(seed, options)`` whose episode does not depend on the episodes before.

    Two things of an episode outlive a plain reset on SAPIEN's CPU PhysX, which only sets
    poses and velocities:

    - the solver's internal state (contact pairs, their order and caches, built up by the
      episodes before): an episode that grasps an object then differs, from the first
      contact on, by millimetres depending on which episodes the same process ran before
      (so a resumed collection would not equal an uninterrupted one). With ``fresh_scene``
      (the default) the reset rebuilds the scene (ManiSkill's reconfiguration), so every
      episode starts from a new PhysX scene, as the first episode of a new env does;
    - the contacts of the last ``step()``, which ManiSkill's contact-based quantities
      (``is_grasped`` in PickCube's observation, StackCube's success) report at reset. So
      one physics step from the new configuration recomputes them, and the seeded reset is
      repeated, which puts every pose, velocity and controller target back exactly; later
      steps are bit for bit what they are without it (a state restore through
      ``set_state_dict`` is not: it perturbs the next steps by ~1e-6).

    On the GPU backend both are left as they are (a reconfiguration, and one physics step,
    would reset or advance every batched env). ``env`` is a ManiSkill env or a wrapper of one.

    Returns:
        ``(observation, info)`` of the reset.
    """
    base = env.unwrapped
    if getattr(base, "backend", None) is not None and base.backend.sim_backend != "physx_cpu":
        return env.reset(seed=seed, options=options or {})
    if fresh_scene:
        with _without_forced_gc():
            env.reset(seed=seed, options={**(options or {}), "reconfigure": True})
    else:
        env.reset(seed=seed, options=options or {})
    base.scene.px.step()
    if base.reconfiguration_freq != 0:  # the repeat must not count towards reconfiguration
        base._reconfig_counter += 1
    return env.reset(
        seed=seed, options={k: v for k, v in (options or {}).items() if k != "reconfigure"}
    )


class ManiSkillEnv(EnvBase):
    """A vlafail task as a TorchRL environment.

    Args:
        task: task name (``"PickCube"``, ``"StackCube"``, ``"PushCube"``, ``"PullCube"``,
            ``"LiftPegUpright"``, ``"PegInsertionSide"``, ``"PlaceSphere"``).
        suite: ``"id"`` or an OOD suite (see :func:`vlafail_rl.envs.list_suites`).
        chunk: receding-horizon execution; None means one action per step.
        num_envs: environments in this instance (1 on ``physx_cpu``).
        sim_backend: ``"physx_cpu"`` or ``"physx_cuda"``.
        obs_mode: ``"state"`` (flat vector), ``"rgb"`` (camera images plus the robot's state)
            or ``"rgb+state"`` (camera images plus the full state vector of ``"state"``); see
            :mod:`vlafail_rl.envs.obs_modes`.
        control_mode: a ManiSkill control mode; defaults to the task's.
        action_layout: the policy acts in a wider action space shared by tasks of several
            control modes (:class:`~vlafail_rl.envs.layout.ActionLayout`): the env's actions
            are the layout's ``width`` wide and its controller takes their ``index`` entries;
            the others are ignored. None (the default): the control mode's own actions.
        episode_length: episode length T in control steps; defaults to the task's; must be a
            multiple of R with chunks (``horizon`` is its deprecated name).
        seed: base seed; episode ``k`` of env ``i`` is reset with a seed derived from
            ``(seed, i, k)``, so identical seeds give identical rollouts. None (the default)
            draws a fresh base seed from OS entropy (logged at DEBUG, and in
            :attr:`base_seed`), so that the envs of a ``ParallelEnv`` or of collector workers
            run different episodes; reproducible runs pass a seed or call ``set_seed``.
        device: output device; defaults to the simulator's.
        render_backend: SAPIEN render backend (``"none"`` suffices for state observations).
        observation_key, pixels_key, ee_pos_key, ee_quat_key, success_key, seed_key,
        query_ee_pos_key, chunk_ee_pos_key: output key names.
        actuated_action_key: the optional input entry of the actions to execute (written by
            the actuation perturbations), in place of the chunk's first R actions.
        task_kwargs: extra keyword arguments of the task class.
        seed_schedule: explicit ManiSkill seeds for the successive episodes of a single env
            (e.g. a collection's assignment of episodes to workers); once used up, resets
            continue with the derived seeds.
        end_on_success: end an episode at its first success (``terminated=True``) instead of
            running every episode to the horizon (see the module docstring).
        observe_every_step: with chunks and ``obs_mode="rgb"``, render the cameras after every
            control step, as ``env.step`` does. By default only the last of a query's R steps
            is observed (the others' images are never read): the same trajectory, images
            and rewards, about 4.7x faster per query on the CPU renderer
            (``benchmarks/bench_rgb.py``). A task whose dense reward reads the observation
            needs True.
        external_perturbations: this env leaves a perturbing suite's observation noise,
            action noise and latency to the transforms appended to it (as
            :func:`~vlafail_rl.envs.make_env` does). False (the default) refuses such a suite,
            so that nobody gets an unperturbed env by mistake.

    Raises:
        ValueError: for a suite that perturbs observations or actions, unless
            ``external_perturbations``: build those with :func:`~vlafail_rl.envs.make_env`.

    Example:
        >>> env = ManiSkillEnv("PickCube", chunk=ChunkConfig(16, 8), seed=0)
        >>> td = env.rollout(3)  # random chunks
        >>> td["action"].shape, td["next", "chunk_ee_pos"].shape
        (torch.Size([3, 16, 4]), torch.Size([3, 16, 3]))
    """

    batch_locked = True

    def __init__(
        self,
        task: str | TaskSpec = "PickCube",
        suite: str | SuiteSpec = "id",
        *,
        chunk: ChunkConfig | None = None,
        num_envs: int = 1,
        sim_backend: str = "physx_cpu",
        obs_mode: str = "state",
        control_mode: str | None = None,
        action_layout: ActionLayout | None = None,
        episode_length: int | None = None,
        seed: int | None = None,
        device: str | torch.device | None = None,
        render_backend: str = "none",
        observation_key: str = "observation",
        pixels_key: str = "pixels",
        ee_pos_key: str = "ee_pos",
        ee_quat_key: str = "ee_quat",
        success_key: str = "success",
        seed_key: str = "episode_seed",
        query_ee_pos_key: str = "query_ee_pos",
        chunk_ee_pos_key: str = "chunk_ee_pos",
        actuated_action_key: str = "actuated_action",
        task_kwargs: dict[str, Any] | None = None,
        seed_schedule: list[int] | None = None,
        end_on_success: bool = False,
        observe_every_step: bool = False,
        external_perturbations: bool = False,
        horizon: int | None = None,
    ) -> None:
        if horizon is not None:
            import warnings

            warnings.warn(
                "ManiSkillEnv(horizon=...) is deprecated; use episode_length=",
                DeprecationWarning,
                stacklevel=2,
            )
            episode_length = episode_length or horizon
        self.task_spec = get_task(task)
        self.suite_spec = get_suite(self.task_spec.name, suite, obs_mode)
        if self.suite_spec.perturbs and not external_perturbations:
            s = self.suite_spec
            raise ValueError(
                f"suite {s.name!r} perturbs observations, actions or the instruction "
                f"({s.perturbation_summary()}), which ManiSkillEnv, the simulator only, does "
                "not apply: "
                f"build the env with vlafail_rl.envs.make_env(task, {s.name!r}, ...), which "
                "appends the suite's perturbation transforms"
            )
        self.external_perturbations = bool(external_perturbations)
        if sim_backend not in _SIM_BACKENDS:
            raise ValueError(f"sim_backend must be one of {_SIM_BACKENDS}, got {sim_backend!r}")
        validate_obs_mode(obs_mode)
        if num_envs < 1 or (sim_backend == "physx_cpu" and num_envs != 1):
            raise ValueError(
                f"num_envs={num_envs}: physx_cpu simulates one env per process (batch CPU envs "
                "with ParallelEnv or collector workers); use physx_cuda for num_envs > 1"
            )
        self.chunk = chunk
        self.control_mode = control_mode or self.task_spec.control_mode
        if action_layout is not None and not isinstance(action_layout, ActionLayout):
            raise ValueError(
                f"action_layout must be an ActionLayout or None, got {action_layout!r}"
            )
        self.action_layout = action_layout
        self.episode_length = int(episode_length or self.task_spec.episode_length)
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        if chunk is not None and self.episode_length % chunk.executed:
            raise ValueError(
                f"episode_length ({self.episode_length}) must be a multiple of executed "
                f"(R={chunk.executed}) "
                "so that every env reaches its horizon at a policy query"
            )
        if not isinstance(end_on_success, bool):
            raise ValueError(f"end_on_success must be True or False, got {end_on_success!r}")
        self.end_on_success = end_on_success
        self.observe_every_step = bool(observe_every_step)
        self.obs_mode = obs_mode
        self.sim_backend = sim_backend
        self.num_envs = num_envs
        self.keys = {
            "observation": observation_key,
            "pixels": pixels_key,
            "ee_pos": ee_pos_key,
            "ee_quat": ee_quat_key,
            "success": success_key,
            "seed": seed_key,
            "query_ee_pos": query_ee_pos_key,
            "chunk_ee_pos": chunk_ee_pos_key,
            "actuated_action": actuated_action_key,
        }
        batch = (
            torch.Size([])
            if num_envs == 1 and sim_backend == "physx_cpu"
            else torch.Size([num_envs])
        )
        sim_device = torch.device("cuda" if sim_backend == "physx_cuda" else "cpu")
        super().__init__(device=device or sim_device, batch_size=batch)
        register_tasks()
        kwargs = dict(self.suite_spec.task_kwargs)
        kwargs.update(task_kwargs or {})
        if self.suite_spec.sim_config:
            kwargs["sim_config"] = {
                **dict(self.suite_spec.sim_config),
                **kwargs.get("sim_config", {}),
            }
        self._env = gym.make(
            self.task_spec.env_id,
            num_envs=num_envs,
            obs_mode=maniskill_obs_mode(obs_mode),
            control_mode=self.control_mode,
            sim_backend=sim_backend,
            render_backend=render_backend,
            max_episode_steps=10**9,  # vlafail handles the horizon itself
            **kwargs,
        ).unwrapped
        self._delta_scale = self._read_delta_scale()
        self._seed_base = self._resolve_seed(seed)
        self._episode_count = torch.zeros(num_envs, dtype=torch.int64)
        self._elapsed = torch.zeros(num_envs, dtype=torch.int64)
        self._last_seed = torch.zeros(num_envs, dtype=torch.int64)
        self._seed_override: int | None = None
        self._seed_schedule = list(seed_schedule or [])
        self._scheduled_unused: int | None = None  # a scheduled seed reset to but not stepped
        if self._seed_schedule and num_envs != 1:
            raise ValueError("seed_schedule is for single envs (num_envs=1)")
        self._make_specs()

    # ------------------------------------------------------------------------------ specs
    def _read_delta_scale(self) -> torch.Tensor:
        arm = getattr(self._env.agent.controller, "controllers", {}).get("arm")
        cfg = getattr(arm, "config", None)
        lower, upper = getattr(cfg, "pos_lower", None), getattr(cfg, "pos_upper", None)
        if lower is None or upper is None:
            return torch.tensor(0.1)
        return torch.as_tensor((np.asarray(upper) - np.asarray(lower)) / 2.0, dtype=torch.float32)

    def _make_specs(self) -> None:
        bs = self.batch_size
        space = self._env.single_action_space
        low = torch.as_tensor(space.low, dtype=torch.float32)
        high = torch.as_tensor(space.high, dtype=torch.float32)
        layout = self.action_layout
        if layout is not None:
            if layout.dim != low.numel():
                raise ValueError(
                    f"{self.task_spec.name} in {self.control_mode} takes {low.numel()} action "
                    f"entries; action_layout {layout} selects {layout.dim}"
                )
            # the entries the controller ignores are bounded like normalised actions
            wide_low, wide_high = -torch.ones(layout.width), torch.ones(layout.width)
            wide_low[list(layout.index)], wide_high[list(layout.index)] = low, high
            low, high = wide_low, wide_high
        self.action_dim = int(low.numel())
        if self.chunk is not None:
            shape = (*bs, self.chunk.chunk_length, self.action_dim)
            low = low.expand(self.chunk.chunk_length, -1)
            high = high.expand(self.chunk.chunk_length, -1)
        else:
            shape = (*bs, self.action_dim)
        self.action_spec = Bounded(
            low=low.expand(shape).clone(), high=high.expand(shape).clone(), shape=shape
        )
        raw_obs, _ = self._env.reset(seed=env_episode_seed(abs(self._seed_base), 0, 2**31))
        obs = self._convert_obs(raw_obs)
        k = self.keys
        specs: dict[str, Any] = {
            k["observation"]: Unbounded((*bs, obs["observation"].shape[-1])),
            k["ee_pos"]: Unbounded((*bs, 3)),
            k["ee_quat"]: Unbounded((*bs, 4)),
            k["success"]: Categorical(2, shape=(*bs, 1), dtype=torch.bool),
            k["seed"]: Unbounded((*bs, 1), dtype=torch.int64),
            k["query_ee_pos"]: Unbounded((*bs, 3)),
        }
        if "pixels" in obs:
            specs[k["pixels"]] = Bounded(
                0, 255, shape=(*bs, *obs["pixels"].shape[-3:]), dtype=torch.uint8
            )
        if self.chunk is not None:
            specs[k["chunk_ee_pos"]] = Unbounded((*bs, self.chunk.chunk_length, 3))
        self.observation_spec = Composite(specs, shape=bs)
        self.reward_spec = Unbounded((*bs, 1))
        done = Categorical(2, shape=(*bs, 1), dtype=torch.bool)
        self.full_done_spec = Composite(
            done=done.clone(), terminated=done.clone(), truncated=done.clone(), shape=bs
        )

    # ---------------------------------------------------------------------- conversions
    def _convert_obs(self, raw: Any) -> dict[str, torch.Tensor]:
        if isinstance(raw, dict):
            from mani_skill.utils.common import flatten_state_dict

            state = flatten_state_dict(
                {k: v for k, v in raw.items() if k in ("agent", "extra")}, use_torch=True
            )
            cams = raw["sensor_data"]
            pixels = cams[next(iter(cams))]["rgb"]
            out = {"observation": state.float(), "pixels": pixels}
        else:
            out = {"observation": raw.float()}
        tcp = self._env.agent.tcp.pose
        out["ee_pos"] = tcp.p.float()
        out["ee_quat"] = tcp.q.float()
        return out

    def _shape(self, x: torch.Tensor) -> torch.Tensor:
        """[num_envs, ...] simulator tensors -> this env's batch shape, on its device."""
        x = x.to(self.device)
        return x[0] if not self.batch_size else x

    def _env_index(self, mask: torch.Tensor | None) -> torch.Tensor:
        if mask is None or not self.batch_size:
            return torch.arange(self.num_envs)
        return mask.reshape(self.num_envs).nonzero().flatten().cpu()

    # ------------------------------------------------------------------------ seeding
    @staticmethod
    def _resolve_seed(seed: int | None) -> int:
        """``seed``, or a fresh 32-bit base seed from OS entropy for None."""
        if seed is not None:
            return int(seed)
        fresh = int(np.random.SeedSequence().generate_state(1)[0])
        logger.debug("ManiSkillEnv: seed=None, base seed %d from OS entropy", fresh)
        return fresh

    @property
    def base_seed(self) -> int:
        """The base seed of the episode seeds (pass it as ``seed`` to rerun the episodes)."""
        return self._seed_base

    def _set_seed(self, seed: int | None) -> None:
        self._seed_base = self._resolve_seed(seed)
        self._episode_count.zero_()

    # ----------------------------------------------------------------------- reset/step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        idx = self._env_index(mask)
        seeds = torch.tensor(
            [env_episode_seed(self._seed_base, int(i), int(self._episode_count[i])) for i in idx]
        )
        if self._seed_override is not None:
            seeds[:] = self._seed_override
            self._seed_override = None
        elif self._scheduled_unused is not None:
            seeds[:] = self._scheduled_unused  # reset twice without a step: same episode
        elif self._seed_schedule:
            seeds[:] = self._seed_schedule.pop(0)
            self._scheduled_unused = int(seeds[0])
        self._episode_count[idx] += 1
        self._elapsed[idx] = 0
        partial = len(idx) != self.num_envs
        options = {"env_idx": idx.to(self._env.device)} if partial else {}
        # A full reset seeds every env; ManiSkill takes one int for a partial (GPU) reset,
        # which is then the recorded seed of every env it resets.
        seed_arg: int | list[int] = (
            seeds.tolist() if len(idx) > 1 and not partial else int(seeds[0])
        )
        if isinstance(seed_arg, int):
            seeds[:] = seed_arg
        raw, _ = reset_with_fresh_contacts(self._env, seed=seed_arg, options=options)
        self._last_seed[idx] = seeds
        obs = self._convert_obs(raw)
        info = self._env.get_info()
        return self._pack(obs, info["success"], reward=None, reset=True)

    def _pack(
        self,
        obs: dict[str, torch.Tensor],
        success: torch.Tensor,
        reward: torch.Tensor | None,
        reset: bool,
        query_ee_pos: torch.Tensor | None = None,
        chunk_pos: torch.Tensor | None = None,
    ) -> TensorDictBase:
        k = self.keys
        out = {
            k["observation"]: self._shape(obs["observation"]),
            k["ee_pos"]: self._shape(obs["ee_pos"]),
            k["ee_quat"]: self._shape(obs["ee_quat"]),
            k["success"]: self._shape(success.bool().reshape(self.num_envs, 1)),
            k["seed"]: self._shape(self._last_seed.reshape(self.num_envs, 1).clone()),
            k["query_ee_pos"]: self._shape(obs["ee_pos"] if query_ee_pos is None else query_ee_pos),
        }
        if "pixels" in obs:
            out[k["pixels"]] = self._shape(obs["pixels"])
        if self.chunk is not None:
            if chunk_pos is None:  # after a reset: the "stationary" chunk at the current pose
                chunk_pos = obs["ee_pos"].unsqueeze(-2).expand(-1, self.chunk.chunk_length, 3)
            out[k["chunk_ee_pos"]] = self._shape(chunk_pos.contiguous())
        truncated = (self._elapsed >= self.episode_length).reshape(self.num_envs, 1)
        terminated = torch.zeros_like(truncated)
        if reset:
            truncated = torch.zeros_like(truncated)
        elif self.end_on_success:
            terminated = success.bool().reshape(self.num_envs, 1).to(truncated.device)
            truncated = truncated & ~terminated
        out["truncated"] = self._shape(truncated)
        out["terminated"] = self._shape(terminated)
        out["done"] = self._shape(truncated | terminated)
        if reward is not None:
            out["reward"] = self._shape(reward.float().reshape(self.num_envs, 1))
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _sim_step(
        self, action: torch.Tensor, observe: bool = True
    ) -> tuple[Any, torch.Tensor, torch.Tensor]:
        """One control step. ``observe=False`` (a chunk's inner steps, whose observation is
        never read) skips ManiSkill's observation, i.e. the camera render with rgb: the same
        physics, info and reward calls as ``env.step``, in its order; returns ``raw=None``."""
        self._scheduled_unused = None
        action = action.to(self._env.device).reshape(self.num_envs, -1)
        if self.action_layout is not None:
            action = self.action_layout.select(action)
        self._elapsed += 1
        if observe:
            raw, reward, _terminated, _truncated, info = self._env.step(action)
        else:
            base = self._env
            action = base._step_action(action)
            base._elapsed_steps += 1
            info = base.get_info()
            reward = base.get_reward(obs=None, action=action, info=info)
            raw = None
        return raw, torch.as_tensor(reward).reshape(self.num_envs), info["success"]

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        # the actions to run, where a perturbation transform has changed them
        actuated = tensordict.get(self.keys["actuated_action"], None)
        if self.chunk is None:
            raw, reward, success = self._sim_step(action if actuated is None else actuated)
            return self._pack(self._convert_obs(raw), success, reward, reset=False)
        if action.shape[-2:] != (self.chunk.chunk_length, self.action_dim):
            raise ValueError(
                f"action chunk has shape {tuple(action.shape)}; expected "
                f"{(*self.batch_size, self.chunk.chunk_length, self.action_dim)} (H, D)"
            )
        chunk = action.reshape(self.num_envs, self.chunk.chunk_length, self.action_dim)
        if actuated is None:
            executed = chunk
        elif actuated.shape[-2:] != (self.chunk.executed, self.action_dim):
            raise ValueError(
                f"{self.keys['actuated_action']} has shape {tuple(actuated.shape)}; expected "
                f"{(*self.batch_size, self.chunk.executed, self.action_dim)} (R, D)"
            )
        else:
            executed = actuated.reshape(self.num_envs, self.chunk.executed, self.action_dim)
        query_pos = self._env.agent.tcp.pose.p.float().to(chunk.device)
        chunk_pos = self.chunk_positions(chunk, query_pos)
        total = torch.zeros(self.num_envs)
        last = self.chunk.executed - 1
        for i in range(self.chunk.executed):
            # only the query's last observation is read: with rgb, render only that one
            observe = i == last or not has_images(self.obs_mode) or self.observe_every_step
            raw, reward, success = self._sim_step(executed[:, i], observe=observe)
            total += reward.cpu().float()
        return self._pack(
            self._convert_obs(raw),
            success,
            total,
            reset=False,
            query_ee_pos=query_pos,
            chunk_pos=chunk_pos,
        )

    @property
    def horizon(self) -> int:
        """The episode length (:attr:`episode_length`); kept for code written before the
        rename, which gave ``horizon`` to the chunk length too."""
        return self.episode_length

    # ------------------------------------------------------------------------- helpers
    def seed_next_reset(self, episode_seed: int) -> None:
        """Makes the next reset (of every env) the episode of ManiSkill seed ``episode_seed``,
        also when it comes through the transforms around this env: ``env.seed_next_reset(s);
        env.reset()`` on a :func:`~vlafail_rl.envs.make_env` env; later resets continue the
        usual seed sequence."""
        self._seed_override = int(episode_seed)

    def reset_with_seed(self, episode_seed: int) -> TensorDictBase:
        """Resets (every env) to the episode of ManiSkill seed ``episode_seed``, e.g. to replay
        a stored demonstration or rollout; later resets continue the usual seed sequence.

        Raises:
            RuntimeError: with ``external_perturbations``: this reset would bypass the
                perturbation transforms (reseeding, observation noise, the latency queue);
                call ``seed_next_reset`` then ``reset()`` on the transformed env.
        """
        if self.external_perturbations and self.suite_spec.perturbs:
            raise RuntimeError(
                f"reset_with_seed on the ManiSkillEnv of suite {self.suite_spec.name!r} would "
                "bypass its perturbation transforms; call env.seed_next_reset(seed) and then "
                "env.reset() on the env make_env returned"
            )
        self.seed_next_reset(episode_seed)
        return self.reset()

    def task_conditions(self) -> dict[str, torch.Tensor]:
        """The task's own success conditions at the current state: ``{name: [num_envs] bool}``.

        ManiSkill's ``evaluate()`` reports them beside ``success`` (PickCube: ``is_obj_placed``,
        ``is_grasped``, ``is_robot_static``); which of them a failed episode met says where it
        failed. Only its boolean entries, ``success`` and ``fail`` left out.
        """
        info = self._env.unwrapped.evaluate()
        out = {}
        for name, value in info.items():
            value = torch.as_tensor(value)
            if name not in ("success", "fail") and value.dtype == torch.bool:
                out[name] = value.reshape(self.num_envs).cpu()
        return out

    def chunk_positions(self, chunk: torch.Tensor, ee_pos: torch.Tensor) -> torch.Tensor:
        """Predicted absolute end-effector positions of ``chunk`` (the policy's actions) in
        this env's control mode."""
        if self.action_layout is not None:
            chunk = self.action_layout.select(chunk)
        return chunk_to_ee_positions(
            chunk, ee_pos, self.control_mode, self._delta_scale.to(chunk.device)
        )

    def env_config(self) -> dict[str, Any]:
        """What identifies this environment's distribution (recorded with datasets)."""
        return {
            "task": self.task_spec.name,
            "env_id": self.task_spec.env_id,
            "suite": self.suite_spec.name,
            "family": self.suite_spec.family,
            "control_mode": self.control_mode,
            **self._layout_record(),
            "obs_mode": self.obs_mode,
            "sim_backend": self.sim_backend,
            "episode_length": self.episode_length,
            "end_on_success": self.end_on_success,
            "chunk": None if self.chunk is None else [self.chunk.chunk_length, self.chunk.executed],
        }

    def _layout_record(self) -> dict[str, Any]:
        """``action_layout`` for :meth:`env_config` where there is one (records of envs
        without a layout are as they were)."""
        if self.action_layout is None:
            return {}
        return {"action_layout": self.action_layout.to_json()}

    def close(self, *, raise_if_closed: bool = True) -> None:
        try:
            self._env.close()
        finally:
            super().close(raise_if_closed=raise_if_closed)
