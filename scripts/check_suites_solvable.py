"""Motion-planner success on every task x physical suite: evidence that OOD setups stay solvable.

Sensing/actuation suites (obs-noise, action-noise, latency) perturb only what the policy sees
and commands, not the task, so they are not planned here; nor are the image-only families
(visual, camera, background, photometric: ``IMAGE_ONLY_FAMILIES``), which change no physics
and which the planner, blind to images, solves exactly as ``id``. The robot-state suites
(a moved initial arm pose) are physical and planned.

Usage: ``.venv/bin/python scripts/check_suites_solvable.py --seeds 5`` (prints a Markdown table).
"""

from __future__ import annotations

import argparse
import logging

from vlafail_rl.data.demos import make_demo
from vlafail_rl.envs import SUITES, TASKS, list_suites


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    physical = [
        s for s in SUITES if SUITES[s].family in ("id", "layout", "object", "scene", "robot-state")
    ]
    print("| task | " + " | ".join(physical) + " |")
    print("|---|" + "---|" * len(physical))
    for task in args.tasks:
        cells = []
        for suite in physical:
            if suite not in list_suites(task):
                cells.append("n/a")
                continue
            ok = sum(make_demo(task, seed, suite=suite)["ok"] for seed in range(args.seeds))
            cells.append(f"{ok}/{args.seeds}")
        print(f"| {task} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
