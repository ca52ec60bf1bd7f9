"""One trainer for every task and observation mode: fine-tune (or train from scratch) a
FlowPolicy on demos.

The dataset decides the observation mode: state demos give a state policy; RGB demos (with
``pixels``) give a policy with an image encoder of the dataset's ``image_size``, trained on the
stored images and evaluated in ``ManiSkillEnv(obs_mode="rgb")``. Trained from scratch, an image
policy with an object head goes through two stages: the encoder stage fits the image encoder
and object head alone to the demos' object positions (``encoder_steps``), then they are frozen
and the rest of the policy trains on each image's token, computed once.

AdamW with linear warm-up and cosine decay, gradient clipping, an exponential moving average
(EMA) of the weights (the EMA weights are what is evaluated and saved), seeding, periodic
evaluation of in-distribution success over real rollouts, logging through TorchRL's loggers
(CSV always; Weights & Biases offline by default, ``wandb_mode="online"`` to sync live), and a
progress bar with loss and ETA. Checkpoints are safetensors + JSON (see
:mod:`vlafail_rl.policies.checkpoint`).
"""

from __future__ import annotations

import copy
import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import torch

from vlafail_rl._io import OutputLock, atomic_write_text
from vlafail_rl._numerics import flush_denormals
from vlafail_rl._progress import progress as progress_bar
from vlafail_rl.data.demos import load_dataset
from vlafail_rl.policies import (
    FlowPolicy,
    FlowPolicyConfig,
    Normalizer,
    load_policy,
    save_policy,
)
from vlafail_rl.training.data import ChunkWindows
from vlafail_rl.training.evaluate import evaluate_success
from vlafail_rl.training.schedule import warmup_cosine_lr

__all__ = ["PolicyArch", "TrainConfig", "train"]

from vlafail_rl.training.config import PolicyArch, TrainConfig

logger = logging.getLogger(__name__)


def _lr_at(step: int, cfg: TrainConfig) -> float:
    return warmup_cosine_lr(step, cfg.steps, cfg.lr, cfg.warmup)


def _make_loggers(cfg: TrainConfig) -> list[Any]:
    """TorchRL loggers: CSV always; W&B (group, name, tags from ``cfg``) unless disabled."""
    import os

    from torchrl.record.loggers.csv import CSVLogger

    loggers: list[Any] = [CSVLogger(exp_name="train", log_dir=str(cfg.out / "logs"))]
    if cfg.wandb and cfg.wandb_mode != "disabled":
        import wandb
        from torchrl.record.loggers.wandb import WandbLogger

        mode = os.environ.get("WANDB_MODE")
        try:
            loggers.append(
                WandbLogger(
                    exp_name=cfg.wandb_name or f"train-{cfg.task}",
                    save_dir=str(cfg.out),
                    project="vlafail-rl",
                    offline=cfg.wandb_mode == "offline",
                    config=json.loads(json.dumps(asdict(cfg), default=str)),
                    group=cfg.wandb_group,
                    tags=list(cfg.wandb_tags) or None,
                    job_type="train",
                    mode=cfg.wandb_mode,
                    # a run of its own beside the pipeline's, not the pipeline's run returned
                    reinit="create_new",
                    settings=wandb.Settings(silent=True),
                )
            )
        finally:  # WandbLogger(offline=True) sets WANDB_MODE for the whole process
            if mode is None:
                os.environ.pop("WANDB_MODE", None)
            else:
                os.environ["WANDB_MODE"] = mode
    return loggers


def _log(loggers: list[Any], values: dict[str, float], step: int) -> None:
    """Logs ``values`` at ``step``: one row per call (one W&B history step)."""
    for lg in loggers:
        if hasattr(lg, "log_metrics"):
            lg.log_metrics(values, step=step)
        else:  # older TorchRL
            for k, v in values.items():
                lg.log_scalar(k, v, step=step)


def _finish_loggers(loggers: list[Any], cfg: TrainConfig, summary: dict[str, Any]) -> None:
    """Closes the W&B run, after logging the summary and the checkpoint artifact.

    The artifact is ``<task>-checkpoint`` with alias ``fp-<fingerprint>``, which the
    pipeline's runs reference (see :mod:`vlafail_rl.report.wandb_runs`).
    """
    from torchrl.record.loggers.wandb import WandbLogger

    for lg in loggers:
        if not isinstance(lg, WandbLogger):
            continue
        from vlafail_rl.report.wandb_runs import log_checkpoint

        run = lg.experiment
        keys = ("id_success", "train_seconds", "first_loss", "last_loss", "fingerprint")
        run.summary.update({k: summary[k] for k in keys})
        meta = {k: v for k, v in summary.items() if k not in ("checkpoint", "data")}
        log_checkpoint(run, cfg.task, summary["checkpoint"], summary["fingerprint"], meta)
        run.finish()


def _data_image_size(data: Any, doc: dict) -> int:
    """The side of the dataset's images (0 for state demos)."""
    if "pixels" not in data.keys():
        return 0
    return int(data["pixels"].shape[-2])


