"""Scored rollouts: collected with TorchRL collectors, stored one episode per file, resumable.

:func:`collect_rollouts` runs a TorchRL ``Collector`` (one worker) or ``MultiSyncCollector``
(several; each worker holds its own env, transforms and policy copy, so the policy's LLMD
features reach the transforms) over a task suite with the LLMD, ACC and FAIL transforms, or,
with ``backend="ray"``, TorchRL's ``RayCollector`` (one remote ``Collector`` per worker, on a
local Ray instance or an existing cluster; see ``docs/distributed.md``). Both backends give
every worker the same env maker and seed schedule, so they collect the same episodes. The
driver writes every complete episode as it arrives to ``episodes/ep_XXXXXX.safetensors`` (atomic
rename) with its metadata: per-step scores, alarms, chunks and end-effector positions,
observations (for replay scoring), the success label at the horizon, the seed, the suite and
versions. Episode ``i`` of a collection always has the same seed, whatever the number of
workers, so an interrupted collection resumes by collecting only the missing indices: nothing
finished is lost or duplicated.

:func:`collect_suites` runs several collections of one policy, task and detector settings
(differing in suite, size, seed and folder: a task's test suites) through one collector:
each worker runs its episodes collection after collection through an
:class:`~vlafail_rl.envs.sequence.EnvSequence`, so workers start once, not once per
collection (starting one takes longer than a ten-episode suite runs). Every episode is the one
its collection alone would collect, and each folder keeps its own files, metadata and lock.
Collections whose envs have other specs (a latency suite keeps an action queue in its state)
or whose episode seeds collide run through collectors of their own. The collector side (env
makers, collectors, splitting batches into episodes) is :mod:`vlafail_rl.data.collecting`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from vlafail_rl._io import OutputLock, atomic_write, check_output_dir
from vlafail_rl._progress import progress as progress_bar
from vlafail_rl._seeds import collection_episode_seed

__all__ = [
    "BACKENDS",
    "CollectConfig",
    "Episode",
    "calibrate_rollouts",
    "collect_rollouts",
    "collect_suites",
    "episode_files",
    "episode_seed",
    "load_episode",
    "load_rollouts",
    "resolve_acc",
    "threshold_binding",
]

logger = logging.getLogger(__name__)

from vlafail_rl.data.config import BACKENDS, CollectConfig  # noqa: E402
from vlafail_rl.detectors.acc_config import ACCConfig  # noqa: E402
from vlafail_rl.envs.obs_modes import has_images  # noqa: E402

_STEP_KEYS = {
    "observation": "observation",
    "action": "chunk",
    ("next", "chunk_ee_pos"): "chunk_ee_pos",
    "ee_pos": "ee_pos",
    ("next", "acc_raw"): "acc_raw",
    ("next", "fail_alarm"): "fail_alarm",
    ("next", "success"): "success",
}
"""What every episode file stores besides the live detectors' scores (see :func:`step_keys`)."""


def step_keys() -> dict[Any, str]:
    """Collected key -> stored name: the fixed entries plus each registered live detector's
    score (stored under the detector's name)."""
    from vlafail_rl.detectors import detectors

    return {**_STEP_KEYS, **{("next", d.live_key): d.name for d in detectors("live")}}


def episode_seed(base_seed: int, index: int) -> int:
    """The ManiSkill seed of episode ``index`` of a collection seeded ``base_seed``."""
    return collection_episode_seed(base_seed, index)


@dataclass
class Episode:
    """One stored scored episode; ``index`` comes from its file name, ``path``."""

    index: int
    seed: int
    success: bool
    steps: dict[str, torch.Tensor]
    meta: dict[str, str]
    path: Path | None = field(default=None, compare=False)

    @property
    def failed(self) -> bool:
        return not self.success


_EPISODE_FILE = re.compile(r"ep_(\d{6,})\.safetensors")


def _episode_index(name: str) -> int | None:
    """The index of an episode file name, or None: only the one spelling ``ep_{index:06d}``
    counts (``ep_0000001`` would shadow ``ep_000001``)."""
    m = _EPISODE_FILE.fullmatch(name)
    if m is None or name != f"ep_{int(m.group(1)):06d}.safetensors":
        return None
    return int(m.group(1))


