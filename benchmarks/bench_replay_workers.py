"""Replay on all cores: one process on every thread against one single-thread process per core.

The scores stage replays the sampling baselines (ACE, STAC, Diff: 32 samples per query) on
every stored episode. A replayed query's matmuls are small (rows of one replay block), and
torch's threads scale them poorly: on the project's 2-core AMD EPYC VM ``bench_replay``
measured 1.22x its floor on 1 thread but 1.99x on 2. Episodes are independent (each replays
from its own seed), so ``baselines.workers`` processes of one torch thread each can replay
them side by side instead. This measures, in one run, on the same episodes:

- **threads**: one process, torch on ``--cores`` threads, replaying every episode in turn
  (``baselines.workers = 1``, what the scores stage did);
- **processes**: ``--cores`` spawned processes of one thread each, the episodes spread over
  them, timed from the first submission to the last result (start-up excluded; it is timed
  apart, once per stage in the pipeline);

with the floor: the counted FLOPs of the replayed queries at the matmul peak measured on
``--cores`` threads. Both modes' scores are compared bit for bit. The policy has the default
architecture with random weights and the episodes PickCube's length (as ``bench_replay``).

Run: ``.venv/bin/python -m benchmarks.bench_replay_workers`` (about a minute on 2 cores;
``--episodes`` to replay more).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor

import torch

from benchmarks._timing import machine_line, matmul_peak
from benchmarks.bench_replay import DETECTORS, QUERIES, SAMPLES, build_policy, counted_flops
from vlafail_rl.data.replay import replay_scores
from vlafail_rl.data.rollouts import Episode

_POLICY = None


def episodes(policy, n: int) -> list[Episode]:
    """``n`` episodes of PickCube's length: random observations, the policy's own chunks."""
    gen = torch.Generator().manual_seed(1)
    out = []
    for k in range(n):
        obs = torch.randn(QUERIES, policy.config.obs_dim, generator=gen)
        chunks = policy.predict_action_chunk(obs, noise="fixed")
        out.append(Episode(k, k, True, {"observation": obs, "chunk": chunks}, {}))
    return out


def replay(policy, e: Episode) -> dict[str, torch.Tensor]:
    cell = torch.full((policy.config.action_dim,), 0.05)  # ACE's cell size: fixed, not fitted
    return replay_scores(policy, e, DETECTORS, SAMPLES, cell, seed=e.index)


def _start(policy) -> None:
    global _POLICY
    torch.set_num_threads(1)
    _POLICY = policy


def _replay_in_worker(e: Episode) -> dict[str, torch.Tensor]:
    return replay(_POLICY, e)


def main(cores: int = 2, n: int = 8) -> None:
    print(f"machine: {machine_line()}", flush=True)
    policy = build_policy()
    eps = episodes(policy, n)
    flops = sum(counted_flops(policy, SAMPLES).values()) * QUERIES * n
    peak = matmul_peak(cores)
    floor = flops / (peak * 1e9)

    torch.set_num_threads(cores)
    replay(policy, eps[0])  # warm-up
    start = time.perf_counter()
    threads = [replay(policy, e) for e in eps]
    t_threads = time.perf_counter() - start

    start = time.perf_counter()
    with ProcessPoolExecutor(cores, mp.get_context("spawn"), _start, (policy,)) as pool:
        list(pool.map(_replay_in_worker, eps[:cores]))  # start-up and warm-up, one each
        startup = time.perf_counter() - start
        start = time.perf_counter()
        procs = list(pool.map(_replay_in_worker, eps))
        t_procs = time.perf_counter() - start
    same = all(
        a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
        for a, b in zip(threads, procs, strict=True)
    )
    print(
        f"\n{n} episodes x {QUERIES} queries, {SAMPLES} samples, {', '.join(DETECTORS)}: "
        f"{flops / 1e9:.1f} GFLOP; {cores}-thread matmul peak {peak:.0f} GFLOP/s -> floor "
        f"{floor:.2f} s\n"
    )
    print("| mode | seconds | queries/s | x floor |\n|---|---:|---:|---:|")
    for name, t in (
        (f"1 process, {cores} threads", t_threads),
        (f"{cores} processes, 1 thread each", t_procs),
    ):
        print(f"| {name} | {t:.2f} | {QUERIES * n / t:.1f} | {t / floor:.2f}x |")
    print(
        f"\nprocesses / threads: {t_threads / t_procs:.2f}x faster; worker start-up "
        f"{startup:.1f} s (with one episode each); scores identical bit for bit: {same}"
    )
    print(f"machine after: {machine_line()}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cores", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=8)
    args = parser.parse_args()
    main(args.cores, args.episodes)
