"""Fine-tuning a LeRobot VLA the LeRobot way: ``lerobot-train`` on a LeRobotDataset.

Runs in the LeRobot environment (``.venv-lerobot``). :func:`fine_tune_lerobot` starts
lerobot's own training script (``lerobot.scripts.lerobot_train``, the ``lerobot-train``
command) from a checkpoint folder (a tiny SmolVLA from
:func:`vlafail_rl.policies.lerobot_tiny.build_tiny_smolvla`, or any pi0 / pi05 / SmolVLA
folder) on CPU, offline, without W&B or the hub. It then makes the trained
``pretrained_model`` folder self-contained for vlafail with :func:`finish_checkpoint`: the
SmolVLA backbone config copied in, and the sidecar (instruction, R, the seed of ``a0*``).
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["fine_tune_lerobot", "finish_checkpoint"]

logger = logging.getLogger(__name__)

TRAIN_RECORD = "vlafail_train.json"
"""Written beside lerobot's checkpoints: the training's wall time, steps and command."""


def fine_tune_lerobot(
    init: str | Path,
    dataset: str | Path,
    out: str | Path,
    *,
    steps: int,
    batch_size: int = 8,
    lr: float | None = None,
    seed: int = 0,
    device: str = "cpu",
    repo_id: str = "vlafail/maniskill-demos",
    log_freq: int = 50,
    extra: tuple[str, ...] = (),
) -> Path:
    """Trains ``init`` on the LeRobotDataset at ``dataset`` with ``lerobot-train``; returns
    the trained ``pretrained_model`` folder (under ``out/checkpoints/last``). ``extra`` are
    further ``lerobot-train`` arguments (``--policy.train_expert_only=false``, ...).

    Raises:
        RuntimeError: naming the command, when lerobot's training fails.
    """
    init, dataset, out = Path(init).resolve(), Path(dataset).resolve(), Path(out).resolve()
    if steps < 1 or batch_size < 1:
        raise ValueError(f"steps and batch_size must be >= 1, got {steps}, {batch_size}")
    args = [
        f"--policy.path={init}",
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={dataset}",
        f"--output_dir={out}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--seed={seed}",
        f"--save_freq={steps}",
        f"--log_freq={log_freq}",
        "--num_workers=0",
        "--trackio.enable=false",
    ]
    vlm = json.loads((init / "config.json").read_text()).get("vlm_model_name")
    if isinstance(vlm, str) and (init / vlm).is_dir():  # the tiny backbone config, by path
        args.append(f"--policy.vlm_model_name={init / vlm}")
    if lr is not None:
        args.append(f"--policy.optimizer_lr={lr}")
    args += list(extra)
    cmd = [sys.executable, "-m", "lerobot.scripts.lerobot_train", *args]
    logger.info("fine-tuning with lerobot: %s", " ".join(cmd))
    start = time.time()
    proc = subprocess.run(cmd, env=_offline_env())
    if proc.returncode != 0:
        raise RuntimeError(f"lerobot's training failed (exit {proc.returncode}): {' '.join(cmd)}")
    trained = out / "checkpoints" / "last" / "pretrained_model"
    if not (trained / "model.safetensors").is_file():
        raise RuntimeError(f"lerobot's training wrote no checkpoint at {trained}")
    record = {"seconds": time.time() - start, "steps": steps, "batch_size": batch_size}
    record["command"] = cmd
    (out / TRAIN_RECORD).write_text(json.dumps(record, indent=2) + "\n")
    return trained


def finish_checkpoint(
    trained: str | Path,
    init: str | Path,
    instruction: str,
    executed: int | None = None,
    noise_seed: int = 0,
    obs_mode: str = "rgb",
) -> Path:
    """Makes a trained LeRobot checkpoint load in vlafail from anywhere: copies the backbone
    config of ``init`` (a tiny SmolVLA's ``vlm/``) in, points the config at it, and writes the
    sidecar with ``instruction``. Returns ``trained``."""
    from vlafail_rl._io import atomic_write_text
    from vlafail_rl.policies.lerobot import SIDECAR, write_sidecar

    trained, init = Path(trained), Path(init)
    config = json.loads((trained / "config.json").read_text())
    if (init / "vlm").is_dir() and not (trained / "vlm").is_dir():
        shutil.copytree(init / "vlm", trained / "vlm")
    if (trained / "vlm").is_dir() and "vlm_model_name" in config:
        config["vlm_model_name"] = "vlm"
        atomic_write_text(trained / "config.json", json.dumps(config, indent=4) + "\n")
    side = json.loads((init / SIDECAR).read_text()) if (init / SIDECAR).is_file() else {}
    r = executed or side.get("executed") or max(1, int(config["chunk_size"]) // 2)
    camera = side.get("camera")
    return write_sidecar(trained, instruction, int(r), noise_seed, camera, obs_mode).parent


def _offline_env() -> dict[str, str]:
    import os

    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    env.setdefault("WANDB_MODE", "offline")
    return env


def prepare_policies(
    demo_root: str | Path,
    tasks: list[str],
    out: str | Path,
    *,
    steps: int,
    batch_size: int = 16,
    lr: float | None = None,
    width: int = 64,
    layers: int = 2,
    chunk_length: int = 16,
    executed: int = 8,
    image_size: int = 64,
    patch_size: int = 16,
    seed: int = 0,
) -> dict[str, Path]:
    """One tiny SmolVLA fine-tuned on every task's demos with lerobot; returns, per task, a
    checkpoint folder of it whose sidecar holds that task's ID instruction.

    Stages are kept in ``out`` (``dataset/``, ``init/``, ``train/``) and reused when present
    and made with the same settings (each records its own in ``vlafail_stage.json``); a stage
    made with other settings is refused, naming them, rather than reused or overwritten. The
    per-task folders (``policies/<task>/lerobot``) hard-link the trained files.

    Raises:
        ValueError: when a stage in ``out`` was made with other settings.
    """
    from vlafail_rl._io import file_digest
    from vlafail_rl.data.demos import load_dataset
    from vlafail_rl.data.lerobot_dataset import demos_to_lerobot
    from vlafail_rl.envs.instructions import instructions_of
    from vlafail_rl.policies.lerobot_tiny import build_tiny_smolvla

    out, demo_root = Path(out), Path(demo_root)
    paraphrases = {t: list(instructions_of(t)) for t in tasks}
    docs = {t: load_dataset(demo_root / t)[1] for t in tasks}
    obs_mode = str(docs[tasks[0]].get("obs_mode", "state"))
    # keyed on the demos' content too: demos remade in place under the same folder are not
    # the data an earlier stage was made from
    data_settings = {
        "demo_root": str(demo_root.resolve()),
        "tasks": list(tasks),
        "demos": {t: file_digest(demo_root / t / "dataset.json") for t in tasks},
    }
    dataset = out / "dataset"
    if not _reuse(dataset, dataset / "meta" / "info.json", data_settings):
        shutil.rmtree(dataset, ignore_errors=True)
        demos_to_lerobot({t: demo_root / t for t in tasks}, paraphrases, dataset)
        _record(dataset, data_settings)
    policy_settings = {
        **data_settings,
        **dict(width=width, layers=layers, chunk_length=chunk_length, executed=executed),
        **dict(image_size=image_size, patch_size=patch_size, seed=seed),
    }
    init = out / "init"
    if not _reuse(init, init / "model.safetensors", policy_settings):
        obs_dim = max(docs[t]["obs_dim"] for t in tasks)
        action_dim = docs[tasks[0]]["action_dim"]
        build_tiny_smolvla(
            init,
            state_dim=obs_dim,
            action_dim=action_dim,
            instructions=[p for t in tasks for p in paraphrases[t]],
            image_size=image_size,
            chunk_size=chunk_length,
            executed=executed,
            width=width,
            layers=layers,
            patch_size=patch_size,
            seed=seed,
        )
        _record(init, policy_settings)
    train_settings = {**policy_settings, "steps": steps, "batch_size": batch_size, "lr": lr}
    trained = out / "train" / "checkpoints" / "last" / "pretrained_model"
    if not _reuse(out / "train", trained / "model.safetensors", train_settings):
        shutil.rmtree(out / "train", ignore_errors=True)
        # A tiny SmolVLA starts from random weights, so it trains all of them (LeRobot's
        # default fine-tunes the action expert on a frozen, pretrained backbone).
        unfreeze = ("--policy.train_expert_only=false", "--policy.freeze_vision_encoder=false")
        trained = fine_tune_lerobot(
            init,
            dataset,
            out / "train",
            steps=steps,
            batch_size=batch_size,
            lr=lr,
            seed=seed,
            extra=unfreeze,
        )
        _record(out / "train", train_settings)
    finish_checkpoint(trained, init, paraphrases[tasks[0]][0], executed, obs_mode=obs_mode)
    folders = {}
    for task in tasks:
        folder = out / "policies" / task / "lerobot"
        shutil.rmtree(folder, ignore_errors=True)
        shutil.copytree(trained, folder, copy_function=_link_or_copy)
        (folder / "vlafail.json").unlink()  # its own: the task's instruction
        write_sidecar_for(folder, paraphrases[task][0], executed, obs_mode)
        folders[task] = folder
    return folders


STAGE_RECORD = "vlafail_stage.json"
"""Written in each stage folder of :func:`prepare_policies`: the settings it was made with."""


def _reuse(stage: Path, done: Path, settings: dict) -> bool:
    """Whether ``stage`` is finished (``done`` exists) with ``settings``. A stage finished
    before the record existed is reused as it is, and so is one whose record lacks a setting
    recorded since (with a warning naming it); one with other settings is refused."""
    if not done.is_file():
        return False
    record = stage / STAGE_RECORD
    if record.is_file():
        had = json.loads(record.read_text())
        unknown = [k for k in settings if k not in had]
        if unknown:
            logger.warning("%s was recorded before %s were: reusing it", stage, unknown)
        differ = {k: (had[k], v) for k, v in settings.items() if k in had and had[k] != v}
        if differ:
            said = ", ".join(f"{k}={old!r} there, {new!r} now" for k, (old, new) in differ.items())
            raise ValueError(
                f"{stage} was made with other settings ({said}): pass another --out, or "
                f"delete {stage} to redo it"
            )
    else:
        logger.warning("reusing %s (made before stages recorded their settings)", stage)
    return True


def _record(stage: Path, settings: dict) -> None:
    from vlafail_rl._io import atomic_write_text

    atomic_write_text(stage / STAGE_RECORD, json.dumps(settings, indent=2) + "\n")


def write_sidecar_for(folder: Path, instruction: str, executed: int, obs_mode: str) -> None:
    from vlafail_rl.policies.lerobot import write_sidecar

    write_sidecar(folder, instruction, executed, 0, "observation.images.base", obs_mode)


def _link_or_copy(src: str, dst: str) -> None:
    import os

    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def main(argv: list[str] | None = None) -> None:
    """``python -m vlafail_rl.training.lerobot``: :func:`prepare_policies` from the command
    line, in the LeRobot environment; prints ``{task: folder}`` as JSON."""
    import argparse

    p = argparse.ArgumentParser(description=prepare_policies.__doc__.splitlines()[0])
    p.add_argument("--demo-root", type=Path, required=True)
    p.add_argument("--tasks", nargs="+", required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--layers", type=int, default=2)
    p.add_argument("--chunk-length", type=int, default=16)
    p.add_argument("--executed", type=int, default=8)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--patch-size", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    folders = prepare_policies(
        a.demo_root,
        a.tasks,
        a.out,
        steps=a.steps,
        batch_size=a.batch_size,
        lr=a.lr,
        width=a.width,
        layers=a.layers,
        chunk_length=a.chunk_length,
        executed=a.executed,
        image_size=a.image_size,
        patch_size=a.patch_size,
        seed=a.seed,
    )
    print(json.dumps({t: str(f) for t, f in folders.items()}))


if __name__ == "__main__":
    main()
