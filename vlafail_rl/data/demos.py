"""Motion-planned demonstrations: generate, convert, pad to the horizon, store, resume.

For each seed, one demonstration is made in three steps, all in-process:

1. ManiSkill's official motion-planning solution solves the task in joint-position control
   (``pd_joint_pos``; mplib needs numpy < 2);
2. ManiSkill's control-mode converter replays it in the policy's control mode (e.g.
   ``pd_ee_delta_pos``), recording the state observation before every action, the action, the
   end-effector pose and success (with ``obs_mode="rgb"`` also the camera image, see below);
3. the episode is padded to the task's fixed horizon with *stationary* actions (zero motion,
   gripper as last commanded): the paper's policies return to rest and stay there. Only demos
   that succeed at the horizon are kept.

Every finished demo is written at once to its own safetensors file (atomic rename), and every
seed that failed is logged, so an interrupted run loses nothing and a rerun continues where it
stopped. :func:`build_dataset` stacks the demos into a TensorDict memory map (``data/``, batch
``[N]``, per-step fields ``[N, T, ...]``) next to ``dataset.json`` (task, suite, control mode,
horizon, obs mode, image size, seeds, versions); :func:`load_dataset` reads it back without
executing code.

RGB demos (``DemoConfig(obs_mode="rgb")``) are replayed in an env with ManiSkill's ``rgb``
observations, the same camera (``base_camera``, 128 x 128) and the same state vector
(``agent`` and ``extra``, which in ``rgb`` mode holds no object poses) as
``ManiSkillEnv(obs_mode="rgb")``. Each step's image is stored as ``pixels`` ``[S, S, 3]`` uint8,
area-downsampled to ``image_size`` (default 64: a quarter of the bytes, about 1.2 MB per
PickCube demo) by :func:`~vlafail_rl.policies.module.resize_pixels`, the helper
:class:`~vlafail_rl.policies.FlowPolicyActor` applies to camera images at run time.
``obs_mode="rgb+state"`` stores the same images with the full state vector of ``"state"``
(object poses included), as ``ManiSkillEnv(obs_mode="rgb+state")`` observes it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDict

from vlafail_rl._progress import progress as progress_bar
from vlafail_rl.envs.registry import TaskSpec, get_suite, get_task, register_tasks
from vlafail_rl.policies.module import resize_pixels

__all__ = [
    "DemoConfig",
    "build_dataset",
    "generate_demos",
    "load_dataset",
    "make_demo",
    "vmin_from_dataset",
]

from vlafail_rl.data.config import (
    DemoConfig,
    _check_image_size,
)
from vlafail_rl.envs.obs_modes import has_images, maniskill_obs_mode, validate_obs_mode

logger = logging.getLogger(__name__)

DATASET_FORMAT = "vlafail-demos"
DATASET_VERSION = 1
_STEP_KEYS = ("obs", "action", "ee_pos", "ee_quat", "success")


class _Recorder:
    """A thin gymnasium-style wrapper recording what a converter does to the env.

    ``image_size`` > 0 records the first camera's RGB image of every step, resized to it, and
    the position of the task's manipulated object (``object_pos``, a training-only target
    that teaches an image policy's encoder where the object is; tasks without an
    ``_ood_primary`` hook record none).
    """

    def __init__(self, env: Any, image_size: int = 0) -> None:
        self.env = env
        self.unwrapped = env.unwrapped
        self.image_size = image_size
        self.clear()

    def clear(self) -> None:
        self.obs: list[torch.Tensor] = []
        self.pixels: list[torch.Tensor] = []
        self.object_pos: list[torch.Tensor] = []
        self.actions: list[torch.Tensor] = []
        self.ee_pos: list[torch.Tensor] = []
        self.ee_quat: list[torch.Tensor] = []
        self.success: list[bool] = []
        self._last_obs: torch.Tensor | None = None
        self._last_pixels: torch.Tensor | None = None
        self._last_object: torch.Tensor | None = None

    def _pose(self) -> None:
        tcp = self.unwrapped.agent.tcp.pose
        self.ee_pos.append(tcp.p[0].float().cpu())
        self.ee_quat.append(tcp.q[0].float().cpu())

    def reset(self, **kwargs: Any):
        self.clear()
        obs, info = self.env.reset(**kwargs)
        self._observe(obs)
        return obs, info

    def _observe(self, obs: Any) -> None:
        """The state vector (and image) of a raw observation, as ``ManiSkillEnv`` reads it."""
        self._last_pixels = self._last_object = None
        if isinstance(obs, torch.Tensor):  # "state" mode
            self._last_obs = obs[0].float().cpu()
        elif isinstance(obs, dict) and "sensor_data" in obs:  # "rgb" or "rgb+state" mode
            from mani_skill.utils.common import flatten_state_dict

            state = flatten_state_dict(
                {k: v for k, v in obs.items() if k in ("agent", "extra")}, use_torch=True
            )
            self._last_obs = state[0].float().cpu()
            cams = obs["sensor_data"]
            rgb = cams[next(iter(cams))]["rgb"][0].cpu()
            self._last_pixels = resize_pixels(rgb, self.image_size) if self.image_size else rgb
            primary = getattr(self.unwrapped, "_ood_primary", None)
            if primary is not None:
                self._last_object = primary().pose.p[0].float().cpu()
        else:  # "none" mode: {}
            self._last_obs = None

    def step(self, action: Any):
        self.obs.append(self._last_obs)
        if self._last_pixels is not None:
            self.pixels.append(self._last_pixels)
        if self._last_object is not None:
            self.object_pos.append(self._last_object)
        self._pose()
        self.actions.append(torch.as_tensor(action).reshape(-1).float().cpu())
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._observe(obs)
        self.success.append(bool(info["success"].reshape(-1)[0]))
        return obs, reward, terminated, truncated, info

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)


@contextlib.contextmanager
def _success_unchecked(env: Any) -> Iterator[None]:
    """Within the block, ``env``'s steps and resets report ``success`` False without
    evaluating the task (its success check, a grasp test from contact forces on most tasks,
    is about a quarter of a demo's time). Evaluating only reads the scene: the simulation
    runs as it would, only the step's ``info`` differs."""
    base = env.unwrapped

    def unchecked() -> dict[str, torch.Tensor]:
        return {"success": torch.zeros(base.num_envs, dtype=torch.bool, device=base.device)}

    base.evaluate = unchecked
    try:
        yield
    finally:
        del base.evaluate


class _DemoMaker:
    """Per-process simulators for one task, reused across seeds."""

    def __init__(
        self,
        task: str | TaskSpec,
        control_mode: str | None,
        horizon: int | None,
        suite: str = "id",
        obs_mode: str = "state",
        image_size: int = 0,
    ) -> None:
        import gymnasium as gym

        register_tasks()
        self.spec: TaskSpec = get_task(task)
        # The suite's scene (sensing/actuation noise lives in ManiSkillEnv, not the task).
        task_kwargs = dict(get_suite(task, suite, obs_mode).task_kwargs)
        self.control_mode = control_mode or self.spec.control_mode
        self.horizon = int(horizon or self.spec.episode_length)
        # no reward: a demo stores none, and the dense reward is 7% of a step's time
        common = dict(
            sim_backend="physx_cpu",
            render_backend="none",
            reward_mode="none",
            max_episode_steps=10**9,
            **task_kwargs,
        )
        self.plan_env = _Recorder(
            gym.make(self.spec.env_id, obs_mode="none", control_mode="pd_joint_pos", **common)
        )
        self.ori_env = gym.make(
            self.spec.env_id, obs_mode="none", control_mode="pd_joint_pos", **common
        )
        if has_images(obs_mode):  # the camera renders on SAPIEN's CPU (or any) Vulkan device
            common["render_backend"] = "cpu"
        mode = maniskill_obs_mode(obs_mode)
        self.env = _Recorder(
            gym.make(self.spec.env_id, obs_mode=mode, control_mode=self.control_mode, **common),
            image_size=image_size if has_images(obs_mode) else 0,
        )

    def solve(self, seed: int) -> list[torch.Tensor] | None:
        from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS

        if self.spec.base_env_id not in MP_SOLUTIONS:
            raise ValueError(
                f"task {self.spec.name!r} ({self.spec.base_env_id}) has no ManiSkill motion "
                f"planner to make demos with; planners exist for {', '.join(sorted(MP_SOLUTIONS))}"
            )
        solve = MP_SOLUTIONS[self.spec.base_env_id]
        from vlafail_rl.envs.maniskill import reset_with_fresh_contacts

        # The planner's own reset is a plain one, and the PhysX solver state it leaves would
        # make the plan depend on the demos this process planned before (so on which worker
        # got which seed): every plan starts from a fresh scene instead.
        reset_with_fresh_contacts(self.plan_env, seed=seed)
        try:
            # the planners read no step's info: success is evaluated once, where the plan ends
            with _success_unchecked(self.plan_env):
                result = solve(self.plan_env, seed=seed, debug=False, vis=False)
        except Exception as err:  # the planners raise on unreachable grasps etc.
            logger.debug("motion planning failed for seed %d: %s", seed, err)
            return None
        if result == -1 or not bool(self.plan_env.unwrapped.evaluate()["success"].reshape(-1)[0]):
            return None
        return list(self.plan_env.actions)

    def make(self, seed: int) -> dict[str, Any]:
        from mani_skill.trajectory.utils.actions.conversion import from_pd_joint_pos

        start = time.perf_counter()
        joint_actions = self.solve(seed)
        if joint_actions is None:
            return {"seed": seed, "ok": False, "reason": "motion planning failed"}
        from vlafail_rl.envs.maniskill import reset_with_fresh_contacts

        # the demo must not depend on the demos before it (contacts, solver state)
        reset_with_fresh_contacts(self.ori_env, seed=seed)
        reset_with_fresh_contacts(self.env, seed=seed)
        with _success_unchecked(self.ori_env):  # the converter reads only self.env's info
            from_pd_joint_pos(
                self.control_mode, [a.numpy() for a in joint_actions], self.ori_env, self.env
            )
        length = len(self.env.actions)
        if length == 0 or not self.env.success[-1]:
            return {"seed": seed, "ok": False, "reason": "conversion did not succeed"}
        if length > self.horizon:
            return {"seed": seed, "ok": False, "reason": f"demo of {length} steps > horizon"}
        hold = torch.zeros_like(self.env.actions[-1])
        hold[-1] = self.env.actions[-1][-1]  # keep the gripper as last commanded
        while len(self.env.actions) < self.horizon:
            self.env.step(hold.unsqueeze(0))
        if not self.env.success[-1]:
            return {"seed": seed, "ok": False, "reason": "not successful at the horizon"}
        tensors = {
            "obs": torch.stack(self.env.obs),
            "action": torch.stack(self.env.actions),
            "ee_pos": torch.stack(self.env.ee_pos),
            "ee_quat": torch.stack(self.env.ee_quat),
            "success": torch.tensor(self.env.success),
        }
        if self.env.pixels:
            tensors["pixels"] = torch.stack(self.env.pixels)
        if self.env.object_pos:
            tensors["object_pos"] = torch.stack(self.env.object_pos)
        return {
            "seed": seed,
            "ok": True,
            "length": length,
            "seconds": time.perf_counter() - start,
            "tensors": tensors,
        }


def make_demo(
    task: str,
    seed: int,
    control_mode: str | None = None,
    horizon: int | None = None,
    suite: str = "id",
    obs_mode: str = "state",
    image_size: int = 64,
) -> dict[str, Any]:
    """One demonstration (a dict with ``ok``, ``tensors``, ``length``), in this process.

    ``suite`` other than ``"id"`` plans in a physically perturbed task: the evidence that an
    OOD setup remains solvable. ``obs_mode`` and ``image_size`` as in :class:`DemoConfig`.
    """
    validate_obs_mode(obs_mode)
    _check_image_size(image_size)
    return _DemoMaker(task, control_mode, horizon, suite, obs_mode, image_size).make(seed)


# ------------------------------------------------------------------------ worker plumbing
_WORKER: _DemoMaker | None = None


def _init_worker(
    task: str | TaskSpec,
    control_mode: str | None,
    horizon: int | None,
    obs_mode: str,
    image_size: int,
    suite: str = "id",
    parent: int | None = None,
) -> None:
    global _WORKER
    torch.set_num_threads(1)
    from vlafail_rl.data.collectors import exit_with_parent

    exit_with_parent(os.getppid() if parent is None else parent)
    _WORKER = _DemoMaker(task, control_mode, horizon, suite, obs_mode, image_size)


def _work(seed: int) -> dict[str, Any]:
    assert _WORKER is not None
    return _WORKER.make(seed)


# ------------------------------------------------------------------------------ storage
def _episode_path(out_dir: Path, seed: int) -> Path:
    return out_dir / "episodes" / f"seed_{seed:07d}.safetensors"


def _write_episode(out_dir: Path, result: dict[str, Any], meta: dict[str, str]) -> None:
    from vlafail_rl._io import atomic_write

    path = _episode_path(out_dir, result["seed"])
    tensors = {k: v.contiguous() for k, v in result["tensors"].items()}
    meta = {**meta, "seed": str(result["seed"]), "length": str(result["length"])}
    atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))


