"""Scored-collection throughput: FAIL's overhead, the online baselines, and worker scaling.

Side by side in one run, on the real simulator (PickCube, 16/8 chunks) with a policy of the
default architecture (width 128, depth 3, K = 10), ``fixed`` noise:

- raw: policy + env, no failure detection;
- FAIL: + LLMDScore, ACCScore and FailureMonitor (target: <= 1.03x raw wall time);
- each baseline online at 32 samples per query, with its transform
  (:class:`~vlafail_rl.transforms.ACEScore`, :class:`~vlafail_rl.transforms.STACScore`,
  :class:`~vlafail_rl.transforms.DiffScore`);
- whole scored collections (:func:`~vlafail_rl.data.rollouts.collect_rollouts`, LLMD + ACC)
  with 1 and 2 process workers (and 2 Ray workers if Ray is installed), episodes per second
  including start-up (spawning workers, building envs).

The loop timings are the best of interleaved repeats (the machine may be shared: compare the
ratios, not the absolute numbers).

Run: ``.venv/bin/python -m benchmarks.bench_collect``.
"""

from __future__ import annotations

import importlib.util
import logging
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torchrl.envs import Compose, EnvBase, TransformedEnv

from benchmarks._policy import save_with_stats
from vlafail_rl.calibration import calibrate
from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts
from vlafail_rl.detectors import LLMDStatistics, ace_cell_size
from vlafail_rl.envs import ChunkConfig, ManiSkillEnv
from vlafail_rl.policies import (
    FlowPolicy,
    FlowPolicyActor,
    FlowPolicyConfig,
    Normalizer,
)
from vlafail_rl.transforms import (
    ACCScore,
    ACEScore,
    DiffScore,
    FailureMonitor,
    LLMDScore,
    STACScore,
)

QUERIES = 48
REPEATS = 3
SAMPLES = 32
EPISODES = 4


def run(env: EnvBase, actor: Callable) -> float:
    """Wall time of ``QUERIES`` policy queries (each executing 8 env steps)."""
    td = env.reset()
    start = time.perf_counter()
    for _ in range(QUERIES):
        td = env.step(actor(td))["next"]
    return time.perf_counter() - start


def collection(ckpt: Path, stats: Path, workers: int, backend: str, out: Path) -> float:
    """Episodes per second of a fresh scored collection (start-up included)."""
    cfg = CollectConfig(
        ckpt=ckpt, stats=stats, episodes=EPISODES, workers=workers, backend=backend, out=out
    )
    start = time.perf_counter()
    collect_rollouts(cfg, progress=False)
    return EPISODES / (time.perf_counter() - start)


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=42, action_dim=4)
    policy = FlowPolicy(cfg, Normalizer.fit(torch.randn(256, 42), torch.randn(256, 4) * 0.3)).eval()
    stats = LLMDStatistics.fit([policy.last_layer_features(torch.randn(2048, 42))])
    ts = calibrate({"llmd": [[1e9]], "acc": [[1e9]]}, alpha=0.5)
    cell = ace_cell_size(torch.randn(1024, 4) * 0.3, 0.1)

    def make() -> ManiSkillEnv:
        return ManiSkillEnv("PickCube", chunk=ChunkConfig(16, 8), seed=0, episode_length=10**6)

    raw_actor = FlowPolicyActor(policy, noise="fixed", features=False)
    fail_actor = FlowPolicyActor(policy, noise="fixed", features=True)
    setups = {
        "raw": (make(), raw_actor),
        "FAIL (LLMD+ACC+monitor)": (
            TransformedEnv(
                make(), Compose(LLMDScore(stats), ACCScore(executed=8), FailureMonitor(ts))
            ),
            fail_actor,
        ),
        f"ACE x{SAMPLES} online": (
            TransformedEnv(make(), ACEScore(policy, cell, samples=SAMPLES)),
            raw_actor,
        ),
        f"STAC x{SAMPLES} online": (
            TransformedEnv(make(), STACScore(policy, samples=SAMPLES)),
            raw_actor,
        ),
        f"Diff x{SAMPLES} online": (
            TransformedEnv(make(), DiffScore(policy, samples=SAMPLES)),
            raw_actor,
        ),
    }
    best = dict.fromkeys(setups, float("inf"))
    for _ in range(REPEATS):  # interleaved repeats, best of each
        for name, (env, actor) in setups.items():
            best[name] = min(best[name], run(env, actor))
    for env, _ in setups.values():
        env.close()
    raw = best["raw"]
    print(
        f"collect loop, {QUERIES} queries x 8 env steps, best of {REPEATS} "
        f"(torch threads: {torch.get_num_threads()}):"
    )
    for name, t in best.items():
        print(
            f"  {name:<26s} {QUERIES / t:6.2f} queries/s  {t / QUERIES * 1e3:7.1f} ms/query  "
            f"{t / raw:6.3f}x raw"
        )
    over = best["FAIL (LLMD+ACC+monitor)"] / raw
    print(f"  FAIL ratio {over:.3f}x (target <= 1.03x: {'OK' if over <= 1.03 else 'OVER'})")

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        save_with_stats(policy, root)
        runs = [("process", 1), ("process", 2)]
        if importlib.util.find_spec("ray") is not None:
            runs.append(("ray", 2))
        rates = {}
        for backend, w in runs:
            out = root / f"{backend}-{w}"
            rates[backend, w] = collection(
                root / "ckpt", root / "stats.safetensors", w, backend, out
            )
        print(
            f"scored collection (collect_rollouts), {EPISODES} PickCube episodes, start-up incl.:"
        )
        base = rates["process", 1]
        for (backend, w), rate in rates.items():
            print(
                f"  {backend:<7s} x{w} workers  {rate:5.2f} episodes/s  {rate / base:5.2f}x "
                "1 process worker"
            )


if __name__ == "__main__":
    main()
