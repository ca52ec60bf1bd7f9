"""Demos -> fine-tune -> ID/OOD success for several tasks at default settings (issue 4's table).

Usage::

    .venv/bin/python scripts/train_tasks.py --tasks StackCube PushCube --episodes 50

Each task's run lands in ``runs/train/<task>`` (checkpoint, summary.json, suite_success.json);
stages whose output exists are skipped, so an interrupted sweep continues.

Every task trains with :data:`BUDGETS` (demos, steps) unless ``--demos`` / ``--steps`` say
otherwise; ``--no-suites`` skips the per-suite evaluation (the benchmark's test rollouts give
per-suite success anyway).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from vlafail_rl.data.demos import DemoConfig, generate_demos
from vlafail_rl.envs import TASKS
from vlafail_rl.training import TrainConfig, train

DEFAULT_BUDGET = (150, 3000)
"""(motion-planned demos, training steps) of a task without its own entry in BUDGETS."""
BUDGETS: dict[str, tuple[int, int]] = {
    # 150 demos / 3000 steps gave StackCube 62% ID success (before the reset fix): its three
    # stages (pick, place, release) need more of both. Still within 15 min on 2 cores.
    "StackCube": (300, 6000),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--demos", type=int, default=None, help="default: BUDGETS")
    parser.add_argument("--steps", type=int, default=None, help="default: BUDGETS")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-suites", action="store_true", help="skip per-suite success")
    args = parser.parse_args()
    for task in args.tasks:
        demos, steps = BUDGETS.get(task, DEFAULT_BUDGET)
        demos, steps = args.demos or demos, args.steps or steps
        data = Path("data/demos") / task
        run = Path("runs/train") / task
        t0 = time.perf_counter()
        if not (data / "dataset.json").exists():
            generate_demos(
                DemoConfig(
                    task=task,
                    num=demos,
                    out_dir=data,
                    workers=args.workers,
                    max_seeds=40 * demos,
                )
            )
        t1 = time.perf_counter()
        if not (run / "summary.json").exists():
            train(
                TrainConfig(task=task, data=data, out=run, steps=steps, eval_episodes=args.episodes)
            )
        t2 = time.perf_counter()
        ckpt = run / "checkpoint"
        if not args.no_suites and not (ckpt / "suite_success.json").exists():
            subprocess.run(
                [
                    sys.executable,
                    "scripts/eval_suites.py",
                    "--ckpt",
                    str(ckpt),
                    "--task",
                    task,
                    "--episodes",
                    str(args.episodes),
                    "--workers",
                    str(args.workers),
                ],
                check=True,
            )
        summary = json.loads((run / "summary.json").read_text())
        line = {
            "task": task,
            "demos": demos,
            "steps": summary["train_steps"],
            "demo_seconds": round(t1 - t0, 1),
            "train_seconds": round(summary["train_seconds"], 1),
            "stage_seconds": round(t2 - t1, 1),
            "id_success": summary["id_success"],
        }
        if (ckpt / "suite_success.json").exists():
            suites = json.loads((ckpt / "suite_success.json").read_text())
            line.update(suite_id_success=suites["success"]["id"], ood_mean=suites["ood_mean"])
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
