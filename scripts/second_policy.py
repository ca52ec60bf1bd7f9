"""A second policy through the interface alone: demos -> train an MLP flow policy -> the
pipeline (fit LLMD -> calibration rollouts -> thresholds -> test rollouts -> replayed
baselines -> evaluate -> report) on its checkpoint.

The policy is :class:`~vlafail_rl.policies.MLPFlowPolicy`, which shares no code with the
project's transformer policy; from training on, the only thing handed over is the checkpoint
path. The pipeline reads it through :func:`~vlafail_rl.policies.load_chunked_policy` (the
``vlafail-mlp-flow`` format), from ``--ckpt-root`` (``<out>/policies/<task>/checkpoint``,
with its ``summary.json`` beside it), and the demos from ``--demo-root``. Swap the training
call for your own policy's: anything whose checkpoint format is registered
(``register_policy_format``, see docs/policies.md) goes through the same way.

Usage::

    .venv/bin/python scripts/second_policy.py --task PushCube --demos 100 --steps 2000
    .venv/bin/python scripts/second_policy.py --demo-root runs/demos --task PickCube \
        --collect.calibration-rollouts 60 --calibration.cp-alpha 0.1 --baselines.samples 16

Everything lands in ``--out``: ``demos/<task>`` (unless ``--demo-root``),
``policies/<task>/{checkpoint,summary.json}`` and ``pipeline/`` (the pipeline's run folder:
every stage cached, the report under ``pipeline/report/``). A rerun with the same arguments
reuses the trained policy and every cached stage.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
import tyro

from vlafail_rl.data.demos import DemoConfig, generate_demos, load_dataset
from vlafail_rl.envs import ChunkConfig, ManiSkillEnv
from vlafail_rl.pipeline import PipelineConfig, run_pipeline
from vlafail_rl.pipeline.config import (
    ACCSettings,
    BaselineSettings,
    CalibrationSettings,
    CollectSettings,
    DemoSettings,
    LLMDSettings,
)
from vlafail_rl.policies import PolicyActor, load_chunked_policy
from vlafail_rl.report.tables import main_tables
from vlafail_rl.training import train_mlp_flow

logger = logging.getLogger("second_policy")


@dataclass
class Args:
    task: str = "PushCube"
    out: Path = Path("runs/second-policy")
    """Everything lands here: demos/, policies/<task>/ (checkpoint), pipeline/ (report)."""
    demo_root: Path | None = None
    """Use the existing dataset <demo_root>/<task> (from `vlafail demos`) instead of generating."""
    demos: int = 100
    """Demos generated (without --demo-root)."""
    demo_workers: int = 1
    steps: int = 2000
    """Training steps of the MLP flow policy (AdamW, warm-up + cosine)."""
    batch_size: int = 256
    lr: float = 1e-3
    warmup: int = 100
    hidden: int = 512
    """Width of the chunk-mixing MLP."""
    feature_dim: int = 64
    """F, the per-token feature width (the LLMD feature dimension)."""
    chunk_length: int = 16
    executed: int = 8
    flow_steps: int = 10
    seed: int = 0
    threads: int = 1
    """torch threads while training (0: torch's default)."""
    eval_episodes: int = 10
    """ID rollouts measuring the trained policy's success (0: skip; the report shows -)."""
    collect: CollectSettings = field(
        default_factory=lambda: CollectSettings(calibration_rollouts=40, test_episodes=20)
    )
    calibration: CalibrationSettings = field(
        default_factory=lambda: CalibrationSettings(sizes=(20,))
    )
    baselines: BaselineSettings = field(default_factory=BaselineSettings)
    llmd: LLMDSettings = field(default_factory=LLMDSettings)
    acc: ACCSettings = field(default_factory=ACCSettings)
    seeds: int = 1
    """Repeats of the seed-dependent stages (LLMD's a0*, baseline sampling)."""
    ablations: bool = True
    figures: bool = True
    wandb_mode: Literal["offline", "online", "disabled"] = "offline"


def _policy_settings(args: Args, data: Path) -> dict[str, Any]:
    """What the trained checkpoint depends on (a rerun with the same reuses it)."""
    keys = ("steps", "batch_size", "lr", "warmup", "hidden", "feature_dim", "chunk_length")
    keys += ("executed", "flow_steps", "seed", "eval_episodes")
    dataset = hashlib.sha256((data / "dataset.json").read_bytes()).hexdigest()[:16]
    return {"data": str(data.resolve()), "dataset": dataset, **{k: getattr(args, k) for k in keys}}


def id_success(ckpt: Path, task: str, episodes: int, seed: int = 10_000) -> float:
    """Success rate over ``episodes`` ID rollouts from ``a0*``, through the protocol only."""
    policy, _ = load_chunked_policy(ckpt)
    env = ManiSkillEnv(
        task, "id", chunk=ChunkConfig(policy.chunk_length, policy.executed), seed=seed
    )
    actor = PolicyActor(policy, noise="fixed", features=False)
    wins = 0
    try:
        for _ in range(episodes):
            td = env.reset()
            for _ in range(env.horizon // policy.executed):
                td = env.step(actor(td))["next"]
            wins += int(torch.as_tensor(td["success"]).reshape(-1)[0])
    finally:
        env.close()
    return wins / episodes


def train_policy(args: Args, data: Path, root: Path) -> dict[str, Any]:
    """Trains (or reuses) the MLP flow policy at ``<root>/<task>``; returns its summary."""
    run = root / args.task
    settings = _policy_settings(args, data)
    summary_path = run / "summary.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        if summary.get("settings") == settings and (run / "checkpoint").is_dir():
            logger.info("reusing the trained policy %s", run / "checkpoint")
            return {**summary, "checkpoint": str(run / "checkpoint")}  # where it is now
    summary = train_mlp_flow(
        data,
        run,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup=args.warmup,
        seed=args.seed,
        threads=args.threads,
        arch={
            "hidden": args.hidden,
            "feature_dim": args.feature_dim,
            "chunk_length": args.chunk_length,
            "executed": args.executed,
            "flow_steps": args.flow_steps,
        },
    )
    if args.eval_episodes:
        summary["id_success"] = id_success(run / "checkpoint", args.task, args.eval_episodes)
        summary["eval_episodes"] = args.eval_episodes
    summary["settings"] = settings
    # the pipeline's train stage reads id_success and train_seconds from here
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = tyro.cli(Args, args=argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.demo_root is not None:
        demo_root = Path(args.demo_root)
    else:
        demo_root = args.out / "demos"
        generate_demos(
            DemoConfig(
                task=args.task,
                num=args.demos,
                out_dir=demo_root / args.task,
                workers=args.demo_workers,
            )
        )
    data = demo_root / args.task
    _, doc = load_dataset(data)
    summary = train_policy(args, data, args.out / "policies")
    success = summary.get("id_success")
    print(
        f"MLP flow policy {summary['checkpoint']} (fingerprint {summary['fingerprint']}): "
        f"{summary['train_steps']} steps in {summary['train_seconds']:.0f} s, loss "
        f"{summary['first_loss']:.3f} -> {summary['last_loss']:.3f}, ID success "
        + ("not measured" if success is None else f"{success:.0%}")
    )
    cfg = PipelineConfig(
        tasks=(args.task,),
        run_dir=args.out / "pipeline",
        demo_root=demo_root,
        ckpt_root=args.out / "policies",
        seed=args.seed,
        seeds=args.seeds,
        ablations=args.ablations,
        figures=args.figures,
        wandb_mode=args.wandb_mode,
        demos=DemoSettings(num=doc["num_episodes"]),
        llmd=args.llmd,
        acc=args.acc,
        collect=args.collect,
        calibration=args.calibration,
        baselines=args.baselines,
    )
    result = run_pipeline(cfg)
    metrics = Path(result["runs"][0]["metrics"]["path"])
    for table in main_tables([json.loads(metrics.read_text())]):
        print(table.to_markdown() + "\n")
    print(f"Report: {result['report']['markdown']}\n        {result['report']['html']}")
    return {
        "summary": summary,
        "pipeline": asdict(cfg),
        "metrics": str(metrics),
        "report": result["report"],
        "events": result["events"],
    }


if __name__ == "__main__":
    main()
