"""Collect scored rollouts in batch the way a user writes it, and react to FAIL's alarm.

The env gets vlafail's transforms, built from the thresholds file so that ACC runs with the
settings the thresholds were calibrated with (``scored_transforms``); TorchRL's collector does
the rest. Once FAIL's latched alarm
fires in an env, the reaction below makes the robot hold position (zero motion, gripper as
last commanded) for the rest of that episode; swap ``HoldOnAlarm`` for your own code (page a
human, switch to a fallback controller).

Usage::

    .venv/bin/python scripts/collect_scored.py --ckpt runs/train/PickCube/checkpoint \
        --stats runs/train/PickCube/checkpoint/llmd_stats.safetensors \
        --thresholds runs/rollouts/PickCube-calib/thresholds.json --suite layout --queries 48
"""

from __future__ import annotations

import argparse
import functools

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector

from vlafail_rl.calibration import ThresholdSet
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.envs import ChunkConfig, get_task
from vlafail_rl.envs import make_env as make_suite_env
from vlafail_rl.policies import FlowPolicyActor, load_policy
from vlafail_rl.transforms import scored_transforms


class HoldOnAlarm(TensorDictModuleBase):
    """Wraps the policy: after FAIL's latched alarm, command a stationary chunk instead."""

    def __init__(self, actor: FlowPolicyActor, latched_key: str = "fail_alarm_latched") -> None:
        super().__init__()
        self.actor = actor
        self.latched_key = latched_key
        self.in_keys = [*actor.in_keys, latched_key]
        self.out_keys = actor.out_keys

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.actor(td)
        latched = td.get(self.latched_key, None)
        if latched is not None and bool(latched.any()):
            chunk = td["action"].clone()
            hold = torch.zeros_like(chunk)
            hold[..., -1] = chunk[..., :1, -1]  # keep the gripper as commanded now
            mask = latched.reshape(*latched.shape[:-1], 1, 1)
            td["action"] = torch.where(mask, hold, chunk)
        return td


def make_env(
    task: str,
    suite: str,
    chunk: ChunkConfig,
    stats: LLMDStatistics,
    thresholds: ThresholdSet,
    seed: int,
):
    """The task's env with LLMD, ACC and FAIL built from the thresholds: ACC's settings are
    the ones they were calibrated with, and the statistics must be the calibration's."""
    env = make_suite_env(task, suite, chunk=chunk, seed=seed)  # with the suite's perturbations
    return env.append_transform(scored_transforms(thresholds, stats))


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--stats", required=True)
    parser.add_argument("--thresholds", required=True)
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--suite", default="id")
    parser.add_argument("--queries", type=int, default=48, help="policy queries to collect")
    parser.add_argument("--seed", type=int, default=0, help="base seed of the episodes")
    args = parser.parse_args(argv)
    policy, meta = load_policy(args.ckpt)
    task = get_task(args.task).name
    ts = ThresholdSet.load(  # loaded and checked once; the env maker gets the objects
        args.thresholds,
        expected={"checkpoint": meta["fingerprint"], "task": task},
        require=["llmd", "acc"],
    )
    stats = LLMDStatistics.load(args.stats)
    chunk = ChunkConfig(policy.config.chunk_length, int(ts.acc_settings()["executed"]))
    make = functools.partial(make_env, args.task, args.suite, chunk, stats, ts, args.seed)
    collector = Collector(
        make,
        HoldOnAlarm(FlowPolicyActor(policy)),
        frames_per_batch=args.queries,
        total_frames=args.queries,
    )
    for batch in collector:
        nxt = batch["next"]
        ends = nxt["done"].reshape(-1)
        summary = {
            "queries": batch.numel(),
            "alarm_rate": nxt["fail_alarm"].float().mean().item(),
            "episodes": int(ends.sum()),
            "episodes_alarmed": int(nxt["fail_alarm_latched"].reshape(-1)[ends].sum()),
            "mean_llmd": nxt["llmd_score"].mean().item(),
            "mean_acc": nxt["acc_score"].mean().item(),
        }
        print(summary)
    collector.shutdown()
    return summary


if __name__ == "__main__":
    main()