def _log_failure(out_dir: Path, result: dict[str, Any]) -> None:
    with open(out_dir / "failed_seeds.jsonl", "a") as fh:
        fh.write(json.dumps({"seed": result["seed"], "reason": result["reason"]}) + "\n")


def _done_seeds(out_dir: Path) -> tuple[set[int], set[int]]:
    ok = {int(p.stem.split("_")[1]) for p in (out_dir / "episodes").glob("seed_*.safetensors")}
    failed: set[int] = set()
    log = out_dir / "failed_seeds.jsonl"
    if log.exists():
        for line in log.read_text().splitlines():
            try:
                failed.add(int(json.loads(line)["seed"]))
            except (json.JSONDecodeError, KeyError, ValueError):
                continue  # a line cut short by an interruption
    return ok, failed


def generate_demos(cfg: DemoConfig, progress: bool = True) -> Path:
    """Generates (or completes) ``cfg.num`` successful demos and builds the dataset.

    Returns:
        The dataset directory.

    Raises:
        RuntimeError: if ``max_seeds`` seeds were tried without reaching ``num`` demos.
        ValueError: if ``out_dir`` holds demos of another task, control mode, horizon, obs mode
            or image size, or is an existing file.
        OutputBusyError: if another process writes ``out_dir``.
    """
    from vlafail_rl._io import OutputLock, check_output_dir

    check_output_dir(cfg.out_dir, "out_dir")
    with OutputLock(cfg.out_dir, f"vlafail demos {cfg.task}"):
        return _generate_demos(cfg, progress)


