"""Stage ``scores-seed<k>``: :func:`_scores_stage` (every detector's scores of the stored
calibration and test rollouts under seed ``k``: the live ones as stored, LLMD under seed
``k``'s ``a0*``, the baselines replayed, ACC's ablations)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from vlafail_rl._progress import progress as progress_bar
from vlafail_rl._seeds import PipelineSeeds
from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import PipelineConfig
from vlafail_rl.pipeline.stages.acc import _acc_variants, acc_grid
from vlafail_rl.pipeline.stages.results import AccVmin, Collection, LLMDFits, Scores, Trained

__all__ = ["_scored_calibration_episodes", "_scores_stage"]


def _scored_calibration_episodes(cfg: PipelineConfig, path: str | Path) -> list[Any]:
    """The calibration episodes the scores stage replays: the first ``max(sizes)`` successes
    under each protocol (fixed horizon: success at the horizon; end on success: a success at
    any query), in collection order."""
    from vlafail_rl.data.protocols import first_success
    from vlafail_rl.data.rollouts import load_rollouts

    n = max(cfg.calibration.sizes)
    episodes = load_rollouts(path)
    fixed = [e.index for e in episodes if e.success][:n]
    anytime = [
        e.index
        for e in episodes
        if "success" in e.steps and first_success(e.steps["success"]) is not None
    ][:n]
    keep = set(fixed) | set(anytime)
    return [e for e in episodes if e.index in keep]


def _scores_inputs(
    cfg: PipelineConfig,
    seed: int,
    llmd: LLMDFits,
    calib: Collection,
    tests: list[Collection],
    vmin: AccVmin,
) -> dict[str, Any]:
    return {
        "seed": seed,
        "calibration": calib.key,
        "n_calibration": max(cfg.calibration.sizes),
        "tests": [t.key for t in tests],
        "llmd": llmd.seed(seed).key,
        "global": llmd.global_fit.key if cfg.ablations and seed == 0 else None,  # type: ignore[union-attr]
        "baselines": list(cfg.baselines.detectors),
        "samples": cfg.baselines.samples,
        "ace_alpha": cfg.baselines.ace_alpha,
        "overlaps": list(cfg.acc.overlaps),
        "v_min": cfg.acc.metres(cfg.acc.v_min, vmin.v_min),
        "ema": cfg.acc.ema,
        "start": cfg.acc.start,
        "grid": acc_grid(cfg, vmin) if cfg.ablations and seed == 0 else [],
        "protocols": "both",
    }


def _scores_stage(
    cfg: PipelineConfig,
    seed: int,
    trained: Trained,
    llmd: LLMDFits,
    calib: Collection,
    tests: list[Collection],
    vmin: AccVmin,
    cache: StageCache,
) -> Scores:
    """Cached: the scores of every calibration and test episode under seed ``seed``."""
    from vlafail_rl.data.rollouts import load_rollouts
    from vlafail_rl.data.scores import save_scores

    inputs = _scores_inputs(cfg, seed, llmd, calib, tests, vmin)

    def make(d: Path) -> dict[str, Any]:
        calib_eps = _scored_calibration_episodes(cfg, calib.path)
        splits = [("calibration", e) for e in calib_eps]
        for t in tests:
            splits += [("test", e) for e in load_rollouts(t.path)]
        scorer_args = (cfg, seed, trained, llmd, vmin, inputs, calib_eps)
        episodes = [e for _, e in splits]
        per_episode = list(
            progress_bar(
                _score_episodes(scorer_args, episodes, cfg.baselines.workers),
                total=len(episodes),
                desc=f"scores seed {seed}",
                unit="ep",
            )
        )
        meta = [_episode_meta(split, e) for split, e in splits]
        path = save_scores(d / "scores.safetensors", per_episode, meta)
        grid = inputs["grid"]
        return {"path": str(path), "episodes": len(meta), "grid": grid, "vmin": vmin.as_record()}

    return Scores.from_record(cache.run(f"scores-seed{seed}", inputs, make))


def _score_episodes(
    scorer_args: tuple[Any, ...], episodes: list[Any], workers: int
) -> Iterator[dict[str, torch.Tensor]]:
    """Every score of each episode, in order (the ``k``-th episode's replay seed is
    ``PipelineSeeds.replay(seed, k)`` wherever it runs).

    With ``workers > 1`` the episodes are replayed in that many processes, one torch thread
    each, forked from the collectors' fork server (``worker_context``), for machines with
    many cores (on 2 cores it measured no faster than one process: BaselineSettings.workers).
    The scores are the same, bit for bit.
    """
    if workers == 1 or len(episodes) < 2:
        scorer = _Scorer.load(*scorer_args)
        for k, e in enumerate(episodes):
            yield scorer.scores(k, e)
        return
    from vlafail_rl.data.collectors import worker_context, workers_without_sigint

    workers = min(workers, len(episodes))
    with ProcessPoolExecutor(
        workers,
        mp_context=worker_context(),
        initializer=_init_worker,
        initargs=(scorer_args, os.getpid()),
    ) as pool:
        with workers_without_sigint():  # the first submissions start the workers
            futures = [pool.submit(_score_in_worker, k, e) for k, e in enumerate(episodes)]
        try:
            for fut in futures:
                yield {name: torch.from_numpy(v) for name, v in fut.result().items()}
        finally:
            for fut in futures:
                fut.cancel()


_WORKER_SCORER: _Scorer | None = None


def _init_worker(scorer_args: tuple[Any, ...], parent: int) -> None:
    from vlafail_rl.data.collectors import exit_with_parent

    global _WORKER_SCORER
    torch.set_num_threads(1)
    exit_with_parent(parent)
    _WORKER_SCORER = _Scorer.load(*scorer_args)


def _score_in_worker(k: int, e: Any) -> dict[str, Any]:
    """The ``k``-th episode's scores as numpy arrays (sent back by value, not through
    shared-memory file descriptors)."""
    assert _WORKER_SCORER is not None
    return {name: v.contiguous().numpy() for name, v in _WORKER_SCORER.scores(k, e).items()}


@dataclass
class _Scorer:
    """What scoring one episode under seed ``seed`` reads: the policy, seed ``seed``'s LLMD
    statistics and ``a0*``, the global ablation's, ACC's settings and grid, the replay
    detectors' calibration."""

    cfg: PipelineConfig
    seed: int
    policy: Any
    noise: Any
    stats: Any
    global_stats: Any
    acc: Any
    grid: list[dict[str, Any]]
    fitted: dict[str, Any]

    @classmethod
    def load(
        cls,
        cfg: PipelineConfig,
        seed: int,
        trained: Trained,
        llmd: LLMDFits,
        vmin: AccVmin,
        inputs: dict[str, Any],
        calib_eps: list[Any],
    ) -> _Scorer:
        from vlafail_rl.detectors import LLMDStatistics, calibrate_replay
        from vlafail_rl.policies import load_chunked_policy, noise_from_seed

        policy, _ = load_chunked_policy(trained.checkpoint)
        # seed k scores LLMD under the a0* drawn from noise_seed + k (seed 0: the policy's own)
        noise = None
        if seed:
            noise = noise_from_seed(policy, PipelineSeeds.noise(policy.noise_seed, seed))
        global_stats = None
        if inputs["global"] is not None:
            global_stats = LLMDStatistics.load(llmd.global_fit.path)  # type: ignore[union-attr]
        # the calibrated replay detectors' fits (ACE's cell size) on the successful ones
        b = cfg.baselines
        fitted = calibrate_replay(b.detectors, calib_eps, {"ace_alpha": b.ace_alpha})
        acc = cfg.acc.config(policy.executed, vmin.v_min)
        stats = LLMDStatistics.load(llmd.seed(seed).path)
        return cls(cfg, seed, policy, noise, stats, global_stats, acc, inputs["grid"], fitted)

    def scores(self, k: int, e: Any) -> dict[str, torch.Tensor]:
        """Every score of the ``k``-th scored episode ``e``."""
        from vlafail_rl.data.replay import episode_batch, replay_scores
        from vlafail_rl.detectors import detector_names

        batch = episode_batch(self.policy, e)
        # the live detectors' stored scores (LLMD under seed k's a0* is replayed)
        s = {d: e.steps[d].reshape(-1) for d in detector_names("live") if d in e.steps}
        if self.seed:
            with torch.no_grad():
                noise = self.noise.expand(batch.shape[0], *self.noise.shape)  # per query
                s["llmd"] = self.stats.score(self.policy.llmd_features(batch, noise))
        if self.global_stats is not None:
            with torch.no_grad():
                s["llmd_global"] = self.global_stats.score(self.policy.llmd_features(batch))
            s.update(_acc_variants(self.cfg, e.steps["chunk_ee_pos"], self.acc, self.grid))
        b = self.cfg.baselines
        if b.detectors:
            seed = PipelineSeeds.replay(self.seed, k)
            rs = replay_scores(
                self.policy, e, tuple(b.detectors), b.samples, None, seed, self.fitted
            )
            s.update({name: v.reshape(-1) for name, v in rs.items()})
        return s


def _episode_meta(split: str, e: Any) -> dict[str, Any]:
    from vlafail_rl.data.protocols import first_success

    return {
        "split": split,
        "suite": e.meta.get("suite"),
        "index": e.index,
        "seed": e.seed,
        "success": bool(e.success),
        "length": int(e.steps["chunk"].shape[0]),
        "horizon_queries": int(e.meta["horizon_queries"]),
        "protocol": e.meta.get("protocol", "fixed-horizon"),
        # None: never succeeded; "unknown": collected without per-step success
        "first_success": (first_success(e.steps["success"]) if "success" in e.steps else "unknown"),
    }
