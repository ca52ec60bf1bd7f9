"""A LeRobot VLA the LeRobot way, then vlafail on it: RGB demos -> a LeRobotDataset (one
instruction per episode, several paraphrases per task) -> lerobot's own training of one tiny
SmolVLA on every task -> one policy server per task (the same weights, that task's
instruction) -> the pipeline (fit LLMD -> calibration rollouts -> thresholds -> test rollouts
over every suite -> replayed baselines -> evaluate -> report) on the served checkpoints.

Runs from the main environment; the LeRobot steps run in ``.venv-lerobot`` (built by
``make setup``), because lerobot and the simulator's motion planner need different numpy
majors. The SmolVLA is built offline from lerobot's classes (no hub) and trained from random
weights on CPU, so expect a weak policy from a short run: the ID success per task is measured
through the server and printed, and the pipeline's report states it.

Usage::

    .venv/bin/python scripts/lerobot_fine_tune_then_fit.py --tasks PickCube PushCube \
        --demos 100 --steps 10000
    .venv/bin/python scripts/lerobot_fine_tune_then_fit.py --demo-root runs/demos-rgb \
        --no-pipeline   # train and measure ID success only
    .venv/bin/python scripts/lerobot_fine_tune_then_fit.py --tasks PushCube \
        --collect.calibration-rollouts 100 --docs docs/results-lerobot-pushcube.md
    .venv/bin/python scripts/lerobot_fine_tune_then_fit.py --obs-mode rgb+state \
        --out runs/lerobot-privileged   # the image plus the objects' poses in the state

Everything lands in ``--out``: ``demos/<task>`` (unless ``--demo-root``), ``lerobot/``
(the LeRobotDataset, the initial and trained checkpoints, per-task folders), ``policies/<task>``
(address folders and ``summary.json``) and ``pipeline/``. A rerun reuses every finished stage.
"""

from __future__ import annotations

import json
import logging
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import tyro

from vlafail_rl.data.demos import DemoConfig, generate_demos, load_dataset
from vlafail_rl.pipeline import PipelineConfig, run_pipeline
from vlafail_rl.pipeline.config import (
    BaselineSettings,
    CalibrationSettings,
    CollectSettings,
    DemoSettings,
)
from vlafail_rl.policies import load_chunked_policy
from vlafail_rl.report.publish import publish
from vlafail_rl.training.evaluate import evaluate_success

logger = logging.getLogger("lerobot_fine_tune_then_fit")
ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    tasks: tuple[str, ...] = ("PickCube", "PushCube")
    out: Path = Path("runs/lerobot")
    demo_root: Path | None = None
    """Existing RGB demo datasets <demo_root>/<task> (vlafail demos --obs-mode rgb)."""
    demos: int = 100
    demo_workers: int = 2
    obs_mode: Literal["rgb", "rgb+state"] = "rgb"
    """What the policy observes besides the image: the robot's own state (rgb), or the full
    state vector with the objects' poses (rgb+state, privileged)."""
    image_size: int = 64
    steps: int = 10000
    """lerobot-train steps."""
    batch_size: int = 16
    lr: float | None = None
    """Peak learning rate (None: SmolVLA's preset, 1e-4)."""
    width: int = 128
    """The tiny SmolVLM's width (the action expert's is 3/4 of it: the LLMD feature width)."""
    layers: int = 2
    patch_size: int = 16
    """The vision tower's patch side: (image_size / patch_size)^2 / 4 image tokens."""
    chunk_length: int = 16
    executed: int = 8
    seed: int = 0
    eval_episodes: int = 10
    """ID rollouts per task through the server (0: skip)."""
    pipeline: bool = True
    """Run the pipeline on the served policies after training."""
    collect: CollectSettings = field(
        default_factory=lambda: CollectSettings(calibration_rollouts=30, test_episodes=10)
    )
    calibration: CalibrationSettings = field(
        default_factory=lambda: CalibrationSettings(sizes=(20,))
    )
    baselines: BaselineSettings = field(
        default_factory=lambda: BaselineSettings(detectors=("ace", "stac"))
    )
    """Replayed baselines (Diff needs a flow loss the LeRobot adapter does not provide)."""
    seeds: int = 1
    wandb_mode: Literal["offline", "online", "disabled"] = "offline"
    lerobot_python: Path = ROOT / ".venv-lerobot" / "bin" / "python"
    server_threads: int = 1
    """torch threads of each policy server (the collection's workers share the cores)."""
    docs: Path | None = None
    """Publish the pipeline's report there (its figures beside it), as run_benchmark.py does."""
    preamble: Path | None = None
    """Markdown put above the published report (how the policy was made, the machine)."""
    command: str = ""
    """The command the published page gives to regenerate it (default: this run's)."""