def episode_files(out: str | Path) -> dict[int, Path]:
    """The episode files of a collection by index (from the file name), in index order.

    Files in ``episodes/`` that do not match ``ep_<index>.safetensors`` are ignored with a
    warning.
    """
    found: dict[int, Path] = {}
    for p in sorted((Path(out) / "episodes").glob("*.safetensors")):
        index = _episode_index(p.name)
        if index is None:
            logger.warning(
                "ignoring %s: not an episode file name (ep_<index>.safetensors, the index "
                "written with at least six digits and no extra leading zeros)",
                p,
            )
            continue
        found[index] = p
    return dict(sorted(found.items()))


def _write_episode(out: Path, index: int, traj: Any, meta: dict[str, str]) -> None:
    tensors = {}
    for key, name in step_keys().items():
        if key in traj.keys(True):
            tensors[name] = traj.get(key).detach().cpu().float().contiguous()
    if has_images(meta.get("obs_mode", "state")) and "pixels" in traj.keys():
        from vlafail_rl.policies import resize_pixels

        # what the policy saw at each query, once, at its own resolution (uint8; the
        # camera's for a policy that declares no image_size)
        pixels = traj.get("pixels").detach().cpu()
        size = int(meta.get("image_size", "0"))
        tensors["pixels"] = (resize_pixels(pixels, size) if size else pixels).contiguous()
    success = bool(traj.get(("next", "success"))[-1].reshape(-1)[0])
    seed = int(traj.get("episode_seed")[0].reshape(-1)[0])
    path = out / "episodes" / f"ep_{index:06d}.safetensors"
    meta = {**meta, "index": str(index), "seed": str(seed), "success": json.dumps(success)}
    atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))


def collect_rollouts(cfg: CollectConfig, progress: bool = True) -> Path:
    """Collects (or completes) exactly ``cfg.episodes`` scored episodes into ``cfg.out``.

    One writer per folder: ``cfg.out`` is locked for the whole collection. The LLMD
    statistics must belong to the checkpoint (fingerprint, prior-noise seed, feature shape)
    and the thresholds to the checkpoint, the statistics and the ACC settings. A resumed
    collection must have been started with the same settings: a difference is an error that
    names it, and nothing stored is touched. Several collections of one policy run through
    one collector with :func:`collect_suites`.

    Raises:
        ValueError: naming the file or setting, for any mismatch or bad input.
        OutputBusyError: if another process writes ``cfg.out``.
    """
    return collect_suites([cfg], progress)[0]


def resolve_acc(cfg: CollectConfig, policy: Any) -> ACCConfig:
    """ACC's settings of a collection, as one :class:`~vlafail_rl.detectors.ACCConfig` at the
    collection's R (:func:`executed_for`).

    ``cfg.acc``, when given, is used as it is (its R must be the collection's). Otherwise
    each of ``v_min``, ``acc_ema`` and ``acc_start`` comes from the first that has it: the
    value given; the thresholds file (the settings it was calibrated with, so its alarms mean
    what calibration measured); for ``v_min``, the demonstration rule on ``cfg.demos`` (what
    the pipeline uses); else ACC's defaults (for ``v_min`` with a warning: that floor inflates
    the scores of a robot holding still, and the benchmark found it worse for FAIL on every
    task).

    Raises:
        FileNotFoundError, ValueError: naming the file, for unreadable thresholds or demos, or
            a ``cfg.acc`` at another R.
    """
    r = executed_for(cfg, policy)
    if cfg.acc is not None:
        if cfg.acc.executed != r:
            raise ValueError(f"acc.executed={cfg.acc.executed}, but the collection's R is {r}")
        return cfg.acc
    bound: dict[str, Any] = {}
    if cfg.thresholds is not None and None in (cfg.v_min, cfg.acc_ema, cfg.acc_start):
        from vlafail_rl.calibration import ThresholdSet

        try:
            bound = ThresholdSet.load(cfg.thresholds).acc_settings()
        except ValueError as err:
            if "record no ACC settings" not in str(err):
                raise
    v_min = cfg.v_min
    if v_min is None and "v_min" in bound:
        v_min = float(bound["v_min"])
        logger.info("ACC v_min %.4g m: the value %s was calibrated with", v_min, cfg.thresholds)
    elif v_min is None and cfg.demos is not None:
        from vlafail_rl.data.demos import vmin_from_dataset

        v_min = vmin_from_dataset(cfg.demos, policy.chunk_length, r)
        logger.info("ACC v_min %.4g m: the demonstration rule on %s", v_min, cfg.demos)
    elif v_min is None:
        v_min = ACCConfig.v_min
        logger.warning(
            "ACC v_min: %g m, ACC's bare default (no --v-min, --thresholds or --demos); pass "
            "--demos with the policy's demonstrations for the rule the pipeline uses",
            v_min,
        )
    ema = cfg.acc_ema if cfg.acc_ema is not None else bound.get("ema", ACCConfig.ema)
    start = cfg.acc_start if cfg.acc_start is not None else bound.get("start", ACCConfig.start)
    return ACCConfig(executed=r, v_min=float(v_min), ema=float(ema), start=str(start))


