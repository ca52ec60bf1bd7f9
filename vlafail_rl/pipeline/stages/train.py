"""Stage ``train``: :func:`_train_stage` (fine-tuning the flow policy, or an existing
checkpoint under ``ckpt_root``)."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Any

from vlafail_rl._io import read_json
from vlafail_rl.envs.obs_modes import has_images
from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import PipelineConfig
from vlafail_rl.pipeline.stages.results import Demos, Trained, coerce

__all__ = ["_arch_key", "_train_stage"]

_SUMMARY = ("checkpoint", "fingerprint", "id_success", "train_seconds")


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
    cfg: PipelineConfig, task: str, demos: Demos | dict[str, Any], cache: StageCache
) -> Trained:
    """Cached: the policy trained on ``demos`` (or the external checkpoint)."""
    if cfg.ckpt_root is not None:
        return _external_checkpoint(cfg, task, cache)
    demos = coerce(Demos, demos)
    inputs = {
        "task": task,
        "demos": demos.key,
        "steps": cfg.train.steps,
        "batch_size": cfg.train.batch_size,
        "lr": cfg.train.lr,
        "arch": _arch_key(cfg),
        "eval_episodes": cfg.train.eval_episodes,
        "seed": cfg.seed,
    }
    if cfg.obs_mode == "rgb":  # state policies have no encoder stage (their keys stay)
        inputs["encoder_steps"] = cfg.train.encoder_steps
    return Trained.from_record(
        cache.run("train", inputs, lambda d: _train(cfg, task, Path(demos.path), d))
    )


def _train(cfg: PipelineConfig, task: str, data: Path, out: Path) -> dict[str, Any]:
    from vlafail_rl.pipeline.config import preset_of
    from vlafail_rl.report.wandb_runs import run_labels
    from vlafail_rl.training import TrainConfig, train

    # the W&B group of every run of run_dir
    labels = run_labels(cfg.run_dir, cfg.tasks, {"preset": preset_of(cfg.run_dir)})
    summary = train(
        TrainConfig(
            task=task,
            data=data,
            out=out,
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
    return {k: summary[k] for k in _SUMMARY}


def _external_checkpoint(cfg: PipelineConfig, task: str, cache: StageCache) -> Trained:
    """``<ckpt_root>/<task>/checkpoint``, of any registered format, checked against the
    run's observations."""
    from vlafail_rl.policies import check_env_inputs, load_chunked_policy

    ckpt = Path(cfg.ckpt_root) / task / "checkpoint"  # type: ignore[arg-type]
    # any registered checkpoint format: its own loader says what identifies it
    policy, meta = load_chunked_policy(ckpt)
    size = cfg.image_size if has_images(cfg.obs_mode) else None
    check_env_inputs(policy, cfg.obs_mode, size, ckpt)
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
    return Trained.from_record({**cache.run("train", inputs, lambda d: result), **here})
