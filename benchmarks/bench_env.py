"""ManiSkillEnv speed, as ratios measured side by side in one run.

1. Wrapper overhead: control steps/s of ManiSkillEnv (TorchRL, one action per step and with
   16/8 chunks) against the raw ManiSkill gymnasium env stepping the same actions
   (target: overhead <= 10%).
2. Worker speed-up on this 2-core machine: ParallelEnv with 2 worker processes against one
   env, and TorchRL's MultiSyncCollector with 2 workers against a single-process Collector,
   all collecting chunked steps with random chunks.
3. Reset cost: a ManiSkillEnv reset (which rebuilds the scene, so that no episode depends on
   the ones before, and repeats the seeded reset after one physics step,
   so that contacts are the new episode's) against a plain ManiSkill reset of the same env.

Run: ``make bench`` or ``.venv/bin/python -m benchmarks.bench_env``.
"""

from __future__ import annotations

import functools
import time

import gymnasium as gym
import torch
from torchrl.envs import ParallelEnv

from vlafail_rl.envs import ChunkConfig, ManiSkillEnv, get_task, register_tasks

STEPS = 400
TASK = "PickCube"


def actions(n: int, dim: int) -> torch.Tensor:
    return torch.rand(n, dim, generator=torch.Generator().manual_seed(0)) * 2 - 1


def raw_rate() -> float:
    register_tasks()
    spec = get_task(TASK)
    env = gym.make(
        spec.env_id,
        obs_mode="state",
        control_mode=spec.control_mode,
        sim_backend="physx_cpu",
        render_backend="none",
        max_episode_steps=10**9,
    ).unwrapped
    env.reset(seed=0)
    acts = actions(STEPS, 4)
    start = time.perf_counter()
    for a in acts:
        env.step(a)
    rate = STEPS / (time.perf_counter() - start)
    env.close()
    return rate


def wrapper_rate(chunked: bool) -> float:
    chunk = ChunkConfig(16, 8) if chunked else None
    env = ManiSkillEnv(TASK, chunk=chunk, seed=0, episode_length=10**6)
    td = env.reset()
    n_queries = STEPS // 8 if chunked else STEPS
    acts = actions(n_queries * 16, 4).reshape(n_queries, 16, 4) if chunked else actions(STEPS, 4)
    start = time.perf_counter()
    for a in acts:
        td["action"] = a
        td = env.step(td)["next"]
    rate = (n_queries * 8 if chunked else STEPS) / (time.perf_counter() - start)
    env.close()
    return rate


def parallel_rate(workers: int) -> float:
    make = functools.partial(ManiSkillEnv, TASK, chunk=ChunkConfig(16, 8), episode_length=10**6)
    env = ParallelEnv(workers, make, num_sub_threads=1) if workers > 1 else make()
    env.set_seed(0)
    td = env.reset()
    queries = STEPS // 4
    shape = (*env.batch_size, 16, 4)
    for _ in range(5):  # warm-up: worker start-up is not throughput
        td["action"] = torch.zeros(shape)
        td = env.step(td)["next"]
    start = time.perf_counter()
    for k in range(queries):
        td["action"] = torch.rand(shape, generator=torch.Generator().manual_seed(k)) * 2 - 1
        td = env.step(td)["next"]
    rate = queries * 8 * max(workers, 1) / (time.perf_counter() - start)
    env.close()
    return rate


def collector_rate(workers: int) -> float:
    """Chunked control steps/s of TorchRL collectors (random policy) with 1 or N workers."""
    from torchrl.collectors import Collector, MultiSyncCollector

    make = functools.partial(ManiSkillEnv, TASK, chunk=ChunkConfig(16, 8), seed=0)
    queries = STEPS // 2
    if workers == 1:
        col = Collector(make, None, frames_per_batch=queries // 4, total_frames=queries)
    else:
        col = MultiSyncCollector(
            [make] * workers, None, frames_per_batch=queries // 4, total_frames=queries
        )
    it = iter(col)
    next(it)  # start-up and the first batch are not throughput
    start = time.perf_counter()
    frames = sum(batch.numel() for batch in it)
    rate = frames * 8 / (time.perf_counter() - start)
    col.shutdown()
    return rate


def reset_times(resets: int = 100) -> tuple[float, float]:
    """Seconds per reset: plain ``env.reset(seed)`` and ``reset_with_fresh_contacts``."""
    from benchmarks._timing import interleaved
    from vlafail_rl.envs import reset_with_fresh_contacts

    env = ManiSkillEnv(TASK, seed=0)
    raw = env._env  # the ManiSkill env the wrapper holds
    seeds = range(resets)
    best = interleaved(
        {
            "plain": lambda: [raw.reset(seed=s) for s in seeds],
            "fresh contacts": lambda: [reset_with_fresh_contacts(raw, seed=s) for s in seeds],
        },
        rounds=3,
    )
    env.close()
    return best["plain"] / resets, best["fresh contacts"] / resets


def main() -> None:
    torch.set_num_threads(1)
    plain, fresh = reset_times()
    print(
        f"env: reset {plain * 1e3:.1f} ms plain, {fresh * 1e3:.1f} ms with fresh contacts "
        f"({fresh / plain:.2f}x)"
    )
    rates = {"raw": [], "wrapper": [], "wrapper_chunked": []}
    for _ in range(3):  # interleaved repeats; best of each
        rates["raw"].append(raw_rate())
        rates["wrapper"].append(wrapper_rate(False))
        rates["wrapper_chunked"].append(wrapper_rate(True))
    best = {k: max(v) for k, v in rates.items()}
    over = 1 - best["wrapper"] / best["raw"]
    over_c = 1 - best["wrapper_chunked"] / best["raw"]
    print(
        f"env: raw ManiSkill {best['raw']:.0f} steps/s, ManiSkillEnv {best['wrapper']:.0f} "
        f"steps/s (overhead {over:.1%}), chunked 16/8 {best['wrapper_chunked']:.0f} steps/s "
        f"(overhead {over_c:.1%}); target <= 10%: {'OK' if max(over, over_c) <= 0.10 else 'OVER'}"
    )
    one, two = parallel_rate(1), parallel_rate(2)
    print(
        f"env: 1 env {one:.0f} steps/s, ParallelEnv(2) {two:.0f} steps/s: speed-up {two / one:.2f}x"
    )
    c1, c2 = collector_rate(1), collector_rate(2)
    print(
        f"env: Collector 1 worker {c1:.0f} steps/s, MultiSyncCollector 2 workers {c2:.0f} "
        f"steps/s: speed-up {c2 / c1:.2f}x"
    )


if __name__ == "__main__":
    main()
