"""``vlafail train`` and ``vlafail fit-llmd``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from vlafail_rl.training.config import MultiTaskConfig, TrainConfig

Train = TrainConfig
TrainMultitask = MultiTaskConfig


def main_train(cmd: TrainConfig) -> None:
    from vlafail_rl.training.trainer import train

    summary = train(cmd)
    print(
        f"{summary['task']} ({summary['obs_mode']} observations): {summary['train_steps']} "
        f"steps in {summary['train_seconds']:.0f} s, "
        f"loss {summary['first_loss']:.3f} -> {summary['last_loss']:.3f}, ID success "
        f"{summary['id_success']:.0%} over {summary['eval_episodes']} rollouts\n"
        f"Checkpoint: {summary['checkpoint']} (fingerprint {summary['fingerprint']})"
    )


def main_train_multitask(cmd: MultiTaskConfig) -> None:
    from vlafail_rl.training.multitask import train_multitask

    summary = train_multitask(cmd)
    rates = ", ".join(f"{t} {r:.0%}" for t, r in summary["id_success"].items())
    print(
        f"{len(summary['tasks'])} tasks: {summary['train_steps']} steps in "
        f"{summary['train_seconds']:.0f} s, loss {summary['first_loss']:.3f} -> "
        f"{summary['last_loss']:.3f}; ID success over {summary['eval_episodes']} rollouts "
        f"each: {rates}\nCheckpoint: {summary['checkpoint']} (fingerprint "
        f"{summary['fingerprint']}); per task: {cmd.out}/<task>/checkpoint"
    )


@dataclass
class FitLLMD:
    """Fit LLMD statistics in one gradient-free pass over the finetuning data."""

    ckpt: Path
    """Policy checkpoint directory."""
    data: Path
    """The demo dataset the policy was fine-tuned on."""
    out: Path | None = None
    """Statistics file (default: <ckpt>/llmd_stats.safetensors)."""
    lam: float = 1e-6
    """Covariance ridge lambda."""
    global_stats: bool = False
    """Fit one pooled mean and covariance (the ablation) instead of token-wise statistics."""
    batch_size: int = 512


def main_fit(cmd: FitLLMD) -> None:
    from vlafail_rl.training.fit_llmd import fit_llmd_from_files

    path = fit_llmd_from_files(
        cmd.ckpt, cmd.data, cmd.out, cmd.lam, not cmd.global_stats, cmd.batch_size
    )
    print(f"LLMD statistics: {path}")
