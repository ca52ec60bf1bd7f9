"""Fine-tune then fit: demos -> fine-tune -> fit LLMD -> calibration rollouts -> thresholds.

The deployment recipe of the paper for one task, with nothing but vlafail's library calls:
after this script, ``<out>/checkpoint`` holds the policy, ``llmd_stats.safetensors`` its LLMD
statistics and ``thresholds.json`` the conformal thresholds of LLMD, ACC and FAIL, ready for
``scripts/collect_scored.py`` or ``vlafail collect --thresholds``.

Usage::

    .venv/bin/python scripts/fine_tune_then_fit.py --task PushCube --demos 150 --steps 3000
    .venv/bin/python scripts/fine_tune_then_fit.py --init-from runs/train/PickCube/checkpoint \
        --task PickCube --steps 500     # fine-tune an existing checkpoint instead

Each stage is resumable (demo generation and collection continue where they stopped).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from vlafail_rl.data.demos import DemoConfig, generate_demos
from vlafail_rl.data.rollouts import (
    CollectConfig,
    calibrate_rollouts,
    collect_rollouts,
    load_rollouts,
)
from vlafail_rl.training import PolicyArch, TrainConfig, fit_llmd_from_files, train


@dataclass
class Args:
    task: str = "PickCube"
    out: Path = Path("runs/fine-tune-then-fit/PickCube")
    """Everything lands here: demos/, train/ (checkpoint), calibration/, thresholds.json."""
    demos: int = 150
    demo_workers: int = 1
    init_from: Path | None = None
    """Fine-tune this checkpoint instead of training from scratch."""
    steps: int = 3000
    batch_size: int = 128
    arch: PolicyArch = field(default_factory=PolicyArch)
    eval_episodes: int = 20
    calibration_episodes: int = 40
    """ID rollouts collected; their successful ones calibrate the thresholds."""
    cp_alpha: float = 0.05
    workers: int = 1
    wandb_mode: str = "offline"


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(Args, args=argv)
    data = generate_demos(
        DemoConfig(
            task=args.task, num=args.demos, out_dir=args.out / "demos", workers=args.demo_workers
        )
    )
    summary = train(
        TrainConfig(
            task=args.task,
            data=data,
            out=args.out / "train",
            init_from=args.init_from,
            steps=args.steps,
            batch_size=args.batch_size,
            arch=args.arch,
            eval_episodes=args.eval_episodes,
            wandb=args.wandb_mode != "disabled",
            wandb_mode=args.wandb_mode,
        )
    )
    ckpt = Path(summary["checkpoint"])
    stats = fit_llmd_from_files(ckpt, data)
    calib = collect_rollouts(
        CollectConfig(
            ckpt=ckpt,
            stats=stats,
            task=args.task,
            suite="id",
            episodes=args.calibration_episodes,
            out=args.out / "calibration",
            workers=args.workers,
            seed=1,
            demos=data,  # ACC's v_min by the demonstration rule, as the pipeline does
        )
    )
    episodes = load_rollouts(calib)
    good = [e for e in episodes if e.success]
    result = {
        "checkpoint": str(ckpt),
        "stats": str(stats),
        "id_success": summary["id_success"],
        "calibration_successes": len(good),
        "thresholds": None,
    }
    try:
        thresholds = calibrate_rollouts(episodes, args.cp_alpha, source=calib)
    except ValueError as err:  # too few successes for cp_alpha: say so, keep what was made
        print(f"thresholds not calibrated: {err}; train longer or on more demos", file=sys.stderr)
        return result
    path = thresholds.save(args.out / "thresholds.json")
    result["thresholds"] = str(path)
    print(
        f"policy {ckpt} (ID success {summary['id_success']:.0%}), LLMD statistics {stats}, "
        f"thresholds from {len(good)} successful rollouts: {path}"
    )
    return result


if __name__ == "__main__":
    main()
