"""Training the second policy, :class:`~vlafail_rl.policies.MLPFlowPolicy`, on a demo
dataset (its trainer lives here, above the policy layer, not in the policy's file)."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vlafail_rl._io import OutputLock, atomic_write_text, check_output_dir
from vlafail_rl.data.demos import load_dataset
from vlafail_rl.policies.mlp_flow import (
    MLP_FLOW_FORMAT,
    MLPFlowConfig,
    MLPFlowPolicy,
    RangeNormalizer,
    save_mlp_flow,
)
from vlafail_rl.training.data import ChunkWindows
from vlafail_rl.training.schedule import warmup_cosine_lr

__all__ = ["train_mlp_flow"]

logger = logging.getLogger(__name__)


def train_mlp_flow(
    dataset: str | Path,
    out: str | Path,
    steps: int = 2000,
    batch_size: int = 256,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    warmup: int = 100,
    grad_clip: float = 1.0,
    seed: int = 0,
    arch: dict[str, Any] | None = None,
    threads: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Trains an :class:`MLPFlowPolicy` on a demo dataset; writes ``<out>/checkpoint`` and
    ``<out>/summary.json`` (the layout ``vlafail pipeline --ckpt-root`` reads).

    Every step of every demo is a sample (:class:`~vlafail_rl.training.data.ChunkWindows`:
    ``obs[t]`` and the next H actions, padded with the demo's last action). AdamW with
    linear warm-up and cosine decay, gradient clipping; seeded (initialisation, batches,
    noises and flow times), so the same arguments give the same checkpoint.

    Args:
        dataset: a demo dataset (``vlafail demos``; state observations).
        out: the run folder (locked while training).
        arch: :class:`MLPFlowConfig` fields other than ``obs_dim`` / ``action_dim``.
        threads: torch threads while training (0: leave torch's setting); restored after.

    Returns:
        The summary: ``checkpoint``, ``fingerprint``, ``task``, ``train_steps``,
        ``train_seconds``, ``first_loss``, ``last_loss``, ``id_success`` (None: not
        evaluated here).
    """
    if steps < 1 or batch_size < 1:
        raise ValueError(f"steps and batch_size must be >= 1, got {steps}, {batch_size}")
    out = check_output_dir(out, "out")
    previous_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        with OutputLock(out, f"train_mlp_flow {dataset}"):
            summary = _train(
                Path(dataset),
                out,
                steps,
                batch_size,
                lr,
                weight_decay,
                warmup,
                grad_clip,
                seed,
                arch or {},
                progress,
            )
    finally:
        torch.set_num_threads(previous_threads)
    return summary


def _train(
    dataset: Path,
    out: Path,
    steps: int,
    batch_size: int,
    lr: float,
    weight_decay: float,
    warmup: int,
    grad_clip: float,
    seed: int,
    arch: dict[str, Any],
    progress: bool,
) -> dict[str, Any]:
    data, doc = load_dataset(dataset)
    if "pixels" in data.keys():
        raise ValueError(f"{dataset} holds image demos; MLPFlowPolicy reads states only")
    config = MLPFlowConfig(obs_dim=doc["obs_dim"], action_dim=doc["action_dim"], **arch)
    torch.manual_seed(seed)
    norm = RangeNormalizer.fit(torch.as_tensor(data["obs"]), torch.as_tensor(data["action"]))
    policy = MLPFlowPolicy(config, norm).train()
    windows = ChunkWindows(data, config.chunk_length)
    opt = torch.optim.AdamW(policy.module.parameters(), lr=lr, weight_decay=weight_decay)
    gen = torch.Generator().manual_seed(seed)
    losses: list[float] = []
    start = time.perf_counter()
    for step in range(steps):
        for group in opt.param_groups:
            group["lr"] = warmup_cosine_lr(step, steps, lr, warmup)
        idx = torch.randint(len(windows), (batch_size,), generator=gen)
        sample = windows.batch(idx)
        loss = policy.loss(sample["obs"], sample["action"], gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(policy.module.parameters(), grad_clip)
        opt.step()
        losses.append(float(loss.detach()))
        if progress and (step % 200 == 0 or step == steps - 1):
            logger.info("train_mlp_flow step %d/%d: loss %.4f", step + 1, steps, losses[-1])
    seconds = time.perf_counter() - start
    policy.eval()
    meta = {
        "task": doc["task"],
        "data": str(dataset),
        "control_mode": doc["control_mode"],
        "obs_mode": doc.get("obs_mode", "state"),
        "train_steps": steps,
        "train_seconds": seconds,
        "seed": seed,
    }
    ckpt = out / "checkpoint"
    fingerprint = save_mlp_flow(policy, ckpt, meta)
    tail = losses[-min(50, len(losses)) :]
    summary = {
        **meta,
        "format": MLP_FLOW_FORMAT,
        "checkpoint": str(ckpt),
        "fingerprint": fingerprint,
        "first_loss": losses[0],
        "last_loss": sum(tail) / len(tail),
        "id_success": None,
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    logger.info("MLP flow policy trained in %.1f s: %s (%s)", seconds, ckpt, fingerprint)
    return summary
