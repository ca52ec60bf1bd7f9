"""Starting a collection's workers: spawned fresh, or forked from the preloaded fork server.

A collection with ``workers > 1`` starts its worker processes, and each must import torch,
TorchRL, ManiSkill and vlafail-rl and build its simulator before its first episode. Side by
side in one run, interleaved round by round: small collections (one PickCube ID episode per
worker; a policy of the default architecture with random weights) with
``CollectConfig(start_method="spawn")`` and with ``"forkserver"`` (the default). The first
fork-server collection of a process also starts the server (its imports, once); it is
reported apart. The rest of each collection (the episode itself, files) is the same for
both, so the difference of the medians is the start-up that the fork server saves per
collection.

Run: ``.venv/bin/python -m benchmarks.bench_startup`` (about 3 minutes on 2 cores;
``--rounds``, ``--workers``).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import tempfile
import time
from pathlib import Path

from benchmarks._policy import random_policy, save_with_stats
from benchmarks._timing import machine_line
from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts


def main(rounds: int = 4, workers: int = 2) -> dict[str, list[float]]:
    logging.basicConfig(level=logging.WARNING)
    print(f"machine: {machine_line()}", flush=True)
    times: dict[str, list[float]] = {"spawn": [], "forkserver": []}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        ckpt, stats = save_with_stats(random_policy(), root)

        def collect(method: str, k: int) -> float:
            cfg = CollectConfig(
                ckpt=ckpt,
                stats=stats,
                episodes=workers,
                seed=k,
                out=root / f"{method}-{k}",
                workers=workers,
                v_min=0.01,
                start_method=method,  # type: ignore[arg-type]
            )
            start = time.perf_counter()
            collect_rollouts(cfg, progress=False)
            return time.perf_counter() - start

        # the fork server starts with the first collection that uses it
        first = collect("forkserver", 0)
        for k in range(1, rounds + 1):
            for method in ("spawn", "forkserver"):
                times[method].append(collect(method, k))
    spawn, fork = statistics.median(times["spawn"]), statistics.median(times["forkserver"])
    print(
        f"\n{rounds} rounds of a {workers}-worker collection of {workers} PickCube episodes "
        "(one per worker)\n"
    )
    print("| workers start | median s per collection | all runs (s) |\n|---|---:|---|")
    for method, med in (("spawned", spawn), ("forked from the server", fork)):
        runs = times["spawn" if method == "spawned" else "forkserver"]
        print(f"| {method} | {med:.1f} | {', '.join(f'{t:.1f}' for t in runs)} |")
    print(
        f"\nfirst fork-server collection (the server's own start included): {first:.1f} s; "
        f"saved per later collection: {spawn - fork:.1f} s ({spawn / fork:.2f}x faster)"
    )
    print(f"machine after: {machine_line()}")
    return {"first": [first], **times}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    main(args.rounds, args.workers)
