"""Success rate of a checkpoint on the ID suite and every OOD suite of its task.

Usage::

    .venv/bin/python scripts/eval_suites.py --ckpt runs/train/PickCube/checkpoint \
        --task PickCube --episodes 50 --workers 2

Prints a Markdown table (with, per suite, how many failed episodes met each of the task's
own success conditions at the horizon, e.g. PickCube's ``is_grasped``) and writes
``suite_success.json`` next to the checkpoint.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import torch

from vlafail_rl.envs import SUITES, list_suites
from vlafail_rl.policies import load_policy
from vlafail_rl.policies.checkpoint import trained_action_layout, trained_control_mode
from vlafail_rl.training import SuccessRate, evaluate_success


def _one(ckpt: str, task: str, suite: str, episodes: int, noise: str) -> tuple[str, SuccessRate]:
    torch.set_num_threads(1)
    policy, meta = load_policy(ckpt)
    rate = evaluate_success(
        policy,
        task,
        suite,
        episodes=episodes,
        noise=noise,
        control_mode=trained_control_mode(meta, task),
        action_layout=trained_action_layout(meta, task),
    )
    return suite, rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--task", required=True)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--noise", default="fixed", choices=["fixed", "random"])
    parser.add_argument("--suites", nargs="+", default=None, help="default: all of the task's")
    args = parser.parse_args()
    suites = list_suites(args.task)
    if args.suites:
        unknown = sorted(set(args.suites) - set(suites))
        if unknown:
            parser.error(f"--suites {unknown} are not suites of {args.task}: {suites}")
        suites = [s for s in suites if s in args.suites]
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        futs = [
            pool.submit(_one, args.ckpt, args.task, s, args.episodes, args.noise) for s in suites
        ]
        results = dict(f.result() for f in futs)
    rates = {s: results[s].rate for s in suites}
    ood = [rates[s] for s in suites if s != "id"]
    ood_mean = sum(ood) / len(ood) if ood else None
    print(
        f"| suite | family | success ({args.episodes} rollouts) | failed episodes meeting each "
        "success condition at the horizon |\n|---|---|---|---|"
    )
    for s in suites:
        met = ", ".join(
            f"{k} {n}/{results[s].failures}" for k, n in results[s].failures_meeting.items()
        )
        print(f"| {s} | {SUITES[s].family} | {rates[s]:.0%} | {met} |")
    if ood_mean is not None:
        print(f"| OOD mean | | {ood_mean:.0%} | |")
    doc = {
        "task": args.task,
        "episodes": args.episodes,
        "noise": args.noise,
        "success": rates,
        "failures_meeting": {s: results[s].failures_meeting for s in suites},
        "ood_mean": ood_mean,
    }
    (Path(args.ckpt) / "suite_success.json").write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
