"""Stages ``llmd-seed<k>`` and ``llmd-global``: :func:`_llmd_stage` (one LLMD fit per ``a0*``
seed, and the global ablation)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from vlafail_rl._seeds import PipelineSeeds
from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import PipelineConfig
from vlafail_rl.pipeline.stages.results import Demos, LLMDFit, LLMDFits, Trained

__all__ = ["_llmd_stage"]


def _llmd_stage(cfg: PipelineConfig, demos: Demos, trained: Trained, cache: StageCache) -> LLMDFits:
    """One cached fit per ``a0*`` seed (``llmd-seed<k>``) and the global ablation."""
    base: dict[str, Any] = {"train": trained.key, "demos": demos.key, "lam": cfg.llmd.lam}
    tasks = _fit_tasks(cfg, demos, trained)
    if tasks is not None:  # an instruction-conditioned policy (single-task keys stay)
        base.update(scope=cfg.llmd.scope, fit_demos=_demo_digests(cfg, demos, tasks))

    def run(name: str, offset: int, token_wise: bool) -> LLMDFit:
        inputs = {**base, "noise_offset": offset, "token_wise": token_wise}
        make = _fit(cfg, demos, trained, offset, token_wise, tasks)
        if tasks is not None and len(tasks) > 1:
            make = _shared(cfg, trained, tasks, name, inputs, make, cache)
        return LLMDFit.from_record(cache.run(name, inputs, make))

    seeds = tuple(run(f"llmd-seed{s}", s, True) for s in range(cfg.seeds))
    return LLMDFits(seeds, run("llmd-global", 0, False) if cfg.ablations else None)


SHARED_FOLDER = "multitask-llmd"
"""The run folder's subfolder of the fits every task of a multi-task policy shares."""


def _shared(
    cfg: PipelineConfig,
    trained: Trained,
    tasks: list[str],
    name: str,
    inputs: dict[str, Any],
    make: Callable[[Path], dict[str, Any]],
    cache: StageCache,
) -> Callable[[Path], dict[str, Any]]:
    """A fit over all of a multi-task policy's tasks is the same for each of them: it runs
    once, cached under ``<run_dir>/multitask-llmd/<name>`` by what it depends on (the
    checkpoint's fingerprint, the demos' digests, the settings), and each task's stage copies
    its statistics file."""

    def copy(d: Path) -> dict[str, Any]:
        import shutil

        from vlafail_rl.pipeline.cache import StageCache as Cache

        shared_inputs = {k: v for k, v in inputs.items() if k not in ("train", "demos")} | {
            "fingerprint": trained.fingerprint,
            "tasks": sorted(tasks),
        }
        shared = Cache(Path(cfg.run_dir) / SHARED_FOLDER, hook=cache.hook)
        record = shared.run(name, shared_inputs, make)
        path = Path(shutil.copy2(record["path"], d / "llmd_stats.safetensors"))
        return {"path": str(path), "num_samples": record["num_samples"], "shared": record["key"]}

    return copy


def _fit_tasks(cfg: PipelineConfig, demos: Demos, trained: Trained) -> list[str] | None:
    """The tasks whose demos an instruction-conditioned policy's LLMD fit reads (None: a
    policy without instructions, fitted on the run's demos as they are)."""
    from vlafail_rl.policies import load_chunked_policy
    from vlafail_rl.policies.interface import conditioning_of

    policy, meta = load_chunked_policy(trained.checkpoint)
    if conditioning_of(policy) is None:
        return None
    task = _demo_task(demos)
    if cfg.llmd.scope == "task":
        return [task]
    tasks = list(meta.get("tasks") or [task])
    if len(tasks) > 1 and cfg.demo_root is None:
        raise ValueError(
            f"llmd.scope='all' fits a multi-task policy's LLMD on the demos of its tasks "
            f"({', '.join(tasks)}): pass --demo-root holding a folder per task, or use "
            "--llmd.scope task"
        )
    return tasks


def _demo_task(demos: Demos) -> str:
    from vlafail_rl._io import read_json

    return str(read_json(Path(demos.path) / "dataset.json", "dataset file")["task"])


def _demo_paths(cfg: PipelineConfig, demos: Demos, tasks: list[str]) -> dict[str, Path]:
    own = _demo_task(demos)
    return {
        t: Path(demos.path) if t == own else Path(cfg.demo_root) / t  # type: ignore[arg-type]
        for t in tasks
    }


def _demo_digests(cfg: PipelineConfig, demos: Demos, tasks: list[str]) -> dict[str, str]:
    from vlafail_rl.pipeline.cache import file_digest

    paths = _demo_paths(cfg, demos, tasks)
    return {t: file_digest(p / "dataset.json") for t, p in paths.items()}


def _fit_obs(
    cfg: PipelineConfig, demos: Demos, policy: Any, tasks: list[str] | None
) -> tuple[Any, Any]:
    """The fit's observations ``[N, O]`` (and images ``[N, S, S, 3]`` for an image policy)."""
    import torch

    from vlafail_rl.data.demos import load_dataset

    def images(data: Any) -> Any:  # an image policy: the demos' images too
        if "pixels" not in policy.in_keys:
            return None
        pix = torch.as_tensor(data["pixels"])
        return pix.reshape(-1, *pix.shape[2:])

    if tasks is None:
        data, _ = load_dataset(demos.path)
        return torch.as_tensor(data["obs"]).reshape(-1, data["obs"].shape[-1]), images(data)
    from vlafail_rl.policies.interface import conditioning_of
    from vlafail_rl.training.multitask import conditioned_demo_obs

    cond = conditioning_of(policy)
    parts, pixels = [], []
    for t, path in _demo_paths(cfg, demos, tasks).items():
        data, _ = load_dataset(path)
        obs = torch.as_tensor(data["obs"]).reshape(-1, data["obs"].shape[-1]).float()
        parts.append(conditioned_demo_obs(t, obs, cond))
        pixels.append(images(data))
    return torch.cat(parts), None if pixels[0] is None else torch.cat(pixels)


def _fit(
    cfg: PipelineConfig,
    demos: Demos,
    trained: Trained,
    offset: int,
    token_wise: bool,
    tasks: list[str] | None = None,
) -> Callable[[Path], dict[str, Any]]:
    def make(d: Path) -> dict[str, Any]:
        from vlafail_rl.policies import load_chunked_policy
        from vlafail_rl.training import fit_llmd

        policy, meta = load_chunked_policy(trained.checkpoint)
        obs, pixels = _fit_obs(cfg, demos, policy, tasks)
        if offset and policy.noise_seed is None:
            raise ValueError(
                f"seeds={cfg.seeds} repeats LLMD under other prior-noise seeds, which needs "
                "the policy's noise_seed (an int); this policy has none: use --seeds 1"
            )
        stats = fit_llmd(
            policy,
            obs,
            meta["fingerprint"],
            cfg.llmd.lam,
            token_wise,
            progress=True,
            pixels=pixels,
            noise_seed=PipelineSeeds.noise(policy.noise_seed, offset),
        )
        path = stats.save(d / "llmd_stats.safetensors")
        return {"path": str(path), "num_samples": int(obs.shape[0])}

    return make