def _build_policy(cfg: TrainConfig, data: Any, doc: dict) -> FlowPolicy:
    image_size = _data_image_size(data, doc)
    if cfg.init_from is not None:
        policy, _ = load_policy(cfg.init_from)
        if policy.config.obs_dim != doc["obs_dim"] or policy.config.action_dim != doc["action_dim"]:
            raise ValueError(
                f"{cfg.init_from} has obs/action dims {policy.config.obs_dim}/"
                f"{policy.config.action_dim}, the data {doc['obs_dim']}/{doc['action_dim']}"
            )
        if policy.config.image_size != image_size:
            raise ValueError(
                f"{cfg.init_from} has image_size={policy.config.image_size} but {cfg.data} "
                f"holds {doc.get('obs_mode', 'state')!r} demos with image size {image_size} "
                "(0: no images)"
            )
        return policy.train()
    # PolicyArch holds FlowPolicyConfig's architecture fields; the data fixes the sizes.
    arch = asdict(cfg.arch)
    # the object head needs images and the demos' object positions to learn from
    arch["object_head"] = bool(arch["object_head"] and image_size and "object_pos" in data.keys())
    if cfg.arch.object_head and image_size and not arch["object_head"]:
        logger.warning(
            "%s records no object positions (RGB demos made before they were recorded): "
            "training the image policy without its object head",
            cfg.data,
        )
    config = FlowPolicyConfig(
        obs_dim=doc["obs_dim"],
        action_dim=doc["action_dim"],
        image_size=image_size,
        **arch,
    )
    normalizer = Normalizer.fit(torch.as_tensor(data["obs"]), torch.as_tensor(data["action"]))
    return FlowPolicy(config, normalizer)


def _train_encoder(
    policy: FlowPolicy,
    windows: Any,
    cfg: TrainConfig,
    gen: torch.Generator,
    loggers: list[Any],
    progress: bool,
) -> dict[str, float]:
    """The encoder stage of an image policy: its image encoder and object head trained alone
    to read the demos' object positions from their images, then frozen, and every window's
    image token computed once for the policy stage. ``windows`` is a
    :class:`~vlafail_rl.training.data.ChunkWindows` or a multi-task one (``pixels``,
    ``object_pos``, ``cache_image_tokens``, ``image_tokens`` and ``first_frames``).

    Returns the stage's seconds and the frozen head's mean error (x and y, cm) at the first
    frame of each demo, where the arm is at rest and only the object says where it is (on the
    training images: whether the encoder fits them at all).
    """
    assert windows.pixels is not None and windows.object_pos is not None
    encoder, head = policy.image_encoder, policy.object_head
    assert encoder is not None and head is not None
    params = [*encoder.parameters(), *head.parameters()]
    opt = torch.optim.AdamW(params, lr=cfg.encoder_lr, weight_decay=cfg.weight_decay)
    start = time.perf_counter()
    bar = progress_bar(
        range(cfg.encoder_steps), desc=f"encoder {cfg.task}", unit="step", enabled=progress
    )
    for step in bar:
        idx = torch.randint(len(windows), (cfg.batch_size,), generator=gen)
        loss = policy.object_loss(encoder(windows.pixels[idx])[:, 0], windows.object_pos[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        if step % cfg.log_every == 0 or step == cfg.encoder_steps - 1:
            bar.set_postfix(object_loss=f"{float(loss.detach()):.4f}")
            _log(loggers, {"encoder/object_loss": float(loss.detach())}, step)
    bar.close()
    encoder.requires_grad_(False)
    head.requires_grad_(False)
    windows.cache_image_tokens(encoder)
    assert windows.image_tokens is not None
    first = windows.first_frames()
    with torch.no_grad():
        predicted = head(windows.image_tokens[first, 0]) / 10.0
    error = (predicted - windows.object_pos[first])[:, :2].abs().mean() * 100.0
    seconds = time.perf_counter() - start
    logger.info(
        "encoder stage: %d steps in %.0f s; first-frame object error %.2f cm",
        cfg.encoder_steps,
        seconds,
        float(error),
    )
    return {"encoder_seconds": seconds, "encoder_first_frame_error_cm": float(error)}


def optimise(
    policy: FlowPolicy,
    batches: Callable[[], dict[str, torch.Tensor]],
    cfg: TrainConfig,
    loggers: list[Any],
    progress: bool,
    evaluate: Callable[[FlowPolicy], float],
    offset: int = 0,
    label: str | None = None,
) -> tuple[FlowPolicy, list[dict[str, float]]]:
    """The optimisation loop: ``cfg.steps`` AdamW steps on ``batches()`` (warm-up and cosine
    decay, gradient clipping, the weights' EMA), logging every ``cfg.log_every`` steps at
    ``offset + step`` and ``evaluate``-ing the EMA weights every ``cfg.eval_every`` steps.

    Returns the EMA policy (the policy itself without EMA) and the logged rows.
    """
    ema = copy.deepcopy(policy).eval() if cfg.weight_ema else policy
    trained = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trained, lr=cfg.lr, weight_decay=cfg.weight_decay)
    history: list[dict[str, float]] = []
    desc = f"train {label or cfg.task}"
    bar = progress_bar(range(cfg.steps), desc=desc, unit="step", enabled=progress)
    running = None
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, cfg)
        loss, logs = policy(batches())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(trained, cfg.grad_clip)
        opt.step()
        if cfg.weight_ema:
            with torch.no_grad():
                for pe, p in zip(ema.parameters(), policy.parameters(), strict=True):
                    pe.lerp_(p, 1 - cfg.weight_ema)
        running = logs["loss"] if running is None else 0.98 * running + 0.02 * logs["loss"]
        if step % cfg.log_every == 0 or step == cfg.steps - 1:
            bar.set_postfix(loss=f"{running:.4f}")
            values = {
                **{f"train/{k}": v for k, v in logs.items() if k != "loss"},
                "train/loss": logs["loss"],
                "train/grad_norm": float(grad_norm),
                "train/lr": _lr_at(step, cfg),
            }
            _log(loggers, values, offset + step)
            history.append({"step": step, **values})
        if cfg.eval_every and (step + 1) % cfg.eval_every == 0 and step + 1 < cfg.steps:
            rate = evaluate(ema)
            _log(loggers, {"eval/id_success": rate}, offset + step)
            logger.info("step %d: ID success %.2f", step + 1, rate)
    bar.close()
    return ema, history