def episode_file_bytes(policy: Any, queries: int, obs_mode: str, image_size: int) -> int:
    """An upper estimate of one episode file's size: per query the observation (at most 256
    floats), the chunk and its predicted positions, a dozen scalars, and with rgb the image."""
    h, d = policy.chunk_length, policy.action_dim
    obs = int(getattr(policy, "obs_dim", 0) or 256)
    per_query = 4 * (obs + h * d + h * 3 + 16)
    if has_images(obs_mode):
        per_query += 3 * (image_size or 128) ** 2
    return queries * per_query + 4096  # header and metadata


def _check_resources(cfg: CollectConfig, policy: Any, meta: dict[str, str], todo: int) -> None:
    """Before any worker starts: workers the machine can run, and the disk for the episodes.

    Raises:
        ValueError: for more process workers than CPUs.
        DiskFullError: when the output's device lacks the space the episodes need.
    """
    import os

    from vlafail_rl._io import check_free_space

    cpus = os.cpu_count() or 1
    if cfg.backend == "process" and cfg.workers > cpus:
        raise ValueError(
            f"--workers {cfg.workers}: this machine has {cpus} CPUs, and each worker runs its "
            f"own simulator, so more workers than CPUs only slow collection down; use at most "
            f"{cpus} (or --backend ray for a cluster)"
        )
    size = episode_file_bytes(
        policy,
        int(meta["horizon_queries"]),
        meta["obs_mode"],
        int(meta["image_size"]) if meta["image_size"].isdigit() else 0,
    )
    check_free_space(cfg.out, size * todo, f"collecting {todo} episodes")


def executed_for(cfg: CollectConfig, policy: Any) -> int:
    """R, the actions executed per query: ``cfg.executed``, or the policy's own.

    Raises:
        ValueError: unless ``1 <= R < H`` and R divides the task's episode length.
    """
    from vlafail_rl.envs import get_task

    r = policy.executed if cfg.executed is None else cfg.executed
    h, t = policy.chunk_length, get_task(cfg.task).episode_length
    if not 1 <= r < h or t % r:
        raise ValueError(
            f"executed={r}: need 1 <= R < H = {h} (the overlap is H - R) and R dividing the "
            f"episode length {t} of {cfg.task}"
        )
    return r


