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
"""

from __future__ import annotations

import functools
import importlib.util
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

__all__ = [
    "BACKENDS",
    "CollectConfig",
    "Episode",
    "collect_rollouts",
    "episode_seed",
    "load_rollouts",
]

logger = logging.getLogger(__name__)

BACKENDS = ("process", "ray")
RAY_INSTALL_HINT = "pip install -e '.[distributed]'"

STEP_KEYS = {
    "observation": "observation",
    "action": "chunk",
    ("next", "chunk_ee_pos"): "chunk_ee_pos",
    "ee_pos": "ee_pos",
    ("next", "llmd_score"): "llmd",
    ("next", "acc_score"): "acc",
    ("next", "acc_raw"): "acc_raw",
    ("next", "fail_alarm"): "fail_alarm",
}


def episode_seed(base_seed: int, index: int) -> int:
    """The ManiSkill seed of episode ``index`` of a collection seeded ``base_seed``."""
    return int(
        np.random.SeedSequence([base_seed & 0xFFFFFFFF, 7, index]).generate_state(1)[0] % 2**31
    )


@dataclass
class CollectConfig:
    """Collect scored rollouts (LLMD, ACC, FAIL per step) of a policy on a task suite."""

    ckpt: Path
    """Policy checkpoint."""
    stats: Path
    """LLMD statistics of that checkpoint."""
    task: str = "PickCube"
    suite: str = "id"
    episodes: int = 20
    out: Path = Path("runs/rollouts/PickCube-id")
    workers: int = 1
    seed: int = 0
    """Base seed of the episode seeds (disjoint from demo seeds for any seed)."""
    noise: str = "fixed"
    """Policy sampling noise: fixed (deterministic, LLMD for free) or parallel."""
    thresholds: Path | None = None
    """Calibrated thresholds: adds FAIL's alarms to every step."""
    v_min: float = 1e-3
    ema: float = 0.9
    backend: str = "process"
    """Where the workers run: process (local subprocesses) or ray (Ray actors, local or a
    cluster; needs `pip install -e '.[distributed]'`)."""
    ray_address: str | None = None
    """With --backend ray: address of a running Ray cluster (e.g. 10.0.0.1:6379 or auto);
    None starts a local Ray instance with --workers CPUs."""

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.workers < 1:
            raise ValueError(
                f"episodes and workers must be >= 1, got {self.episodes}, {self.workers}"
            )
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be 'process' or 'ray', got {self.backend!r}")
        if self.ray_address is not None and self.backend != "ray":
            raise ValueError(
                f"ray_address={self.ray_address!r} needs backend='ray', got {self.backend!r}"
            )
        if self.noise not in ("fixed", "parallel"):
            raise ValueError(
                f"noise must be 'fixed' or 'parallel' (reproducible), got {self.noise!r}"
            )


@dataclass
class Episode:
    """One stored scored episode."""

    index: int
    seed: int
    success: bool
    steps: dict[str, torch.Tensor]
    meta: dict[str, str]

    @property
    def failed(self) -> bool:
        return not self.success


def _make_env(cfg_dict: dict[str, Any], schedule: list[int]):
    from torchrl.envs import Compose, TransformedEnv

    from vlafail_rl.calibration import ThresholdSet
    from vlafail_rl.detectors import LLMDStatistics
    from vlafail_rl.envs import ChunkConfig, ManiSkillEnv
    from vlafail_rl.transforms import ACCScore, FailureMonitor, LLMDScore

    c = cfg_dict
    env = ManiSkillEnv(
        c["task"], c["suite"], chunk=ChunkConfig(c["H"], c["R"]), seed_schedule=schedule
    )
    # The Ray backend ships the loaded statistics and thresholds (cluster nodes need not share
    # a file system with the driver); the process backend passes their paths.
    stats = c["stats"]
    if isinstance(stats, LLMDStatistics):
        stats.check_compatible(fingerprint=c["fingerprint"])
    else:
        stats = LLMDStatistics.load(stats, expected_fingerprint=c["fingerprint"])
    transforms = [LLMDScore(stats), ACCScore(executed=c["R"], v_min=c["v_min"], alpha=c["ema"])]
    thresholds = c["thresholds"]
    if thresholds:
        if not isinstance(thresholds, ThresholdSet):
            thresholds = ThresholdSet.load(thresholds, require=["llmd", "acc"])
        transforms.append(FailureMonitor(thresholds))
    return TransformedEnv(env, Compose(*transforms))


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


def _done_indices(out: Path) -> set[int]:
    return {int(p.stem.split("_")[1]) for p in (out / "episodes").glob("ep_*.safetensors")}


def _write_episode(out: Path, index: int, traj: Any, meta: dict[str, str]) -> None:
    tensors = {}
    for key, name in STEP_KEYS.items():
        if key in traj.keys(True):
            tensors[name] = traj.get(key).detach().cpu().float().contiguous()
    success = bool(traj.get(("next", "success"))[-1].reshape(-1)[0])
    seed = int(traj.get("episode_seed")[0].reshape(-1)[0])
    path = out / "episodes" / f"ep_{index:06d}.safetensors"
    tmp = path.with_name(path.name + ".tmp")
    save_file(
        tensors,
        str(tmp),
        metadata={**meta, "index": str(index), "seed": str(seed), "success": json.dumps(success)},
    )
    os.replace(tmp, path)