def train(cfg: TrainConfig, progress: bool = True) -> dict[str, Any]:
    """Trains, evaluates and saves; returns a summary (checkpoint path, fingerprint, metrics).

    ``cfg.out`` is locked for the whole run (one writer per folder).
    """
    with OutputLock(cfg.out, f"vlafail train {cfg.task}"), flush_denormals():
        return _train(cfg, progress)


def _train(cfg: TrainConfig, progress: bool) -> dict[str, Any]:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    data, doc = load_dataset(cfg.data)
    if doc["task"] != cfg.task:
        raise ValueError(f"{cfg.data} holds {doc['task']} demos, not {cfg.task}")
    policy = _build_policy(cfg, data, doc)
    windows = ChunkWindows(data, policy.config.chunk_length)
    gen = torch.Generator().manual_seed(cfg.seed)
    cfg.out.mkdir(parents=True, exist_ok=True)
    loggers = _make_loggers(cfg)
    start = time.perf_counter()
    # image policies from scratch: the encoder learns where the object is first, then is
    # frozen (trained together, it learns the arm's position instead; docs/envs.md)
    encoder_stage = bool(
        cfg.encoder_steps and cfg.init_from is None and policy.object_head is not None
    )
    encoder: dict[str, float] = {}
    if encoder_stage:
        encoder = _train_encoder(policy, windows, cfg, gen, loggers, progress)
    offset = cfg.encoder_steps if encoder_stage else 0  # logged steps keep increasing

    def batches() -> dict[str, torch.Tensor]:
        return windows.batch(torch.randint(len(windows), (cfg.batch_size,), generator=gen))

    mode = doc["control_mode"]  # evaluated in the demos' control mode, which it acts in

    def evaluate(model: FlowPolicy) -> float:
        return evaluate_success(model, cfg.task, episodes=cfg.eval_episodes, control_mode=mode).rate

    ema, history = optimise(policy, batches, cfg, loggers, progress, evaluate, offset)
    train_seconds = time.perf_counter() - start
    final = evaluate_success(
        ema, cfg.task, episodes=cfg.eval_episodes, progress=progress, control_mode=mode
    )
    _log(loggers, {"eval/id_success": final.rate}, offset + cfg.steps)
    meta = {
        "task": cfg.task,
        "data": str(cfg.data),
        "train_steps": cfg.steps,
        "train_seconds": train_seconds,
        "encoder_steps": offset,
        **encoder,
        "id_success": final.rate,
        "eval_episodes": final.episodes,
        "init_from": None if cfg.init_from is None else str(cfg.init_from),
        "control_mode": doc["control_mode"],
        "obs_mode": doc.get("obs_mode", "state"),
        "image_size": ema.config.image_size,
    }
    ckpt = cfg.out / "checkpoint"
    fingerprint = save_policy(ema, ckpt, meta)
    logger.info("%s ID evaluation: %s", cfg.task, final.describe_failures())
    summary = {**meta, "id_failures_meeting": final.failures_meeting}  # not in the checkpoint
    return finish_training(cfg, summary, ckpt, fingerprint, history, loggers)


def finish_training(
    cfg: TrainConfig,
    meta: dict[str, Any],
    ckpt: Any,
    fingerprint: str,
    history: list[dict[str, float]],
    loggers: list[Any],
) -> dict[str, Any]:
    """The run's summary (``meta``, the checkpoint, its fingerprint, the first and last
    logged loss), written to ``<out>/summary.json`` and to the loggers, which it closes."""
    summary = {
        **meta,
        "checkpoint": str(ckpt),
        "fingerprint": fingerprint,
        "first_loss": history[0]["train/loss"],
        "last_loss": history[-1]["train/loss"],
    }
    atomic_write_text(cfg.out / "summary.json", json.dumps(summary, indent=2) + "\n")
    _finish_loggers(loggers, cfg, summary)
    return summary
