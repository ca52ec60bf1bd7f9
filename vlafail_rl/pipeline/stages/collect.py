"""Stages ``rollouts-calibration`` and ``rollouts-test-<suite>`` (``-R<r>`` for another R):
:func:`_collect_stages`, run for a task's suites by :class:`_Rollouts` (the test suites'
stages collected together, through one set of workers)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from vlafail_rl._seeds import PipelineSeeds
from vlafail_rl.envs.obs_modes import has_images
from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import PipelineConfig
from vlafail_rl.pipeline.stages.results import AccVmin, Collection, LLMDFits, Thresholds, Trained

__all__ = ["_Rollouts", "_collect_stage", "_collect_stages", "_suites"]


def _suites(cfg: PipelineConfig, task: str, language: bool = False) -> list[str]:
    """The test suites of ``task``: ``collect.suites``, or every suite of the task (of
    ``collect.families`` if given, ``id`` always; the language suites too where the policy
    reads an instruction, ``language``)."""
    from vlafail_rl.envs import SUITES, list_suites

    if cfg.collect.suites:
        return list(cfg.collect.suites)
    families = set(cfg.collect.families)
    return [
        s
        for s in list_suites(task, cfg.obs_mode, language=language)
        if not families
        or SUITES[s].is_id
        or SUITES[s].family in families
        or SUITES[s].language is not None
    ]


def _reads_instructions(trained: Trained) -> bool:
    """Whether the trained policy is instruction-conditioned (its env carries an
    instruction, so the language suites apply)."""
    from vlafail_rl.policies import load_chunked_policy
    from vlafail_rl.policies.interface import conditioning_of

    policy, _ = load_chunked_policy(trained.checkpoint)
    return conditioning_of(policy) is not None


@dataclass(frozen=True)
class _Collect:
    """One collection stage's own settings: its name, suite, size and base seed."""

    name: str
    suite: str
    episodes: int
    base_seed: int
    thresholds: Thresholds | None = None
    executed: int | None = None


def _collect_inputs(
    cfg: PipelineConfig, task: str, what: _Collect, trained: Trained, llmd: LLMDFits, vmin: AccVmin
) -> dict[str, Any]:
    """A collection stage's cache inputs."""
    return {
        "task": task,
        "suite": what.suite,
        "episodes": what.episodes,
        "base_seed": what.base_seed,
        "train": trained.key,
        "stats": llmd.seed(0).key,
        "thresholds": None if what.thresholds is None else what.thresholds.key,
        "v_min": cfg.acc.metres(cfg.acc.v_min, vmin.v_min),
        "ema": cfg.acc.ema,
        "start": cfg.acc.start,
        **({} if what.executed is None else {"executed": what.executed}),
        # fixed (the default) adds nothing, so the keys of runs from before the setting stay
        **({} if cfg.collect.noise == "fixed" else {"noise": cfg.collect.noise}),
    }


def _collect_stages(
    cfg: PipelineConfig,
    task: str,
    whats: list[_Collect],
    trained: Trained,
    llmd: LLMDFits,
    vmin: AccVmin,
    cache: StageCache,
) -> list[Collection]:
    """Cached: each ``what.episodes`` scored rollouts of ``what.suite``, with ACC's settings
    of the run (its ``"demos"`` v_min resolved) at R = ``what.executed`` (None: the
    policy's). The stages to (re)compute are collected together, through one set of workers
    (:func:`~vlafail_rl.data.rollouts.collect_suites`); each keeps its own folder and key."""
    stages = [(w.name, _collect_inputs(cfg, task, w, trained, llmd, vmin)) for w in whats]
    by_dir = {cache.stage_dir(w.name): w for w in whats}

    def make(dirs: list[Path]) -> list[dict[str, Any]]:
        from vlafail_rl.data.rollouts import CollectConfig, collect_suites
        from vlafail_rl.policies import load_chunked_policy

        chosen = [by_dir[d] for d in dirs]
        r = chosen[0].executed
        if r is None:  # the policy's own R: ACC's settings are resolved at it
            r = load_chunked_policy(trained.checkpoint)[0].executed
        configs = [
            CollectConfig(
                ckpt=Path(trained.checkpoint),
                stats=Path(llmd.seed(0).path),
                task=task,
                suite=what.suite,
                episodes=what.episodes,
                out=d,
                workers=cfg.collect.workers,
                seed=what.base_seed,
                thresholds=None if what.thresholds is None else Path(what.thresholds.path),
                acc=cfg.acc.config(r, vmin.v_min),
                obs_mode=cfg.obs_mode,
                image_size=cfg.image_size if has_images(cfg.obs_mode) else None,
                executed=what.executed,
                noise=cfg.collect.noise,
            )
            for what, d in zip(chosen, dirs, strict=True)
        ]
        collect_suites(configs)
        return [{"path": str(d), "suite": w.suite} for w, d in zip(chosen, dirs, strict=True)]

    records = cache.run_together(stages, make, weights=[w.episodes for w in whats])
    return [Collection.from_record(r) for r in records]


def _collect_stage(
    cfg: PipelineConfig,
    task: str,
    what: _Collect,
    trained: Trained,
    llmd: LLMDFits,
    vmin: AccVmin,
    cache: StageCache,
) -> Collection:
    """Cached: one collection stage (:func:`_collect_stages` of one)."""
    return _collect_stages(cfg, task, [what], trained, llmd, vmin, cache)[0]


@dataclass
class _Rollouts:
    """A task's collection stages: the ID calibration rollouts and the test rollouts of every
    suite (their seeds fixed by the run's seed), at the policy's R or another one (stage names
    suffixed ``-R<r>``)."""

    cfg: PipelineConfig
    task: str
    trained: Trained
    llmd: LLMDFits
    vmin: AccVmin
    cache: StageCache

    def _named(self, what: _Collect) -> _Collect:
        if what.executed is not None:
            what = replace(what, name=f"{what.name}-R{what.executed}")
        return what

    def calibration(self, executed: int | None = None) -> Collection:
        c = self.cfg
        seed = PipelineSeeds(c.seed).calibration()
        episodes = c.collect.calibration_rollouts
        what = _Collect("rollouts-calibration", "id", episodes, seed, None, executed)
        return _collect_stage(
            c, self.task, self._named(what), self.trained, self.llmd, self.vmin, self.cache
        )

    def tests(
        self, thresholds: Thresholds | None = None, executed: int | None = None
    ) -> list[Collection]:
        """The test suites' stages, those to (re)compute collected together."""
        c = self.cfg
        seeds = PipelineSeeds(c.seed)
        whats = [
            self._named(
                _Collect(
                    f"rollouts-test-{suite}",
                    suite,
                    c.collect.test_episodes,
                    seeds.suite(suite),
                    thresholds,
                    executed,
                )
            )
            for suite in self._test_suites()
        ]
        return _collect_stages(c, self.task, whats, self.trained, self.llmd, self.vmin, self.cache)

    def _test_suites(self) -> list[str]:
        if self.cfg.collect.suites:  # named: no need to look at the policy
            return list(self.cfg.collect.suites)
        return _suites(self.cfg, self.task, _reads_instructions(self.trained))
