"""Stage ``scores-seed<k>``: :func:`_scores_stage` (every detector's scores of the stored
calibration and test rollouts under seed ``k``: the live ones as stored, LLMD under seed
``k``'s ``a0*``, the baselines replayed, ACC's ablations)."""

from __future__ import annotations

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
        job = _ScoringJob(cfg, seed, trained, llmd, vmin, inputs)
        per_episode = _score_episodes(job, calib_eps, [e for _, e in splits])
        meta = [_episode_meta(split, e) for split, e in splits]
        path = save_scores(d / "scores.safetensors", per_episode, meta)
        grid = inputs["grid"]
        return {"path": str(path), "episodes": len(meta), "grid": grid, "vmin": vmin.as_record()}

    return Scores.from_record(cache.run(f"scores-seed{seed}", inputs, make))


@dataclass(frozen=True)
class _ScoringJob:
    """What a scores stage's scorer is built from (sent as is to the replay workers)."""

    cfg: PipelineConfig
    seed: int
    trained: Trained
    llmd: LLMDFits
    vmin: AccVmin
    inputs: dict[str, Any]

    def scorer(self, calib_eps: list[Any]) -> _Scorer:
        return _Scorer.load(
            self.cfg, self.seed, self.trained, self.llmd, self.vmin, self.inputs, calib_eps
        )


def _score_episodes(
    job: _ScoringJob, calib_eps: list[Any], episodes: list[Any]
) -> list[dict[str, torch.Tensor]]:
    """Every score of ``episodes`` (the ``k``-th replayed from seed ``k``'s stream), in
    order: in this process, or over ``baselines.workers`` processes of one torch thread
    each, which replay what they are sent and return the scores (the same values)."""
    import os

    desc = f"scores seed {job.seed}"
    # more processes than cores only slow the replay down (the scores are the same)
    w = min(job.cfg.baselines.workers, len(episodes), os.cpu_count() or 1)
    if w <= 1 or not job.cfg.baselines.detectors:
        scorer = job.scorer(calib_eps)
        return [
            scorer.scores(k, e) for k, e in enumerate(progress_bar(episodes, desc=desc, unit="ep"))
        ]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from vlafail_rl._numerics import _flushing
    from vlafail_rl.data.collectors import workers_without_sigint
    from vlafail_rl.detectors import detectors

    # the workers get the registered replay detectors (a plugin's too) and this process's
    # denormal setting, and read the episodes from their files themselves
    init = (job, [e.path for e in calib_eps], detectors("replay"), _flushing())
    out: list[dict[str, torch.Tensor] | None] = [None] * len(episodes)
    bar = progress_bar(total=len(episodes), desc=desc, unit="ep")
    pool = ProcessPoolExecutor(w, mp.get_context("spawn"), _start_worker, init)
    try:
        with workers_without_sigint():  # Ctrl-C reaches this process only
            futures = {pool.submit(_score_in_worker, k, e.path): k for k, e in enumerate(episodes)}
        for future in as_completed(futures):
            out[futures[future]] = future.result()
            bar.update(1)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
    return out  # type: ignore[return-value]


_WORKER_SCORER: _Scorer | None = None


def _start_worker(
    job: _ScoringJob, calib_paths: list[Path], replay: list[Any], flush: bool
) -> None:
    """A replay worker's start: one torch thread, denormals flushed where the driver
    flushes them, the driver's replay detectors registered, its scorer built."""
    global _WORKER_SCORER
    from vlafail_rl._numerics import flush_denormals_in_process
    from vlafail_rl.data.rollouts import load_episode
    from vlafail_rl.detectors import detector_names, register_detector

    torch.set_num_threads(1)
    if flush:
        flush_denormals_in_process()
    known = set(detector_names())
    for d in replay:
        if d.name not in known:
            register_detector(d)
    _WORKER_SCORER = job.scorer([load_episode(p) for p in calib_paths])


def _score_in_worker(k: int, path: Path) -> dict[str, torch.Tensor]:
    from vlafail_rl.data.rollouts import load_episode

    assert _WORKER_SCORER is not None, "the worker's initializer did not run"
    return _WORKER_SCORER.scores(k, load_episode(path))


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
                s["llmd"] = self.stats.score(self.policy.llmd_features(batch, self.noise))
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
