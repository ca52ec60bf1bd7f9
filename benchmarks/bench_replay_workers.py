"""Replay in one-thread worker processes against one process on every thread, side by side.

The scores stages replay the baselines (ACE, STAC, Diff) episode by episode. On a 2-core
machine the policy's thin matmuls (a replay block is 64 samples x 18 tokens = 1152 rows by
128-512 columns) run closer to the matmul peak on one thread each than split over two threads
in one process, so ``baselines.workers = W`` replays the episodes in ``W`` processes of one
torch thread each (``vlafail_rl/pipeline/stages/scores.py``). This measures, on
``benchmarks/bench_replay.py``'s random-weight policy of the default architecture and its
PickCube-length episode (12 queries, 32 samples):

- the wall time of replaying ``--episodes`` episodes (each its own seed) in this process at
  ``--threads`` threads, and in ``--workers`` processes at one thread each, forked from the
  collectors' fork server as the pipeline's are (started before the timing; each round
  submits every episode and waits for the last), best of interleaved rounds;
- both against the floor: the FLOPs of the replayed queries at the matmul peak of
  ``--threads`` threads (bench_replay's (b): square matmuls and the policy's own shapes);
- the scores of both, asserted equal bit for bit.

Run: ``.venv/bin/python -m benchmarks.bench_replay_workers`` (about 2 minutes on an idle
2-core machine; ``--rounds 2`` for a quicker, noisier run).
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import torch

from benchmarks._timing import machine_line
from benchmarks.bench_replay import (
    DETECTORS,
    QUERIES,
    SAMPLES,
    build_policy,
    counted_flops,
    make_episode,
    matmul_throughput,
)
from vlafail_rl.data.replay import replay_scores
from vlafail_rl.detectors import ace_cell_size
from vlafail_rl.policies.flow import REPLAY_BLOCK

_STATE: dict[str, Any] = {}


def _setup() -> tuple[Any, Any, torch.Tensor]:
    policy = build_policy()
    episode = make_episode(policy, QUERIES)
    return policy, episode, ace_cell_size(episode.steps["chunk"], 0.1)


def _init_worker() -> None:
    torch.set_num_threads(1)
    _STATE["setup"] = _setup()


def _replay(seed: int) -> dict[str, Any]:
    policy, episode, cell = _STATE["setup"]
    scores = replay_scores(policy, episode, DETECTORS, SAMPLES, cell, seed=seed)
    return {k: v.numpy() for k, v in scores.items()}


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    from vlafail_rl.data.collectors import worker_context

    print(f"machine: {machine_line()}; load average before: {os.getloadavg()[0]:.2f}")
    policy, episode, cell = _setup()
    flops = sum(counted_flops(policy, SAMPLES).values())
    previous = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    rows = REPLAY_BLOCK * (policy.config.obs_tokens + policy.config.chunk_length)
    peak = max(matmul_throughput(rows, policy.config.width, rounds=5).values())
    seeds = list(range(args.episodes))
    queries = args.episodes * QUERIES
    floor = queries * flops / (peak * 1e9)

    def in_process() -> list[dict[str, Any]]:
        out = []
        for s in seeds:
            scores = replay_scores(policy, episode, DETECTORS, SAMPLES, cell, seed=s)
            out.append({k: v.numpy() for k, v in scores.items()})
        return out

    best = {"in process": float("inf"), "workers": float("inf")}
    try:
        with ProcessPoolExecutor(
            args.workers, mp_context=worker_context(), initializer=_init_worker
        ) as pool:
            list(pool.map(_replay, range(args.workers)))  # started and warm
            for _ in range(args.rounds):
                start = time.perf_counter()
                alone = in_process()
                best["in process"] = min(best["in process"], time.perf_counter() - start)
                start = time.perf_counter()
                pooled = list(pool.map(_replay, seeds))
                best["workers"] = min(best["workers"], time.perf_counter() - start)
                for a, b in zip(alone, pooled, strict=True):
                    assert all((a[k] == b[k]).all() for k in DETECTORS), "scores differ"
    finally:
        torch.set_num_threads(previous)

    print(
        f"{args.episodes} episodes x {QUERIES} queries x {SAMPLES} samples, "
        f"{flops / 1e9:.3f} GFLOP per query; matmul peak at {args.threads} threads "
        f"{peak:.0f} GFLOP/s -> floor {floor / queries * 1e3:.1f} ms per query"
    )
    print("| replay | ms per query | vs the floor | speed-up |")
    print("|---|---:|---:|---:|")
    for name, label in (
        ("in process", f"one process, {args.threads} threads"),
        ("workers", f"{args.workers} processes, 1 thread each"),
    ):
        sec = best[name]
        print(
            f"| {label} | {sec / queries * 1e3:.1f} | {sec / floor:.2f}x "
            f"| {best['in process'] / sec:.2f}x |"
        )
    print(f"scores equal bit for bit; load average after: {os.getloadavg()[0]:.2f}")
    return best


if __name__ == "__main__":
    main()
