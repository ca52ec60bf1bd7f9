"""The per-task stages of the pipeline, each cached by :class:`StageCache`.

demos -> train -> llmd (one fit per ``a0*`` seed, plus the global ablation) -> calibration
rollouts -> thresholds -> test rollouts per suite (collected live with LLMD, ACC and FAIL)
-> scores per seed (LLMD under each ``a0*`` and the baselines, replayed on the stored
rollouts; ACC ablations) -> evaluate.

Seed ``s`` of the seed-dependent stages uses ``a0*`` drawn from ``noise_seed + s`` (seed 0 is
the checkpoint's own ``a0*``, the one the policy sampled from during collection, so its LLMD
scores are the live ones) and baseline sampling seeded by ``s``. ACC has no randomness: it is
identical across seeds.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from vlafail_rl._io import read_json
from vlafail_rl._progress import progress as progress_bar
from vlafail_rl.pipeline.cache import StageCache, file_digest
from vlafail_rl.pipeline.config import PipelineConfig

if TYPE_CHECKING:
    from vlafail_rl.detectors import ACCConfig

__all__ = ["run_task"]

logger = logging.getLogger(__name__)


def _suites(cfg: PipelineConfig, task: str) -> list[str]:
    from vlafail_rl.envs import list_suites

    return list(cfg.collect.suites) if cfg.collect.suites else list_suites(task, cfg.obs_mode)


def _suite_seed(base: int, suite: str) -> int:
    """The base rollout seed of a test suite: stable whatever other suites are run."""
    from vlafail_rl.pipeline.cache import digest

    return 1000 * base + 100 + int(digest(suite), 16) % 100_000


def _demos_stage(cfg: PipelineConfig, task: str, cache: StageCache) -> dict[str, Any]:
    from vlafail_rl.data.demos import DemoConfig, generate_demos, load_dataset
    from vlafail_rl.envs.registry import image_camera

    if cfg.demo_root is not None:
        path = Path(cfg.demo_root) / task
        _, doc = load_dataset(path)
        have = doc.get("obs_mode", "state")
        if have != cfg.obs_mode or (have == "rgb" and doc.get("image_size") != cfg.image_size):
            size = f" at {doc.get('image_size')}x{doc.get('image_size')}" if have == "rgb" else ""
            want = f" at {cfg.image_size}x{cfg.image_size}" if cfg.obs_mode == "rgb" else ""
            raise ValueError(
                f"{path} holds {have!r} demos{size}, but the run has obs_mode={cfg.obs_mode!r}"
                f"{want}"
            )
        if doc["num_episodes"] < cfg.demos.num:
            raise ValueError(
                f"{path} holds {doc['num_episodes']} demos, fewer than demos={cfg.demos.num}"
            )
        inputs = {"external": str(path), "dataset": file_digest(path / "dataset.json")}
        # the dataset where it is now (its digest is in the key), absolute
        here = {"path": str(path.resolve())}
        return {**cache.run("demos", inputs, lambda d: {**here, **inputs}), **here}

    # rgb demos also record the object's position (a training target of the image encoder),
    # seen through the task's camera
    images = (
        {
            "obs_mode": "rgb",
            "image_size": cfg.image_size,
            "object_pos": True,
            "camera": image_camera(task),
        }
        if cfg.obs_mode == "rgb"
        else {}
    )

    def make(d: Path) -> dict[str, Any]:
        out = generate_demos(
            DemoConfig(
                task=task,
                num=cfg.demos.num,
                out_dir=d / "dataset",
                workers=cfg.demos.workers,
                obs_mode=cfg.obs_mode,
                image_size=cfg.image_size,
            )
        )
        return {"path": str(out), "dataset": file_digest(out / "dataset.json")}

    return cache.run("demos", {"task": task, "num": cfg.demos.num, **images}, make)


def _arch_key(cfg: PipelineConfig) -> str:
    """The architecture a policy of this run depends on, as its cache key holds it.

    The key has always held the dataclass's repr. A state policy has no image encoder, so its
    key leaves out the image fields (added later), and state runs cached before them stay
    cached.
    """
    arch = cfg.train.arch
    if cfg.obs_mode == "rgb":
        return repr(arch)
    image_fields = ("image_pool", "object_head")
    kept = (
        f"{f.name}={getattr(arch, f.name)!r}" for f in fields(arch) if f.name not in image_fields
    )
    return f"{type(arch).__name__}({', '.join(kept)})"


def _train_stage(
    cfg: PipelineConfig, task: str, demos: dict[str, Any], cache: StageCache
) -> dict[str, Any]:
    from vlafail_rl.policies import load_chunked_policy
    from vlafail_rl.training import TrainConfig, train

    if cfg.ckpt_root is not None:
        ckpt = Path(cfg.ckpt_root) / task / "checkpoint"
        # any registered checkpoint format: its own loader says what identifies it
        from vlafail_rl.policies import check_env_inputs

        policy, meta = load_chunked_policy(ckpt)
        check_env_inputs(
            policy, cfg.obs_mode, cfg.image_size if cfg.obs_mode == "rgb" else None, ckpt
        )
        inputs = {"external": str(ckpt), "fingerprint": meta["fingerprint"]}
        summary_path = ckpt.parent / "summary.json"
        summary = read_json(summary_path, "training summary") if summary_path.is_file() else {}
        # the checkpoint where it is now (its fingerprint is in the key), absolute
        here = {"checkpoint": str(ckpt.resolve())}
        result = {
            **here,
            "fingerprint": inputs["fingerprint"],
            "id_success": summary.get("id_success"),
            "train_seconds": summary.get("train_seconds"),
        }
        return {**cache.run("train", inputs, lambda d: result), **here}
    inputs = {
        "task": task,
        "demos": demos["key"],
        "steps": cfg.train.steps,
        "batch_size": cfg.train.batch_size,
        "lr": cfg.train.lr,
        "arch": _arch_key(cfg),
        "eval_episodes": cfg.train.eval_episodes,
        "seed": cfg.seed,
    }
    if cfg.obs_mode == "rgb":  # state policies have no encoder stage (their keys stay)
        inputs["encoder_steps"] = cfg.train.encoder_steps

    def make(d: Path) -> dict[str, Any]:
        from vlafail_rl.pipeline.config import preset_of
        from vlafail_rl.report.dashboard import run_labels

        # the W&B group of every run of run_dir
        labels = run_labels(cfg.run_dir, cfg.tasks, {"preset": preset_of(cfg.run_dir)})
        summary = train(
            TrainConfig(
                task=task,
                data=Path(demos["path"]),
                out=d,
                steps=cfg.train.steps,
                batch_size=cfg.train.batch_size,
                lr=cfg.train.lr,
                arch=cfg.train.arch,
                encoder_steps=cfg.train.encoder_steps,
                eval_episodes=cfg.train.eval_episodes,
                seed=cfg.seed,
                wandb=cfg.wandb_mode != "disabled",
                wandb_mode=cfg.wandb_mode,
                wandb_group=labels.group,
                wandb_name=labels.name("train", task),
                wandb_tags=labels.tags,
            )
        )
        return {k: summary[k] for k in ("checkpoint", "fingerprint", "id_success", "train_seconds")}

    return cache.run("train", inputs, make)


def _llmd_stage(
    cfg: PipelineConfig,
    demos: dict[str, Any],
    trained: dict[str, Any],
    cache: StageCache,
) -> dict[str, Any]:
    """One cached fit per ``a0*`` seed (``llmd-seed<k>``) and the global ablation."""
    from vlafail_rl.data.demos import load_dataset
    from vlafail_rl.policies import load_chunked_policy
    from vlafail_rl.training import fit_llmd

    def fit(offset: int, token_wise: bool):
        def make(d: Path) -> dict[str, Any]:
            policy, meta = load_chunked_policy(trained["checkpoint"])
            data, _ = load_dataset(demos["path"])
            obs = torch.as_tensor(data["obs"]).reshape(-1, data["obs"].shape[-1])
            pixels = None
            if "pixels" in policy.in_keys:  # an image policy: the demos' images too
                pix = torch.as_tensor(data["pixels"])
                pixels = pix.reshape(-1, *pix.shape[2:])
            if offset and policy.noise_seed is None:
                raise ValueError(
                    f"seeds={cfg.seeds} repeats LLMD under other prior-noise seeds, which needs "
                    "the policy's noise_seed (an int); this policy has none: use --seeds 1"
                )
            seed = None if policy.noise_seed is None else policy.noise_seed + offset
            stats = fit_llmd(
                policy,
                obs,
                meta["fingerprint"],
                cfg.llmd.lam,
                token_wise,
                progress=True,
                pixels=pixels,
                noise_seed=seed,
            )
            path = stats.save(d / "llmd_stats.safetensors")
            return {"path": str(path), "num_samples": int(obs.shape[0])}

        return make

    base = {"train": trained["key"], "demos": demos["key"], "lam": cfg.llmd.lam}
    out = {
        f"seed{s}": cache.run(
            f"llmd-seed{s}", {**base, "noise_offset": s, "token_wise": True}, fit(s, True)
        )
        for s in range(cfg.seeds)
    }
    if cfg.ablations:
        out["global"] = cache.run(
            "llmd-global", {**base, "noise_offset": 0, "token_wise": False}, fit(0, False)
        )
    return out


def _vmin_stage(
    cfg: PipelineConfig, demos: dict[str, Any], trained: dict[str, Any], cache: StageCache
) -> dict[str, Any]:
    """ACC's ``v_min`` of every setting that names the demonstration rule: computed once per
    task from the training demonstrations only (cached, recorded with the rule's name)."""
    if not cfg.acc.needs_demos_rule():
        return {"rule": "fixed", "v_min": None}
    inputs = {"demos": demos["key"], "train": trained["key"], "rule": "median-moving-span"}

    def make(d: Path) -> dict[str, Any]:
        from vlafail_rl.data.demos import vmin_from_dataset
        from vlafail_rl.policies import load_chunked_policy

        policy, _ = load_chunked_policy(trained["checkpoint"])
        value = vmin_from_dataset(demos["path"], policy.chunk_length, policy.executed)
        logger.info("ACC v_min from the demonstrations: %.4g m", value)
        return {"rule": "demos: median span of the moving overlap windows", "v_min": value}

    return cache.run("acc-vmin", inputs, make)


def _collect_stage(
    cfg: PipelineConfig,
    task: str,
    name: str,
    suite: str,
    episodes: int,
    base_seed: int,
    trained: dict[str, Any],
    llmd: dict[str, Any],
    vmin: dict[str, Any],
    cache: StageCache,
    thresholds: dict[str, Any] | None = None,
    executed: int | None = None,
) -> dict[str, Any]:
    from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts

    v_min = cfg.acc.metres(cfg.acc.v_min, vmin["v_min"])
    inputs = {
        "task": task,
        "suite": suite,
        "episodes": episodes,
        "base_seed": base_seed,
        "train": trained["key"],
        "stats": llmd["seed0"]["key"],
        "thresholds": None if thresholds is None else thresholds["key"],
        "v_min": v_min,
        "ema": cfg.acc.ema,
        "start": cfg.acc.start,
        **({} if executed is None else {"executed": executed}),
    }

    def make(d: Path) -> dict[str, Any]:
        from vlafail_rl.policies import load_chunked_policy

        r = load_chunked_policy(trained["checkpoint"])[0].executed if executed is None else executed
        collect_rollouts(
            CollectConfig(
                ckpt=Path(trained["checkpoint"]),
                stats=Path(llmd["seed0"]["path"]),
                task=task,
                suite=suite,
                episodes=episodes,
                out=d,
                workers=cfg.collect.workers,
                seed=base_seed,
                thresholds=None if thresholds is None else Path(thresholds["path"]),
                acc=cfg.acc.config(r, vmin["v_min"]),
                obs_mode=cfg.obs_mode,
                image_size=cfg.image_size if cfg.obs_mode == "rgb" else None,
                executed=executed,
            )
        )
        return {"path": str(d), "suite": suite}

    return cache.run(name, inputs, make)


def _calibration_episodes(cfg: PipelineConfig, path: str | Path) -> list[Any]:
    from vlafail_rl.data.rollouts import load_rollouts

    good = [e for e in load_rollouts(path) if e.success]
    return good[: max(cfg.calibration.sizes)]


def _thresholds_stage(
    cfg: PipelineConfig, calib: dict[str, Any], cache: StageCache
) -> dict[str, Any]:
    """Cached: conformal thresholds of every live detector at ``calibration.cp_alpha``.

    Raises:
        RuntimeError: if the successful calibration episodes are too few for a finite
            threshold at that level (FAIL would never alarm), giving how many were found and
            how many are needed.
    """
    from vlafail_rl.calibration import min_calibration_size
    from vlafail_rl.data.rollouts import calibrate_rollouts

    inputs = {
        "calibration": calib["key"],
        "alpha": cfg.calibration.cp_alpha,
        "n": max(cfg.calibration.sizes),
    }

    def make(d: Path) -> dict[str, Any]:
        good = _calibration_episodes(cfg, calib["path"])
        need = min_calibration_size(cfg.calibration.cp_alpha)
        if len(good) < need:
            why = (
                "the policy never succeeds in distribution (train longer?)"
                if not good
                else "with fewer, the thresholds are infinite and FAIL never alarms"
            )
            raise RuntimeError(
                f"{len(good)} successful calibration rollouts in {calib['path']} (of "
                f"collect.calibration_rollouts={cfg.collect.calibration_rollouts}); conformal "
                f"thresholds at cp_alpha={cfg.calibration.cp_alpha} need at least {need}: {why}. "
                "Raise collect.calibration_rollouts (or calibration.cp_alpha)"
            )
        # every live detector, bound to the checkpoint, LLMD statistics and ACC settings
        ts = calibrate_rollouts(good, cfg.calibration.cp_alpha, source=calib["path"])
        path = ts.save(d / "thresholds.json")
        return {"path": str(path), "num_calibration": len(good)}

    return cache.run("thresholds", inputs, make)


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


def acc_grid(cfg: PipelineConfig, vmin: dict[str, Any]) -> list[dict[str, Any]]:
    """The ACC ablation grid: every ``acc.ablation_v_min`` x ``acc.ablation_ema`` x start,
    each with the name its scores are stored under."""
    from vlafail_rl.data.config import ACC_STARTS
    from vlafail_rl.pipeline.config import VMIN_RULE

    grid = []
    for v in cfg.acc.ablation_v_min:
        label = "demos" if v == VMIN_RULE else f"{float(v):g}"
        for a in cfg.acc.ablation_ema:
            for start in ACC_STARTS:
                grid.append(
                    {
                        "name": f"accgrid:v={label};ema={a:g};start={start}",
                        "v_min_label": label,
                        "v_min": cfg.acc.metres(v, vmin["v_min"]),
                        "ema": float(a),
                        "start": start,
                    }
                )
    return grid


def _acc_variants(
    cfg: PipelineConfig, chunk_ee_pos: torch.Tensor, acc: ACCConfig, grid: list[dict[str, Any]]
) -> dict:
    """ACC's ablations of one episode around the run's settings ``acc``: without velocity
    normalisation (the EMA starting at zero), at each smaller overlap of ``acc.overlaps``,
    and at every setting of the ``grid``."""
    from dataclasses import replace

    from vlafail_rl.detectors import ACCConfig

    pos = chunk_ee_pos.double()
    horizon = pos.shape[-2]
    variants = {"acc_novnorm": ACCConfig(acc.executed, ema=acc.ema, velocity_norm=False)}
    for o in sorted(set(cfg.acc.overlaps)):
        if o < horizon - acc.executed:
            variants[f"acc_O{o}"] = replace(acc, overlap=o)
    for g in grid:
        variants[g["name"]] = replace(acc, v_min=g["v_min"], ema=g["ema"], start=g["start"])
    return {name: _acc_of(pos, c) for name, c in variants.items()}


def _acc_of(pos: torch.Tensor, c: ACCConfig) -> torch.Tensor:
    from vlafail_rl.detectors import acc_scores

    return acc_scores(pos, c.executed, c.overlap, c.v_min, c.ema, c.velocity_norm, c.start)


def _scores_stage(
    cfg: PipelineConfig,
    seed: int,
    trained: dict[str, Any],
    llmd: dict[str, Any],
    calib: dict[str, Any],
    tests: list[dict[str, Any]],
    vmin: dict[str, Any],
    cache: StageCache,
) -> dict[str, Any]:
    from vlafail_rl.data.protocols import first_success
    from vlafail_rl.data.replay import episode_batch, replay_scores
    from vlafail_rl.data.rollouts import load_rollouts
    from vlafail_rl.data.scores import save_scores
    from vlafail_rl.detectors import LLMDStatistics, calibrate_replay, detector_names
    from vlafail_rl.policies import load_chunked_policy, noise_from_seed

    inputs = {
        "seed": seed,
        "calibration": calib["key"],
        "n_calibration": max(cfg.calibration.sizes),
        "tests": [t["key"] for t in tests],
        "llmd": llmd[f"seed{seed}"]["key"],
        "global": llmd["global"]["key"] if cfg.ablations and seed == 0 else None,
        "baselines": list(cfg.baselines.detectors),
        "samples": cfg.baselines.samples,
        "ace_alpha": cfg.baselines.ace_alpha,
        "overlaps": list(cfg.acc.overlaps),
        "v_min": cfg.acc.metres(cfg.acc.v_min, vmin["v_min"]),
        "ema": cfg.acc.ema,
        "start": cfg.acc.start,
        "grid": acc_grid(cfg, vmin) if cfg.ablations and seed == 0 else [],
        "protocols": "both",
    }

    def make(d: Path) -> dict[str, Any]:
        policy, _ = load_chunked_policy(trained["checkpoint"])
        # seed k scores LLMD under the a0* drawn from noise_seed + k (seed 0: the policy's own)
        noise = noise_from_seed(policy, policy.noise_seed + seed) if seed else None
        stats = LLMDStatistics.load(llmd[f"seed{seed}"]["path"])
        global_stats = (
            LLMDStatistics.load(llmd["global"]["path"]) if inputs["global"] is not None else None
        )
        calib_eps = _scored_calibration_episodes(cfg, calib["path"])
        splits = [("calibration", e) for e in calib_eps]
        for t in tests:
            splits += [("test", e) for e in load_rollouts(t["path"])]
        # the calibrated replay detectors' fits (ACE's cell size) on the successful ones
        fitted = calibrate_replay(
            cfg.baselines.detectors, calib_eps, {"ace_alpha": cfg.baselines.ace_alpha}
        )
        per_episode: list[dict[str, torch.Tensor]] = []
        meta: list[dict[str, Any]] = []
        r = policy.executed
        acc = cfg.acc.config(r, vmin["v_min"])
        live = detector_names("live")
        for k, (split, e) in enumerate(progress_bar(splits, desc=f"scores seed {seed}", unit="ep")):
            batch = episode_batch(policy, e)
            # the live detectors' stored scores (LLMD under seed k's a0* is replayed)
            s = {d: e.steps[d].reshape(-1) for d in live if d in e.steps}
            if seed:
                with torch.no_grad():
                    s["llmd"] = stats.score(policy.llmd_features(batch, noise))
            if global_stats is not None:
                with torch.no_grad():
                    s["llmd_global"] = global_stats.score(policy.llmd_features(batch))
                s.update(_acc_variants(cfg, e.steps["chunk_ee_pos"], acc, inputs["grid"]))
            if cfg.baselines.detectors:
                rs = replay_scores(
                    policy,
                    e,
                    tuple(cfg.baselines.detectors),
                    cfg.baselines.samples,
                    None,
                    1_000_003 * seed + k,
                    fitted,
                )
                s.update({name: v.reshape(-1) for name, v in rs.items()})
            per_episode.append(s)
            meta.append(
                {
                    "split": split,
                    "suite": e.meta.get("suite"),
                    "index": e.index,
                    "seed": e.seed,
                    "success": bool(e.success),
                    "length": int(e.steps["chunk"].shape[0]),
                    "horizon_queries": int(e.meta["horizon_queries"]),
                    "protocol": e.meta.get("protocol", "fixed-horizon"),
                    # None: never succeeded; "unknown": collected without per-step success
                    "first_success": (
                        first_success(e.steps["success"]) if "success" in e.steps else "unknown"
                    ),
                }
            )
        path = save_scores(d / "scores.safetensors", per_episode, meta)
        return {"path": str(path), "episodes": len(meta), "grid": inputs["grid"], "vmin": vmin}

    return cache.run(f"scores-seed{seed}", inputs, make)


def run_task(cfg: PipelineConfig, task: str) -> dict[str, Any]:
    """Runs (or skips, when cached) every stage of one task; returns their results."""
    from vlafail_rl.pipeline.evaluation import evaluate_stage

    cache = StageCache(cfg.run_dir / task)
    demos = _demos_stage(cfg, task, cache)
    trained = _train_stage(cfg, task, demos, cache)
    llmd = _llmd_stage(cfg, demos, trained, cache)
    vmin = _vmin_stage(cfg, demos, trained, cache)
    rollouts = _Rollouts(cfg, task, trained, llmd, vmin, cache)
    calib = rollouts.calibration()
    thresholds = _thresholds_stage(cfg, calib, cache)
    tests = rollouts.tests(thresholds)
    scores = [
        _scores_stage(cfg, s, trained, llmd, calib, tests, vmin, cache) for s in range(cfg.seeds)
    ]
    metrics = evaluate_stage(cfg, task, scores, cache)
    executed = _executed_ablation(cfg, task, rollouts, cache)
    return {
        "task": task,
        "train": trained,
        "thresholds": thresholds,
        "acc_vmin": vmin,
        "llmd": llmd,
        "tests": tests,
        "scores": scores,
        "metrics": metrics,
        "executed_ablation": executed,
        "events": list(cache.events),
    }


@dataclass
class _Rollouts:
    """A task's collection stages: the ID calibration rollouts and the test rollouts of every
    suite (their seeds fixed by the run's seed), at the policy's R or another one (stage names
    suffixed ``-R<r>``)."""

    cfg: PipelineConfig
    task: str
    trained: dict[str, Any]
    llmd: dict[str, Any]
    vmin: dict[str, Any]
    cache: StageCache

    def _stage(self, name: str, suite: str, episodes: int, seed: int, **kw: Any) -> dict:
        r = kw.get("executed")
        return _collect_stage(
            self.cfg, self.task, name if r is None else f"{name}-R{r}", suite, episodes, seed,
            self.trained, self.llmd, self.vmin, self.cache, **kw,
        )  # fmt: skip

    def calibration(self, executed: int | None = None) -> dict[str, Any]:
        c = self.cfg
        return self._stage(
            "rollouts-calibration", "id", c.collect.calibration_rollouts, 1000 * c.seed + 1,
            executed=executed,
        )  # fmt: skip

    def tests(
        self, thresholds: dict[str, Any] | None = None, executed: int | None = None
    ) -> list[dict[str, Any]]:
        c = self.cfg
        return [
            self._stage(
                f"rollouts-test-{suite}",
                suite,
                c.collect.test_episodes,
                _suite_seed(c.seed, suite),
                thresholds=thresholds,
                executed=executed,
            )
            for suite in _suites(c, self.task)
        ]


def _executed_ablation(
    cfg: PipelineConfig, task: str, rollouts: _Rollouts, cache: StageCache
) -> dict[str, Any]:
    """For each R in ``collect.ablation_executed``: the same checkpoint executing R actions
    per query (a longer or shorter overlap H - R), its own calibration and test rollouts
    (same seeds as the main ones) and the live detectors' metrics under both protocols
    (cached ``ablation-R<r>``)."""
    from vlafail_rl.pipeline.evaluation import evaluate_executed

    out: dict[str, Any] = {}
    for r in cfg.collect.ablation_executed:
        calib = rollouts.calibration(executed=r)
        tests = rollouts.tests(executed=r)
        out[str(r)] = evaluate_executed(cfg, task, r, calib, tests, cache)
    return out