def collection_meta(
    cfg: CollectConfig,
    task: str,
    policy: Any,
    ckpt_meta: dict[str, Any],
    stats: Any,
    acc: ACCConfig,
) -> dict[str, str]:
    """What every episode file of a collection records about how it was collected."""
    import vlafail_rl
    from vlafail_rl.envs import get_task

    return {
        "task": task,
        "suite": cfg.suite,
        "checkpoint": str(cfg.ckpt),
        "fingerprint": ckpt_meta["fingerprint"],
        "noise": cfg.noise,
        "horizon_queries": str(get_task(task).episode_length // executed_for(cfg, policy)),
        "protocol": cfg.protocol,
        "base_seed": str(cfg.seed),
        "llmd_stats": stats.digest(),
        "acc": json.dumps(acc_settings(acc, policy.chunk_length), sort_keys=True),
        "thresholds": "none",
        "vlafail_rl": vlafail_rl.__version__,
    }


def acc_settings(acc: ACCConfig, chunk_length: int) -> dict[str, Any]:
    """The ACC settings scores (and so thresholds) depend on, as the episodes' ``acc``
    metadata and a thresholds file's ``bound_to.acc`` record them (chunks of ``chunk_length``)."""
    return {
        "chunk_length": chunk_length,
        "executed": acc.executed,
        "v_min": acc.v_min,
        "ema": acc.ema,
        "start": acc.start,
    }


def threshold_binding(episode_meta: dict[str, str]) -> dict[str, Any]:
    """What thresholds calibrated on a collection are valid for, from its episodes' metadata:
    the task, the checkpoint, the LLMD statistics, the ACC settings, the sampling mode and
    the episode protocol."""
    from vlafail_rl.calibration.conformal import LATER_BINDINGS

    try:
        binding = {
            "checkpoint": episode_meta["fingerprint"],
            "llmd_stats": episode_meta["llmd_stats"],
            "acc": json.loads(episode_meta["acc"]),
        }
        # recorded by every collection of this version; absent from some older ones
        binding.update({k: episode_meta[k] for k in LATER_BINDINGS if k in episode_meta})
        return binding
    except (KeyError, json.JSONDecodeError) as err:
        raise ValueError(
            f"the episode metadata lacks what thresholds are bound to ({err}); recollect "
            "the calibration rollouts with this version"
        ) from None


def _load_detector_inputs(
    cfg: CollectConfig, policy: Any, fingerprint: str, acc: ACCConfig
) -> tuple[Any, Any]:
    from vlafail_rl.calibration import ThresholdSet
    from vlafail_rl.detectors import LLMDStatistics

    c = policy
    stats = LLMDStatistics.load(
        cfg.stats,
        expected_fingerprint=fingerprint,
        expected_shape=(c.chunk_length, c.feature_dim),
        expected_noise_seed=c.noise_seed,
    )
    if cfg.thresholds is None:
        return stats, None
    from vlafail_rl.envs import get_task

    binding = {
        "task": get_task(cfg.task).name,
        "checkpoint": fingerprint,
        "llmd_stats": stats.digest(),
        "acc": acc_settings(acc, c.chunk_length),
        "noise": cfg.noise,
        "protocol": cfg.protocol,
    }
    from vlafail_rl.detectors import fail_members

    thresholds = ThresholdSet.load(cfg.thresholds, require=fail_members(), expected=binding)
    return stats, thresholds


def _checked_conditioning(policy: Any, task: str, suite: str, obs_mode: str) -> Any:
    """The policy's instruction layout (None without one), after checking here, before any
    worker starts, that its text encoder takes the suite's instruction."""
    from vlafail_rl.envs import get_suite, get_task
    from vlafail_rl.envs.instructions import suite_instruction
    from vlafail_rl.policies.interface import conditioning_of

    cond = conditioning_of(policy)
    spec = get_suite(task, suite, obs_mode)
    if cond is None:
        if spec.language is not None:
            raise ValueError(
                f"suite {suite!r} changes the instruction, and this policy reads none: "
                "language suites need an instruction-conditioned policy"
            )
        return None
    check = getattr(policy, "check_instruction", None)
    if check is not None:
        check(suite_instruction(get_task(task).name, spec.language))
    return cond


_SAME_COLLECTION = (
    "task",
    "suite",
    "fingerprint",
    "noise",
    "base_seed",
    "horizon_queries",
    "protocol",
    "obs_mode",
    "image_size",
    "llmd_stats",
    "acc",
    "thresholds",
)


def _check_same_collection(out: Path, meta: dict[str, str]) -> None:
    """Refuses to add episodes to a folder collected with other settings, naming them."""
    for path in episode_files(out).values():
        have = _read_meta(path)
        diffs = [
            f"{key}={have.get(key)!r} (now {meta[key]!r})"
            for key in _SAME_COLLECTION
            if have.get(key) != meta[key]
        ]
        if diffs:
            raise ValueError(
                f"{out} holds rollouts collected with other settings ({path.name}: "
                f"{', '.join(diffs)}); use another --out (existing episodes are left untouched)"
            )


def _read_meta(path: Path) -> dict[str, str]:
    try:
        with safe_open(str(path), framework="pt") as fh:
            return fh.metadata() or {}
    except (SafetensorError, OSError) as err:
        raise ValueError(f"rollout file {path} is corrupt or truncated: {err}") from None


def load_episode(path: str | Path) -> Episode:
    """One stored episode file, read as untrusted input.

    Raises:
        ValueError: naming the file, if it is corrupt or truncated, its metadata is missing
            or malformed, its stored index disagrees with its file name, or a score or
            observation holds NaN.
    """
    path = Path(path)
    index = _episode_index(path.name)
    if index is None:
        raise ValueError(
            f"{path} is not an episode file name (ep_<index>.safetensors, the index written "
            "with at least six digits and no extra leading zeros)"
        )
    meta = _read_meta(path)
    try:
        steps = load_file(str(path))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"rollout file {path} is corrupt or truncated: {err}") from None
    try:
        seed, success = int(meta["seed"]), json.loads(meta["success"])
        stored = int(meta.get("index", index))
    except (KeyError, ValueError) as err:
        raise ValueError(f"rollout file {path} has missing or malformed metadata: {err}") from None
    if not isinstance(success, bool):
        raise ValueError(f"rollout file {path}: success must be true or false, got {success!r}")
    if stored != index:
        raise ValueError(
            f"rollout file {path} records index {stored}, but its name says {index}: it was "
            "renamed or copied from another collection"
        )
    for key, t in steps.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ValueError(f"rollout file {path}: {key!r} holds NaN or inf")
    return Episode(index, seed, success, steps, meta, path)