def _generate_demos(cfg: DemoConfig, progress: bool) -> Path:
    spec = get_task(cfg.task)
    control_mode = cfg.control_mode or spec.control_mode
    horizon = int(cfg.episode_length or spec.episode_length)
    out = Path(cfg.out_dir)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    image_size = cfg.stored_image_size
    meta = {
        "task": spec.name,
        "control_mode": control_mode,
        "horizon": str(horizon),
        "obs_mode": cfg.obs_mode,
        "image_size": str(image_size),
        "suite": cfg.suite,
    }
    _check_same_config(out, meta)
    ok, failed = _done_seeds(out)
    max_seeds = cfg.max_seeds or 20 * cfg.num
    seeds = (s for s in range(cfg.start_seed, cfg.start_seed + max_seeds) if s not in ok | failed)
    have = len([s for s in ok if s >= cfg.start_seed])
    bar = progress_bar(
        total=cfg.num,
        initial=min(have, cfg.num),
        desc=f"demos {spec.name}",
        unit="demo",
        enabled=progress,
    )

    n_failed = len(failed)

    def record(result: dict[str, Any]) -> None:
        nonlocal have, n_failed
        if result["ok"]:
            _write_episode(out, result, meta)
            have += 1
            if have <= cfg.num:
                bar.update(1)
        else:
            _log_failure(out, result)
            n_failed += 1
        bar.set_postfix(failed_seeds=n_failed)

    if have < cfg.num:
        if cfg.workers == 1:
            maker = _DemoMaker(spec, control_mode, horizon, cfg.suite, cfg.obs_mode, image_size)
            for seed in seeds:
                record(maker.make(seed))
                if have >= cfg.num:
                    break
        else:
            _run_parallel(
                cfg,
                (spec, control_mode, horizon, cfg.obs_mode, image_size, cfg.suite),
                seeds,
                record,
                lambda: have,
            )
    bar.close()
    if have < cfg.num:
        raise RuntimeError(
            f"only {have} of {cfg.num} demos succeeded after trying seeds "
            f"{cfg.start_seed}..{cfg.start_seed + max_seeds - 1}; see {out / 'failed_seeds.jsonl'}"
        )
    return build_dataset(out, cfg.num, cfg.start_seed)


