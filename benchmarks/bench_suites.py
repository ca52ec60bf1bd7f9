"""A task's test collections against the simulator's speed: suite by suite, together, raw.

The quick preset collects 10 test episodes on each of PickCube's 9 suites with 2 workers.
Side by side in one run, for those episodes (a policy of the default architecture with random
weights, fixed noise, LLMD and ACC on every step):

- **suite by suite**: one :func:`~vlafail_rl.data.rollouts.collect_rollouts` per suite, each
  starting its workers (what the pipeline did);
- **together**: one :func:`~vlafail_rl.data.rollouts.collect_suites` call, one collector's
  workers running the suites in turn (a latency suite in a collector of its own: its env
  keeps an action queue);
- **raw**: the same episodes (same suites and seeds) stepped in this process by the bare
  env and the policy's queries, no transform, no collector, no file: the floor, divided by
  the workers for the time 2 cores could take.

What a collection spends beyond raw stepping on the cores is its start-up (processes,
imports, simulators) and overhead (transforms, collector, files).

Run: ``.venv/bin/python -m benchmarks.bench_suites`` (about 5 minutes on 2 cores;
``--episodes`` per suite, ``--workers``).
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

from benchmarks._policy import random_policy, save_with_stats
from benchmarks._timing import machine_line
from vlafail_rl._seeds import PipelineSeeds
from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts, collect_suites, episode_seed
from vlafail_rl.envs import SUITES, ChunkConfig, list_suites, make_env
from vlafail_rl.pipeline.config import STATE_PRESET_FAMILIES
from vlafail_rl.policies import (
    FlowPolicy,
    FlowPolicyActor,
)

TASK = "PickCube"


def suites() -> list[str]:
    """The quick preset's test suites of PickCube."""
    return [
        s
        for s in list_suites(TASK, "state")
        if SUITES[s].is_id or SUITES[s].family in STATE_PRESET_FAMILIES
    ]


def raw(policy: FlowPolicy, configs: list[CollectConfig]) -> float:
    """Seconds to step every episode of ``configs`` with the bare env and the policy."""
    actor = FlowPolicyActor(policy, noise="fixed", features=False)
    start = time.perf_counter()
    for cfg in configs:
        seeds = [episode_seed(cfg.seed, i) for i in range(cfg.episodes)]
        env = make_env(TASK, cfg.suite, chunk=ChunkConfig(16, 8), seed_schedule=seeds)
        for _ in seeds:
            td = env.reset()
            done = False
            while not done:
                td = env.step(actor(td))
                done = bool(td["next", "done"].all())
                td = td["next"]
        env.close()
    return time.perf_counter() - start


def main(episodes: int = 10, workers: int = 2) -> None:
    logging.basicConfig(level=logging.WARNING)
    print(f"machine: {machine_line()}", flush=True)
    policy = random_policy()
    names = suites()
    seeds = PipelineSeeds(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        ckpt, stats = save_with_stats(policy, root)

        def configs(tag: str) -> list[CollectConfig]:
            return [
                CollectConfig(
                    ckpt=ckpt,
                    stats=stats,
                    task=TASK,
                    suite=s,
                    episodes=episodes,
                    seed=seeds.suite(s),
                    out=root / tag / s,
                    workers=workers,
                    v_min=0.01,
                )
                for s in names
            ]

        start = time.perf_counter()
        for c in configs("alone"):
            collect_rollouts(c, progress=False)
        alone = time.perf_counter() - start
        start = time.perf_counter()
        collect_suites(configs("together"), progress=False)
        together = time.perf_counter() - start
        floor = raw(policy, configs("raw"))
    n = episodes * len(names)
    ideal = floor / workers
    print(
        f"\n{TASK}: {len(names)} suites x {episodes} episodes = {n} episodes, {workers} workers; "
        f"raw stepping {floor:.1f} s in one process ({floor / n:.2f} s per episode), so "
        f"{ideal:.1f} s on {workers} cores\n"
    )
    print("| collection | seconds | episodes/s | x raw on the cores |\n|---|---:|---:|---:|")
    for name, t in (("suite by suite", alone), ("together", together), ("raw", ideal)):
        print(f"| {name} | {t:.1f} | {n / t:.2f} | {t / ideal:.2f}x |")
    print(
        f"\ntogether / suite by suite: {alone / together:.2f}x faster; start-up and overhead "
        f"(time beyond raw on the cores): {alone - ideal:.1f} s suite by suite "
        f"({(alone - ideal) / alone:.0%}), {together - ideal:.1f} s together "
        f"({(together - ideal) / together:.0%})"
    )
    print(f"machine after: {machine_line()}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    main(args.episodes, args.workers)