def load_rollouts(path: str | Path, limit: int | None = None) -> list[Episode]:
    """All stored episodes of a collection, in index order (indices from the file names).

    Raises:
        FileNotFoundError: without an ``episodes/`` directory.
        ValueError: naming the first invalid episode file (see :func:`load_episode`).
    """
    path = Path(path)
    if not (path / "episodes").is_dir():
        raise FileNotFoundError(f"no rollouts in {path} (expected an episodes/ directory)")
    files = list(episode_files(path).values())
    return [load_episode(f) for f in files[:limit]]


def calibrate_rollouts(
    episodes: list[Episode], alpha: float, bonferroni: bool = False, source: object = "the rollouts"
) -> Any:
    """Thresholds for every live detector and FAIL from the successful episodes of one ID
    collection, bound to the checkpoint, LLMD statistics and ACC settings that collected them.

    Raises:
        ValueError: for non-ID or mixed collections, or fewer successful episodes than
            ``alpha`` needs for a finite threshold (saying how many are needed).
    """
    from dataclasses import replace

    from vlafail_rl.calibration import calibrate, min_calibration_size

    if not episodes:
        raise ValueError(f"{source} holds no episode")
    suites = {e.meta.get("suite") for e in episodes}
    if suites != {"id"}:
        raise ValueError(f"calibration needs in-distribution rollouts, got suites {sorted(suites)}")
    bindings = {json.dumps(threshold_binding(e.meta), sort_keys=True) for e in episodes}
    if len(bindings) > 1:
        raise ValueError(f"{source} mixes episodes of different checkpoints or detector settings")
    good = [e for e in episodes if e.success]
    a = alpha / 2 if bonferroni else alpha
    need = min_calibration_size(a)
    if len(good) < need:
        raise ValueError(
            f"{source}: {len(good)} successful episode(s) of {len(episodes)}, but alpha={a:g} "
            f"needs at least {need} for a finite threshold (with fewer, FAIL never alarms); "
            "collect more calibration rollouts or raise --cp-alpha"
        )
    from vlafail_rl.detectors import detectors, fail_members

    names = [d.name for d in detectors("live") if d.calibrated and d.name in good[0].steps]
    scores = {k: [e.steps[k].reshape(-1) for e in good] for k in names}
    split = "bonferroni" if bonferroni else "none"
    ts = calibrate(scores, alpha, fail_members=fail_members(), alpha_split=split)
    return replace(ts, bound_to=threshold_binding(episodes[0].meta))


_PER_COLLECTION = ("suite", "episodes", "out", "seed")
"""The settings in which the collections of one :func:`collect_suites` call may differ."""


@dataclass
class _Job:
    """One collection: its config, folder, episode metadata, missing indices, env config."""

    cfg: CollectConfig
    out: Path
    meta: dict[str, str]
    todo: list[int]
    env_cfg: dict[str, Any]

    def seed(self, index: int) -> int:
        return episode_seed(self.cfg.seed, index)