def _run_parallel(
    cfg: DemoConfig,
    worker_args: tuple[Any, str | None, int, str, int, str],
    seeds: Iterable[int],
    record: Callable[[dict[str, Any]], None],
    have: Callable[[], int],
) -> None:
    from vlafail_rl.data.collectors import worker_context, workers_without_sigint

    # forked from a server that has only imported (or fresh, spawned, where there is none):
    # no simulator state crosses a fork
    ctx = worker_context()
    with ProcessPoolExecutor(
        cfg.workers, mp_context=ctx, initializer=_init_worker, initargs=(*worker_args, os.getpid())
    ) as pool:
        pending: set[Future] = set()
        seed_iter = iter(seeds)
        first = True
        while True:
            # the first submissions start the workers: Ctrl-C reaches this process only
            with workers_without_sigint() if first else contextlib.nullcontext():
                while (
                    len(pending) < 2 * cfg.workers and have() + len(pending) < cfg.num + cfg.workers
                ):
                    seed = next(seed_iter, None)
                    if seed is None:
                        break
                    pending.add(pool.submit(_work, seed))
            first = False
            if not pending:
                return
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                record(fut.result())
            if have() >= cfg.num:
                for fut in pending:
                    fut.cancel()
                for fut in pending:  # finished demos are kept, never thrown away
                    if not fut.cancelled():
                        record(fut.result())
                return