def collect_rollouts(cfg: CollectConfig, progress: bool = True) -> Path:
    """Collects (or completes) ``cfg.episodes`` scored episodes into ``cfg.out``."""
    from torchrl.collectors import Collector, MultiSyncCollector

    import vlafail_rl
    from vlafail_rl.envs import get_suite, get_task
    from vlafail_rl.policies import FlowPolicyActor, load_policy

    spec = get_task(cfg.task)
    get_suite(cfg.task, cfg.suite)
    policy, meta = load_policy(cfg.ckpt)
    if policy.config.image_size:
        raise ValueError(
            f"{cfg.ckpt} is an RGB policy (image_size={policy.config.image_size}); scored "
            "collection supports state-observation policies only for now"
        )
    out = Path(cfg.out)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    c = policy.config
    queries = spec.horizon // c.executed
    store_meta = {
        "task": spec.name,
        "suite": cfg.suite,
        "checkpoint": str(cfg.ckpt),
        "fingerprint": meta["fingerprint"],
        "noise": cfg.noise,
        "horizon_queries": str(queries),
        "base_seed": str(cfg.seed),
        "vlafail_rl": vlafail_rl.__version__,
    }
    _check_same_collection(out, store_meta)
    todo = [i for i in range(cfg.episodes) if i not in _done_indices(out)]
    if not todo:
        return out
    w = min(cfg.workers, len(todo))
    per_worker = -(-len(todo) // w)
    # Pad every worker to the same count (sync collectors step all workers alike); padded
    # slots are real extra episodes with indices past the request, kept like any other.
    extra = iter(range(cfg.episodes, cfg.episodes + w * per_worker))
    slots = todo + [next(extra) for _ in range(w * per_worker - len(todo))]
    assignment = [slots[k::w] for k in range(w)]
    seed_to_index = {episode_seed(cfg.seed, i): i for i in slots}
    env_cfg: dict[str, Any] = {
        "task": spec.name,
        "suite": cfg.suite,
        "H": c.chunk_length,
        "R": c.executed,
        "stats": str(cfg.stats),
        "fingerprint": meta["fingerprint"],
        "thresholds": None if cfg.thresholds is None else str(cfg.thresholds),
        "v_min": cfg.v_min,
        "ema": cfg.ema,
    }
    if cfg.backend == "ray":
        from vlafail_rl.calibration import ThresholdSet
        from vlafail_rl.detectors import LLMDStatistics

        env_cfg["stats"] = LLMDStatistics.load(cfg.stats, expected_fingerprint=meta["fingerprint"])
        if cfg.thresholds is not None:
            env_cfg["thresholds"] = ThresholdSet.load(cfg.thresholds, require=["llmd", "acc"])
    makers = [
        functools.partial(_make_env, env_cfg, [episode_seed(cfg.seed, i) for i in a])
        for a in assignment
    ]
    actor = FlowPolicyActor(policy, noise=cfg.noise)
    total = w * per_worker * queries
    quiet = {"auto_register_policy_transforms": False}  # the env has every transform it needs
    if cfg.backend == "ray":
        collector = _ray_collector(makers, actor, queries, total, cfg.ray_address)
    elif w == 1:
        collector = Collector(
            makers[0], actor, frames_per_batch=queries, total_frames=total, **quiet
        )
    else:
        from torchrl.weight_update import SharedMemWeightSyncScheme

        # The policy never changes during collection; atomic=True (TorchRL's coming default)
        # gives each worker its own copy of the weights and silences the FutureWarning.
        collector = MultiSyncCollector(
            makers,
            actor,
            frames_per_batch=w * queries,
            total_frames=total,
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **quiet,
        )
    bar = tqdm(
        total=len(todo), desc=f"collect {spec.name}/{cfg.suite}", unit="ep", disable=not progress
    )
    try:
        for batch in collector:
            rows = batch.reshape(-1, queries) if batch.ndim == 1 else batch
            for traj in rows.unbind(0):
                seeds = traj.get("episode_seed").reshape(-1)
                if not bool((seeds == seeds[0]).all()) or not bool(traj.get(("next", "done"))[-1]):
                    raise RuntimeError("a collected batch is not one whole episode; this is a bug")
                index = seed_to_index[int(seeds[0])]
                _write_episode(out, index, traj, store_meta)
                if index < cfg.episodes:
                    bar.update(1)
    finally:
        collector.shutdown()
        bar.close()
    return out


def _check_same_collection(out: Path, meta: dict[str, str]) -> None:
    for path in sorted((out / "episodes").glob("ep_*.safetensors"))[:1]:
        have = _read_meta(path)
        for key in ("task", "suite", "fingerprint", "noise", "base_seed"):
            if have.get(key) != meta[key]:
                raise ValueError(
                    f"{out} holds rollouts with {key}={have.get(key)!r}, not {meta[key]!r}; use "
                    "another --out (existing episodes are left untouched)"
                )


def _read_meta(path: Path) -> dict[str, str]:
    try:
        with safe_open(str(path), framework="pt") as fh:
            return fh.metadata() or {}
    except (SafetensorError, OSError) as err:
        raise ValueError(f"rollout file {path} is corrupt or truncated: {err}") from None


def load_rollouts(path: str | Path, limit: int | None = None) -> list[Episode]:
    """All stored episodes of a collection, in index order.

    Raises:
        FileNotFoundError: without an ``episodes/`` directory.
        ValueError: naming the first corrupt or truncated episode file.
    """
    path = Path(path)
    files = sorted((path / "episodes").glob("ep_*.safetensors"))
    if not (path / "episodes").is_dir():
        raise FileNotFoundError(f"no rollouts in {path} (expected an episodes/ directory)")
    episodes = []
    for f in files[:limit]:
        meta = _read_meta(f)
        try:
            steps = load_file(str(f))
        except (SafetensorError, OSError) as err:
            raise ValueError(f"rollout file {f} is corrupt or truncated: {err}") from None
        episodes.append(
            Episode(int(meta["index"]), int(meta["seed"]), json.loads(meta["success"]), steps, meta)
        )
    return episodes