def prepare(args: Args, demo_root: Path) -> dict[str, Path]:
    """Dataset, tiny SmolVLA and lerobot training, in the LeRobot environment."""
    if not args.lerobot_python.is_file():
        raise FileNotFoundError(
            f"no LeRobot environment at {args.lerobot_python}: run make setup (see README)"
        )
    cmd = [str(args.lerobot_python), "-m", "vlafail_rl.training.lerobot"]
    cmd += ["--demo-root", str(demo_root.resolve()), "--tasks", *args.tasks]
    cmd += ["--out", str((args.out / "lerobot").resolve()), "--steps", str(args.steps)]
    cmd += ["--batch-size", str(args.batch_size), "--width", str(args.width)]
    cmd += ["--layers", str(args.layers), "--chunk-length", str(args.chunk_length)]
    cmd += ["--executed", str(args.executed), "--image-size", str(args.image_size)]
    cmd += ["--patch-size", str(args.patch_size)]
    cmd += ["--seed", str(args.seed)] + ([] if args.lr is None else ["--lr", str(args.lr)])
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"the LeRobot steps failed (exit {proc.returncode}): {' '.join(cmd)}")
    return {t: Path(f) for t, f in json.loads(proc.stdout.strip().splitlines()[-1]).items()}


def serve(args: Args, folders: dict[str, Path]) -> dict[str, subprocess.Popen]:
    """``vlafail serve`` of each task's folder, started together; returns once every address
    folder is written."""
    servers, addresses = {}, {}
    for task, folder in folders.items():
        address = addresses[task] = args.out / "policies" / task / "checkpoint"
        (address / "config.json").unlink(missing_ok=True)
        servers[task] = subprocess.Popen(
            [
                *(str(args.lerobot_python), "-m", "vlafail_rl.cli.main", "serve"),
                *("--ckpt", str(folder), "--address", str(address), "--port", "0"),
                *("--threads", str(args.server_threads)),
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
        )
    deadline = time.time() + 180
    for task, address in addresses.items():
        while not (address / "config.json").is_file():
            if servers[task].poll() is not None or time.time() > deadline:
                for proc in servers.values():
                    proc.kill()
                raise RuntimeError(f"vlafail serve of {folders[task]} did not start")
            time.sleep(0.2)
    return servers


def measured_before(path: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """``summary`` with the ID success an earlier run measured and wrote to ``path``, where
    that run had this very checkpoint and training (a rerun without evaluation, e.g. to run
    the pipeline, must not erase it); else ``summary`` as it is."""
    had = json.loads(path.read_text()) if path.is_file() else {}
    if any(had.get(k) != v for k, v in summary.items()):
        return summary
    return {**summary, **{k: had[k] for k in ("id_success", "eval_episodes") if k in had}}


def run(args: Args, servers: dict[str, subprocess.Popen]) -> dict[str, Any]:
    """Every stage; the policy servers it starts go into ``servers`` (the caller stops them)."""
    demo_root = args.demo_root or args.out / "demos"
    if args.demo_root is None:
        for task in args.tasks:
            generate_demos(
                DemoConfig(
                    task=task,
                    num=args.demos,
                    out_dir=demo_root / task,
                    workers=args.demo_workers,
                    obs_mode=args.obs_mode,
                    image_size=args.image_size,
                )
            )
    folders = prepare(args, demo_root)
    record = args.out / "lerobot" / "train" / "vlafail_train.json"  # lerobot-train's wall time
    train_seconds = json.loads(record.read_text())["seconds"] if record.is_file() else None
    servers.update(serve(args, folders))
    summaries: dict[str, Any] = {}
    for task in args.tasks:
        address = args.out / "policies" / task / "checkpoint"
        summary: dict[str, Any] = {"checkpoint": str(folders[task])}
        summary["train_seconds"] = train_seconds
        path = address.parent / "summary.json"
        if not args.eval_episodes:
            summary = measured_before(path, summary)
        if args.eval_episodes:
            policy, _ = load_chunked_policy(address)
            rate = evaluate_success(policy, task, "id", args.eval_episodes)  # from a0*
            policy.close()
            summary["id_success"] = rate.rate
            summary["eval_episodes"] = args.eval_episodes
            print(f"{task}: ID success {summary['id_success']:.0%}", flush=True)
        path.write_text(json.dumps(summary, indent=2) + "\n")
        summaries[task] = summary
    if not args.pipeline:
        return {"summaries": summaries}
    num = min(load_dataset(demo_root / t)[1]["num_episodes"] for t in args.tasks)
    cfg = PipelineConfig(
        tasks=tuple(args.tasks),
        run_dir=args.out / "pipeline",
        obs_mode=args.obs_mode,
        image_size=args.image_size,
        demo_root=demo_root,
        ckpt_root=args.out / "policies",
        seed=args.seed,
        seeds=args.seeds,
        wandb_mode=args.wandb_mode,
        demos=DemoSettings(num=num),
        collect=args.collect,
        calibration=args.calibration,
        baselines=args.baselines,
    )
    result = run_pipeline(cfg)
    print(f"Report: {result['report']['markdown']}\n        {result['report']['html']}")
    if args.docs is not None:
        preamble = args.preamble.read_text() if args.preamble is not None else ""
        this = shlex.join(["scripts/lerobot_fine_tune_then_fit.py", *sys.argv[1:]])
        command = args.command or this
        report = Path(result["report"]["markdown"])
        docs = publish(report, args.docs, command, preamble, by="scripts/" + Path(__file__).name)
        print(f"Published: {docs}")
    return {"summaries": summaries, "report": result["report"]}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = tyro.cli(Args, args=argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    servers: dict[str, subprocess.Popen] = {}
    try:
        return run(args, servers)
    finally:
        for proc in servers.values():
            proc.terminate()
            proc.wait(timeout=30)


if __name__ == "__main__":
    main()