def collect_suites(cfgs: Sequence[CollectConfig], progress: bool = True) -> list[Path]:
    """Collects (or completes) every collection of ``cfgs``, through shared workers.

    The collections must share everything but their suite, size, base seed and folder (one
    policy, task, statistics, thresholds, ACC and sampling settings, workers, backend). Each
    is checked and locked as :func:`~vlafail_rl.data.rollouts.collect_rollouts` checks one,
    all before any worker starts.

    Returns:
        The collection folders, in the order of ``cfgs``.

    Raises:
        ValueError: for collections that differ in another setting (naming it), or any
            check of :func:`~vlafail_rl.data.rollouts.collect_rollouts`.
        OutputBusyError: if another process writes one of the folders.
    """
    from vlafail_rl.envs import get_suite, get_task
    from vlafail_rl.policies import check_env_inputs, load_chunked_policy

    cfgs = list(cfgs)
    if not cfgs:
        return []
    _check_shared(cfgs)
    first = cfgs[0]
    outs = [check_output_dir(c.out, "--out") for c in cfgs]
    if len(set(outs)) != len(outs):
        raise ValueError(f"two collections write one folder: {[str(o) for o in outs]}")
    spec = get_task(first.task)
    policy, ckpt_meta = load_chunked_policy(first.ckpt)
    obs_mode, image_size = check_env_inputs(policy, first.obs_mode, first.image_size, first.ckpt)
    for c in cfgs:
        get_suite(c.task, c.suite, obs_mode)  # visual suites need an image policy
    executed_for(first, policy)
    acc = resolve_acc(first, policy)
    stats, thresholds = _load_detector_inputs(first, policy, ckpt_meta["fingerprint"], acc)
    with contextlib.ExitStack() as locks:
        jobs = []
        for c, out in zip(cfgs, outs, strict=True):
            meta = collection_meta(c, spec.name, policy, ckpt_meta, stats, acc)
            meta.update(obs_mode=obs_mode, image_size=str(image_size))
            if thresholds is not None:
                meta["thresholds"] = thresholds.digest()
            locks.enter_context(OutputLock(out, f"vlafail collect {spec.name}/{c.suite}"))
            (out / "episodes").mkdir(parents=True, exist_ok=True)
            for stale in (out / "episodes").glob(".ep_*.tmp"):  # left by a killed writer
                stale.unlink()
            _check_same_collection(out, meta)
            todo = [i for i in range(c.episodes) if i not in episode_files(out)]
            if todo:
                _check_resources(c, policy, meta, len(todo))
                env_cfg = _env_config(c, policy, acc, stats, thresholds, ckpt_meta, meta)
                jobs.append(_Job(c, out, meta, todo, env_cfg))
        for group in _groups(jobs):
            _collect(group, policy, progress)
    return outs


def _check_shared(cfgs: list[CollectConfig]) -> None:
    """Refuses collections that differ in more than :data:`_PER_COLLECTION`."""
    shared = [f.name for f in dataclasses.fields(CollectConfig) if f.name not in _PER_COLLECTION]
    for c in cfgs[1:]:
        differ = [n for n in shared if getattr(c, n) != getattr(cfgs[0], n)]
        if differ:
            raise ValueError(
                f"collections run together must differ only in {', '.join(_PER_COLLECTION)}; "
                f"these also differ in {', '.join(differ)}"
            )


def _env_config(
    cfg: CollectConfig,
    policy: Any,
    acc: Any,
    stats: Any,
    thresholds: Any,
    ckpt_meta: dict[str, Any],
    meta: dict[str, str],
) -> dict[str, Any]:
    """What a worker builds one collection's env from (see :func:`_make_env`)."""
    from vlafail_rl.detectors import detectors, fail_members
    from vlafail_rl.envs import get_suite, get_task
    from vlafail_rl.policies.checkpoint import trained_action_layout, trained_control_mode

    return {
        "task": get_task(meta["task"]),
        "suite": get_suite(meta["task"], cfg.suite, meta["obs_mode"]),
        "H": policy.chunk_length,
        "R": acc.executed,
        "stats": stats,
        "fingerprint": ckpt_meta["fingerprint"],
        "thresholds": thresholds,
        "acc": acc,
        "protocol": cfg.protocol,
        "obs_mode": meta["obs_mode"],
        "live": detectors("live"),
        "fail_members": fail_members(),
        "conditioning": _checked_conditioning(policy, meta["task"], cfg.suite, meta["obs_mode"]),
        # the mode the policy was trained in (demos made with --control-mode), else the task's
        "control_mode": trained_control_mode(ckpt_meta, meta["task"]),
        # where the task's actions sit in the policy's (tasks of several modes in one policy)
        "action_layout": trained_action_layout(ckpt_meta, meta["task"]),
    }


