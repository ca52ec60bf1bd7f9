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
    base = {"train": trained.key, "demos": demos.key, "lam": cfg.llmd.lam}

    def run(name: str, offset: int, token_wise: bool) -> LLMDFit:
        inputs = {**base, "noise_offset": offset, "token_wise": token_wise}
        make = _fit(cfg, demos, trained, offset, token_wise)
        return LLMDFit.from_record(cache.run(name, inputs, make))

    seeds = tuple(run(f"llmd-seed{s}", s, True) for s in range(cfg.seeds))
    return LLMDFits(seeds, run("llmd-global", 0, False) if cfg.ablations else None)


def _fit(
    cfg: PipelineConfig, demos: Demos, trained: Trained, offset: int, token_wise: bool
) -> Callable[[Path], dict[str, Any]]:
    def make(d: Path) -> dict[str, Any]:
        import torch

        from vlafail_rl.data.demos import load_dataset
        from vlafail_rl.policies import load_chunked_policy
        from vlafail_rl.training import fit_llmd

        policy, meta = load_chunked_policy(trained.checkpoint)
        data, _ = load_dataset(demos.path)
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