# what episodes written before these fields were recorded hold
_META_DEFAULTS = {"obs_mode": "state", "image_size": "0", "suite": "id"}


def _episode_meta(path: Path) -> dict[str, str]:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as fh:
        return {**_META_DEFAULTS, **(fh.metadata() or {})}


def _check_same_config(out: Path, meta: dict[str, str]) -> None:
    for path in sorted((out / "episodes").glob("seed_*.safetensors"))[:1]:
        have = _episode_meta(path)
        for key, value in meta.items():
            if have.get(key) != value:
                raise ValueError(
                    f"{out} already holds demos with {key}={have.get(key)!r}, not {value!r}; "
                    "use another out_dir"
                )


def build_dataset(out_dir: str | Path, num: int | None = None, start_seed: int = 0) -> Path:
    """Stacks the episode files (the ``num`` smallest seeds >= ``start_seed``) into ``data/``."""
    from vlafail_rl import __version__

    out = Path(out_dir)
    paths = sorted(
        p
        for p in (out / "episodes").glob("seed_*.safetensors")
        if int(p.stem.split("_")[1]) >= start_seed
    )
    if num is not None:
        paths = paths[:num]
    if not paths:
        raise ValueError(f"no episode files in {out / 'episodes'}")
    episodes, seeds, lengths = [], [], []
    first: dict[str, str] = {}
    for p in paths:
        episodes.append(load_file(str(p)))
        meta = _episode_meta(p)
        first = first or meta
        for key in ("task", "suite", "control_mode", "horizon", "obs_mode", "image_size"):
            if meta.get(key) != first.get(key):
                raise ValueError(
                    f"{p} has {key}={meta.get(key)!r} but {paths[0]} has {first.get(key)!r}: "
                    "one dataset holds demos of one configuration"
                )
        seeds.append(int(meta["seed"]))
        lengths.append(int(meta["length"]))
    meta = first
    keys = _STEP_KEYS + (("pixels",) if has_images(meta["obs_mode"]) else ())
    if all("object_pos" in e for e in episodes):
        keys += ("object_pos",)
    data = TensorDict(
        {k: torch.stack([e[k] for e in episodes]) for k in keys}, batch_size=[len(paths)]
    )
    data["seed"] = torch.tensor(seeds, dtype=torch.int64)
    data["episode_id"] = torch.arange(len(paths), dtype=torch.int64)
    data["demo_length"] = torch.tensor(lengths, dtype=torch.int64)
    tmp = out / "data.tmp"
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    data.memmap(tmp)
    final = out / "data"
    if final.exists():
        import shutil

        shutil.rmtree(final)
    os.replace(tmp, final)
    import mani_skill

    doc = {
        "format": DATASET_FORMAT,
        "version": DATASET_VERSION,
        "task": meta["task"],
        "suite": meta["suite"],
        "control_mode": meta["control_mode"],
        "obs_mode": meta["obs_mode"],
        "image_size": int(meta["image_size"]),
        "horizon": int(meta["horizon"]),
        "num_episodes": len(paths),
        "seeds": seeds,
        "demo_lengths": lengths,
        "obs_dim": int(data["obs"].shape[-1]),
        "action_dim": int(data["action"].shape[-1]),
        "object_pos": "object_pos" in keys,
        "versions": {
            "vlafail_rl": __version__,
            "mani_skill": mani_skill.__version__,
            "torch": torch.__version__,
        },
    }
    from vlafail_rl._io import atomic_write_text

    atomic_write_text(out / "dataset.json", json.dumps(doc, indent=2) + "\n")
    logger.info("dataset of %d demos written to %s", len(paths), final)
    return out