def _groups(jobs: list[_Job]) -> list[list[_Job]]:
    """The jobs in groups of one collector each: collections whose envs share their specs
    (the suites' action latency, the one perturbation that adds state) and whose episode
    seeds do not collide, in the given order."""
    groups: list[tuple[int, set[int], list[_Job]]] = []
    for job in jobs:
        latency = job.env_cfg["suite"].action_latency
        seeds = {job.seed(i) for i in job.todo}
        for key, used, members in groups:
            if key == latency and not used & seeds:
                used |= seeds
                members.append(job)
                break
        else:
            groups.append((latency, seeds, [job]))
    return [members for _, _, members in groups]


def _worker_maker(jobs: list[_Job], slots: list[tuple[int, int]]) -> Any:
    """A worker's env maker for its ``(job, index)`` slots (in order): the plain env of one
    collection, or the sequence of several."""
    from vlafail_rl.data.collecting import _make_env, _make_env_sequence

    blocks: list[tuple[int, list[int]]] = []
    for j, i in slots:
        if not blocks or blocks[-1][0] != j:
            blocks.append((j, []))
        blocks[-1][1].append(jobs[j].seed(i))
    if len(blocks) == 1:
        j, seeds = blocks[0]
        return functools.partial(_make_env, jobs[j].env_cfg, seeds)
    return functools.partial(_make_env_sequence, [(jobs[j].env_cfg, s) for j, s in blocks])


def _collect(jobs: list[_Job], policy: Any, progress: bool) -> None:
    """The missing episodes of ``jobs`` through one collector, each written to its folder."""
    from vlafail_rl.data.collecting import _EpisodeSplitter, _make_collector
    from vlafail_rl.data.collectors import close_collector, workers_without_sigint
    from vlafail_rl.policies import PolicyActor

    cfg = jobs[0].cfg
    queries = int(jobs[0].meta["horizon_queries"])
    wanted = {(j, i) for j, job in enumerate(jobs) for i in job.todo}
    w = min(cfg.workers, len(wanted))
    per_worker = -(-len(wanted) // w)
    # Pad every worker to the same count (sync collectors step all workers alike); padded
    # slots run episodes of the last collection past its request, which are not stored: a
    # collection holds exactly the requested episodes.
    last = len(jobs) - 1
    extra = range(jobs[last].cfg.episodes, jobs[last].cfg.episodes + w * per_worker)
    slots = [(j, i) for j, job in enumerate(jobs) for i in job.todo]
    slots += [(last, i) for i in extra[: w * per_worker - len(slots)]]
    slot_of_seed = {jobs[j].seed(i): (j, i) for j, i in slots}
    makers = [_worker_maker(jobs, slots[k::w]) for k in range(w)]
    actor = PolicyActor(policy, noise=cfg.noise)
    # Episodes have at most `queries` frames (exactly that at a fixed horizon, where each
    # batch holds one whole episode per worker), so `total` frames let every worker finish
    # its `per_worker` episodes; with end-on-success the loop stops as soon as all are stored.
    total = w * per_worker * queries
    quiet = {"auto_register_policy_transforms": False}  # the env has every transform it needs
    task = jobs[0].meta["task"]
    suites = "+".join(job.cfg.suite for job in jobs)
    requested = sum(job.cfg.episodes for job in jobs)
    bar = progress_bar(
        total=requested,
        initial=requested - len(wanted),  # a resumed collection counts the stored ones
        desc=f"collect {task}/{suites}",
        unit="ep",
        enabled=progress,
    )
    splitter = _EpisodeSplitter(w, queries)
    collector = None
    try:
        with workers_without_sigint():  # Ctrl-C reaches this process only
            collector = _make_collector(cfg, makers, actor, queries, total, w, quiet)
        for batch in collector:
            for traj in splitter.episodes(batch):
                slot = slot_of_seed.get(int(traj.get("episode_seed").reshape(-1)[0]))
                if slot in wanted:
                    job = jobs[slot[0]]
                    _write_episode(job.out, slot[1], traj, job.meta)
                    wanted.discard(slot)
                    bar.update(1)
            if not wanted:
                break
    finally:
        if collector is not None:
            close_collector(collector)  # also its weight-sync schemes: see data/collectors.py
        bar.close()
    if wanted:
        raise RuntimeError(
            f"the collector stopped before episodes {sorted(wanted)} were complete; this is a bug"
        )
