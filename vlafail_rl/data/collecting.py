"""The collector side of a scored collection: the workers' env makers and the collectors.

:func:`~vlafail_rl.data.rollouts.collect_suites` (and so
:func:`~vlafail_rl.data.rollouts.collect_rollouts`) builds its collector here: each worker's
env comes from :func:`_make_env` (one collection's env, with its seed schedule) or
:func:`_make_env_sequence` (several collections' envs in turn, an
:class:`~vlafail_rl.envs.sequence.EnvSequence`), the collector from :func:`_make_collector`
(a ``Collector``, a ``MultiSyncCollector`` or TorchRL's ``RayCollector``), and whole
episodes come out of its batches through :class:`_EpisodeSplitter`. Nothing here reads or
writes an episode file.
"""

from __future__ import annotations

import functools
import importlib.util
import logging
from typing import Any

import torch

from vlafail_rl.data.config import RAY_INSTALL_HINT, CollectConfig
from vlafail_rl.envs.obs_modes import has_images

logger = logging.getLogger(__name__)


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
        render_backend="cpu" if has_images(c["obs_mode"]) else "none",
        conditioning=c.get("conditioning"),
        control_mode=c.get("control_mode"),
        action_layout=c.get("action_layout"),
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

        from vlafail_rl.data.collectors import worker_context

        # TorchRL follows the process-wide start method. Workers forked from this process
        # would inherit its simulators and renderer (those of a process that has rendered,
        # an RGB trainer's evaluation, hang at start-up), so they start from a fork server
        # that has only imported (data/collectors.py worker_context) or fresh (spawn).
        method = worker_context(cfg.start_method).get_start_method()
        if mp.get_start_method(allow_none=True) != method:
            logger.debug("collection workers: multiprocessing start method -> %s", method)
            mp.set_start_method(method, force=True)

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