def load_dataset(path: str | Path) -> tuple[TensorDict, dict[str, Any]]:
    """Loads a demo dataset, as untrusted files: its ``dataset.json`` and its data.

    The data are mapped copy-on-write, never unpickled and never writable (see
    :func:`vlafail_rl.data.memmap.load_memmap_readonly`); every data file's size is checked
    against its recorded shape, and the episode count and dimensions against ``dataset.json``.

    Raises:
        FileNotFoundError: if the directory holds no dataset.
        ValueError: naming the file, if it is not a valid vlafail demo dataset.
    """
    from vlafail_rl._io import read_json
    from vlafail_rl.data.memmap import load_memmap_readonly

    path = Path(path)
    meta_path = path / "dataset.json"
    if not meta_path.is_file() or not (path / "data").is_dir():
        raise FileNotFoundError(f"no demo dataset in {path} (expected dataset.json and data/)")
    doc = read_json(meta_path, "dataset file")
    if doc.get("format") != DATASET_FORMAT:
        raise ValueError(
            f"{meta_path} is not a vlafail demo dataset (format {doc.get('format')!r})"
        )
    fields = {"num_episodes": int, "obs_dim": int, "action_dim": int, "horizon": int}
    for key, kind in fields.items():
        if not isinstance(doc.get(key), kind) or doc[key] < 1:
            raise ValueError(f"{meta_path}: {key} must be a positive integer, got {doc.get(key)!r}")
    obs_mode = doc.get("obs_mode", "state")
    validate_obs_mode(obs_mode, f"{meta_path}: obs_mode")
    keys = {*_STEP_KEYS, "seed", "episode_id", "demo_length"}
    if has_images(obs_mode):
        keys.add("pixels")
    if doc.get("object_pos") is True:
        keys.add("object_pos")
    data = load_memmap_readonly(path / "data", keys=keys)
    expected = {
        "obs": (doc["num_episodes"], doc["horizon"], doc["obs_dim"]),
        "action": (doc["num_episodes"], doc["horizon"], doc["action_dim"]),
    }
    if "object_pos" in keys:
        expected["object_pos"] = (doc["num_episodes"], doc["horizon"], 3)
    for key, shape in expected.items():
        if tuple(data[key].shape) != shape:
            raise ValueError(
                f"{path / 'data'}: {key} has shape {tuple(data[key].shape)}, but {meta_path} "
                f"says (episodes, horizon, dim) = {shape}"
            )
    _check_values(path / "data", data, doc["horizon"])
    return data, doc


def _check_values(folder: Path, data: TensorDict, horizon: int) -> None:
    """Refuses NaN or inf in a dataset's floating entries and demo lengths outside
    ``[1, horizon]``, naming the entry's file."""
    for key in sorted(data.keys()):
        t = data.get(key)
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            bad = int((~torch.isfinite(t)).reshape(t.shape[0], -1).any(-1).nonzero()[0, 0])
            raise ValueError(
                f"{folder / (key + '.memmap')}: {key!r} holds NaN or inf (episode {bad} first); "
                "a policy trained on it would learn NaN: regenerate the demonstrations"
            )
    lengths = data.get("demo_length").reshape(-1)
    if lengths.numel() and (int(lengths.min()) < 1 or int(lengths.max()) > horizon):
        raise ValueError(
            f"{folder / 'demo_length.memmap'}: demo lengths must lie in [1, horizon = {horizon}], "
            f"got {int(lengths.min())} .. {int(lengths.max())}"
        )


def vmin_from_dataset(path: str | Path, chunk_length: int, executed: int) -> float:
    """ACC's ``v_min`` by the demonstration rule (:func:`vlafail_rl.detectors.vmin_from_demos`)
    from a demo dataset's end-effector paths: what the pipeline's ``acc.v_min = "demos"``
    computes, for policies of chunk length H = ``chunk_length`` executing R = ``executed``.

    Raises:
        FileNotFoundError, ValueError: naming the file, as :func:`load_dataset`.
    """
    from vlafail_rl.detectors import vmin_from_demos

    data, _ = load_dataset(path)
    return vmin_from_demos(
        torch.as_tensor(data["ee_pos"]),
        chunk_length,
        executed,
        lengths=torch.as_tensor(data["demo_length"]),
    )
