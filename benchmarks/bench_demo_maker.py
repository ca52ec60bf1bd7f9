"""A motion-planned demonstration's time, with the planning envs' success checks and without.

A demo runs three simulators (``vlafail_rl/data/demos.py`` ``_DemoMaker``): the planner's
(joint-position control), the converter's source (replaying the plan) and the recorded env
(the task's control mode). ManiSkill evaluates the task after every step of each, and on most
tasks that evaluation is a grasp test from contact forces. Only the recorded env's per-step
success is stored and only the plan's final success is read, so the other two envs skip it
(``_success_unchecked``). This makes ``--demos`` demos of each task in one process, one torch
thread, both ways in turn (interleaved rounds, the best of each), and checks that both ways
give the same demos bit for bit.

Run: ``.venv/bin/python -m benchmarks.bench_demo_maker`` (about 3 minutes on an idle 2-core
machine; ``--tasks PickCube --rounds 1`` for a quick look).
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch

from benchmarks._timing import machine_line
from vlafail_rl.data import demos


def _make(task: str, seeds: list[int], checked: bool) -> tuple[float, dict[int, dict]]:
    original = demos._success_unchecked
    if checked:  # every env evaluates the task after every step, as before
        demos._success_unchecked = lambda env: contextlib.nullcontext()
    try:
        maker = demos._DemoMaker(task, None, None, "id", "state", 0)
        maker.make(10**6)  # warm: the first demo of a process builds caches
        start = time.perf_counter()
        out = {s: maker.make(s) for s in seeds}
        seconds = time.perf_counter() - start
        maker.env.close()
    finally:
        demos._success_unchecked = original
    return seconds, out


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["PickCube", "StackCube", "PushCube"])
    parser.add_argument("--demos", type=int, default=6)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"machine: {machine_line()}")
    print(f"{args.demos} demos per task and way, best of {args.rounds} interleaved rounds")
    print("| task | every env checked s/demo | planning envs unchecked s/demo | speed-up |")
    print("|---|---:|---:|---:|")
    results = {}
    for task in args.tasks:
        seeds = list(range(args.demos))
        best = {True: float("inf"), False: float("inf")}
        made: dict[bool, dict[int, dict]] = {}
        for _ in range(args.rounds):
            for checked in (True, False):
                seconds, made[checked] = _make(task, seeds, checked)
                best[checked] = min(best[checked], seconds)
        for s in seeds:
            a, b = made[True][s], made[False][s]
            assert a["ok"] == b["ok"], (task, s)
            ta, tb = a.get("tensors", {}), b.get("tensors", {})
            assert ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta), (task, s)
        per = {k: v / args.demos for k, v in best.items()}
        print(f"| {task} | {per[True]:.2f} | {per[False]:.2f} | {per[True] / per[False]:.2f}x |")
        results[task] = {"checked": per[True], "unchecked": per[False]}
    print("the same demos bit for bit both ways")
    return results


if __name__ == "__main__":
    main()
