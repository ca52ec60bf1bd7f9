"""Running the collectors: one or several collections of one policy through one collector.

:func:`collect_suites` is what :func:`~vlafail_rl.data.rollouts.collect_rollouts` runs, for
one collection or for several of the same policy, task and detector settings that differ in
suite, size, seed and folder (a task's test suites). Several collections share the
collector's workers: each worker runs its episodes collection after collection through an
:class:`~vlafail_rl.envs.sequence.EnvSequence`, so the workers start once, not once per
collection (starting one takes longer than a ten-episode suite runs). Every episode is the
one its collection alone would collect (its seed comes from its collection's base seed and
its index; each reset rebuilds the scene), and each collection folder holds its own files,
metadata and lock, so any of them resumes on its own.

Collections whose envs have other specs (a latency suite keeps a queue of actions in its
state) or whose episode seeds collide run through collectors of their own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib.util
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from vlafail_rl._io import OutputLock, check_output_dir
from vlafail_rl._progress import progress as progress_bar
from vlafail_rl.data.config import RAY_INSTALL_HINT, CollectConfig
from vlafail_rl.data.rollouts import (
    _check_resources,
    _check_same_collection,
    _checked_conditioning,
    _load_detector_inputs,
    _write_episode,
    collection_meta,
    episode_files,
    episode_seed,
    executed_for,
    resolve_acc,
)

__all__ = ["collect_suites"]

logger = logging.getLogger(__name__)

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


def _make_env(cfg_dict: dict[str, Any], schedule: list[int]):
    from torchrl.envs import Compose

    from vlafail_rl.calibration import ThresholdSet
    from vlafail_rl.detectors import LiveContext, LLMDStatistics
    from vlafail_rl.envs import ChunkConfig, make_env
    from vlafail_rl.transforms import FailureMonitor

    c = cfg_dict
    env = make_env(
        c["task"],
        c["suite"],
        chunk=ChunkConfig(c["H"], c["R"]),
        seed_schedule=schedule,
        end_on_success=c["protocol"] == "end-on-success",
        obs_mode=c["obs_mode"],
        render_backend="cpu" if c["obs_mode"] == "rgb" else "none",
        conditioning=c.get("conditioning"),
    )  # task and suite travel as specs: workers need not know the user's registrations
    # The driver loads and checks the statistics and thresholds once and ships the objects,
    # so workers (Ray nodes included) need no shared file system and read no file.
    stats: LLMDStatistics = c["stats"]
    stats.check_compatible(fingerprint=c["fingerprint"])
    ctx = LiveContext(c["R"], c["H"], stats, acc=c["acc"])
    # The live detectors travel with the config (a worker process has only the built-ins
    # registered); FAIL's alarm follows them.
    transforms = [d.live_transform(ctx) for d in c["live"]]
    thresholds: ThresholdSet | None = c["thresholds"]
    if thresholds is not None:
        transforms.append(FailureMonitor(thresholds, detectors=c["fail_members"]))
    return env.append_transform(Compose(*transforms))  # after the suite's perturbations


def _make_env_sequence(blocks: list[tuple[dict[str, Any], list[int]]]):
    """One worker's env for several collections: their envs in turn (:class:`EnvSequence`),
    each with its seed schedule."""
    from vlafail_rl.envs.sequence import EnvSequence

    return EnvSequence(
        [(functools.partial(_make_env, cfg, seeds), len(seeds)) for cfg, seeds in blocks]
    )


def _worker_maker(jobs: list[_Job], slots: list[tuple[int, int]]) -> functools.partial:
    """A worker's env maker for its ``(job, index)`` slots (in order): the plain env of one
    collection, or the sequence of several."""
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
    bar = progress_bar(
        total=len(wanted), desc=f"collect {task}/{suites}", unit="ep", enabled=progress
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


def _make_collector(
    cfg: CollectConfig,
    makers: list[Any],
    actor: Any,
    queries: int,
    total: int,
    w: int,
    quiet: dict[str, Any],
) -> Any:
    """The collector of ``w`` workers (``Collector``, ``MultiSyncCollector`` or Ray)."""
    from torchrl.collectors import Collector, MultiSyncCollector

    if cfg.backend == "ray":
        return _ray_collector(makers, actor, queries, total, cfg.ray_address)
    elif w == 1:
        return Collector(makers[0], actor, frames_per_batch=queries, total_frames=total, **quiet)
    else:
        import multiprocessing as mp

        from torchrl.weight_update import SharedMemWeightSyncScheme

        if mp.get_start_method(allow_none=True) == "fork":
            # TorchRL follows the process-wide start method. Forked workers of a process
            # that has rendered (an RGB trainer's evaluation) hang at start-up in the
            # renderer, so start them fresh, as TorchRL does by default.
            logger.info("collection workers: multiprocessing start method fork -> spawn")
            mp.set_start_method("spawn", force=True)

        # The policy never changes during collection; atomic=True (TorchRL's coming default)
        # gives each worker its own copy of the weights and silences the FutureWarning.
        return MultiSyncCollector(
            makers,
            actor,
            frames_per_batch=w * queries,
            total_frames=total,
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **quiet,
        )


class _EpisodeSplitter:
    """Whole episodes from a collector's batches, whatever their lengths.

    A batch holds ``frames`` consecutive steps of each of ``workers`` envs (``[W, frames]``,
    or ``[W * frames]`` concatenated); an episode ends at a step whose ``("next", "done")``
    is set and may continue into the next batch, so each worker's unfinished tail is kept
    until its end arrives.
    """

    def __init__(self, workers: int, frames: int) -> None:
        self.workers = workers
        self.frames = frames
        self._tails: list[Any] = [None] * workers

    def episodes(self, batch: Any) -> list[Any]:
        from tensordict import TensorDictBase

        rows = batch.reshape(self.workers, -1) if batch.ndim == 1 else batch
        if rows.shape[0] != self.workers:
            raise RuntimeError(f"a batch of shape {tuple(batch.shape)} for {self.workers} workers")
        out = []
        for w, row in enumerate(rows.unbind(0)):
            tail: TensorDictBase | None = self._tails[w]
            if tail is not None:
                row = torch.cat([tail, row], 0)
            ends = row.get(("next", "done")).reshape(row.shape[0], -1)[:, 0].nonzero().flatten()
            start = 0
            for end in ends.tolist():
                traj = row[start : end + 1]
                seeds = traj.get("episode_seed").reshape(-1)
                if not bool((seeds == seeds[0]).all()) or traj.shape[0] > self.frames:
                    raise RuntimeError("a collected trajectory is not one episode; this is a bug")
                out.append(traj)
                start = end + 1
            self._tails[w] = row[start:] if start < row.shape[0] else None
        return out


def _ray_collector(
    makers: list[functools.partial],
    actor: Any,
    queries: int,
    total: int,
    address: str | None,
) -> Any:
    """TorchRL's ``RayCollector``: one remote ``Collector`` per env maker, stepped in sync.

    ``sync=True`` makes every worker collect exactly one episode (``queries`` frames) per
    batch, like ``MultiSyncCollector``, so each worker uses up its own seed schedule and no
    more (an async collector lets fast workers run ahead, past their schedule).
    """
    if importlib.util.find_spec("ray") is None:
        raise ImportError(
            f"backend='ray' needs Ray, which is not installed: {RAY_INSTALL_HINT} (or pip "
            "install 'ray[default]>=2.9')"
        )
    from torchrl.collectors import Collector
    from torchrl.collectors.distributed import RayCollector

    w = len(makers)
    # Ray prefixes every line a worker prints with the actor's repr (here the whole collector,
    # many lines long): keep the workers' output in Ray's own logs (/tmp/ray/session_latest/
    # logs) unless this logger is at DEBUG. Worker errors still reach the driver as exceptions.
    init: dict[str, Any] = {"log_to_driver": logger.isEnabledFor(logging.DEBUG)}
    if address is None:
        init.update(num_cpus=w, include_dashboard=False)
    else:
        init["address"] = address
    logger.info(
        "Ray backend: %d workers on %s", w, "a local Ray instance" if address is None else address
    )
    collector = RayCollector(
        makers,
        actor,
        collector_class=Collector,
        collector_kwargs={"auto_register_policy_transforms": False},
        frames_per_batch=w * queries,
        total_frames=total,
        sync=True,
        ray_init_config=init,
        remote_configs={"num_cpus": 1},
    )
    # Every actor got a pickled copy of the policy; one explicit sync through TorchRL's weight
    # scheme makes it the driver's weights by construction (and is what RayCollector expects).
    collector.update_policy_weights_(actor)
    return collector
