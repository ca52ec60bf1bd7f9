"""Experiment (issue 13): does a camera that sees the cube bigger let the image policy learn
PickCube?

Run: ``OMP_NUM_THREADS=1 .venv/bin/python experiments/probe_camera_zoom.py [OUT]`` (default
``runs/probes/camera_zoom``; about 1 h on 2 cores beside other jobs). Measured 2026-12-15:
0/20 ID successes; see docs/envs.md, section "RGB observations" (the image-encoder table).

Same recipe as the rgb-quick rows of docs/envs.md (100 demos, 64x64, 2500 steps, default image
encoder: spatial softmax + object head), with only the camera changed: ManiSkill's base_camera
(eye (0.3, 0, 0.6), look-at (-0.1, 0, 0.1), fov 90 deg) narrowed to fov 0.8 rad and aimed at
(-0.03, 0, 0.06): the cube covers about 5 x 5 px at 64 x 64 instead of 2 x 2.
Resumable: demos, training and evaluation are skipped when their output exists.
"""

import json
import sys
import time
from pathlib import Path

import torch
from mani_skill.utils import sapien_utils

from vlafail_rl.data.demos import DemoConfig, generate_demos, load_dataset
from vlafail_rl.envs.registry import register_suite
from vlafail_rl.policies import load_policy
from vlafail_rl.training import TrainConfig, train
from vlafail_rl.training.evaluate import evaluate_success

FOV, TARGET = 0.8, [-0.03, 0.0, 0.06]
NUM, STEPS, EVAL = 100, 2500, 20


def main(root: Path) -> None:
    pose = sapien_utils.look_at(eye=[0.3, 0, 0.6], target=TARGET)
    register_suite(  # exists in this process only, so the demos are made with workers=1
        "camera-zoom",
        "probe",
        f"base_camera fov {FOV} rad aimed at {TARGET}",
        task_kwargs={"sensor_configs": {"base_camera": {"fov": FOV, "pose": pose}}},
        tasks=("PickCube",),
    )
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    demos = generate_demos(
        DemoConfig(
            task="PickCube",
            num=NUM,
            out_dir=root / "demos",
            obs_mode="rgb",
            image_size=64,
            suite="camera-zoom",
        )
    )
    print(f"demos done at {time.perf_counter() - t0:.0f} s", flush=True)
    ckpt = root / "train" / "checkpoint"
    if not (root / "train" / "summary.json").is_file():
        train(
            TrainConfig(
                task="PickCube",
                data=demos,
                out=root / "train",
                steps=STEPS,
                encoder_steps=0,  # the recipe measured: encoder and policy trained together
                eval_episodes=1,
                wandb=False,
                threads=1,
            )
        )
    print(f"train done at {time.perf_counter() - t0:.0f} s", flush=True)
    policy, _ = load_policy(ckpt)
    # diagnostic: the object head's error at the first frame (cube on the table) and later
    data, _ = load_dataset(demos)
    with torch.no_grad():
        for frame in (0, 5, 10, 20, 40):
            pix = data["pixels"][:, frame].clone()
            pred = policy.object_head(policy.image_encoder(pix)[:, 0]) / 10
            err = (pred - data["object_pos"][:, frame]).abs().mean(0) * 100
            spread = pred.std(0) * 100
            print(
                f"frame {frame}: object head |error| x {err[0]:.1f} cm, y {err[1]:.1f} cm; "
                f"spread of its predictions x {spread[0]:.1f} cm, y {spread[1]:.1f} cm",
                flush=True,
            )
    # the information is in the images: the red pixels' centroid at frame 0 against the cube
    pix0 = data["pixels"][:, 0].double()
    red = (pix0[..., 0] > 150) & (pix0[..., 1] < 60) & (pix0[..., 2] < 60)
    rows, cols = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    n = red.sum((1, 2)).clamp(min=1)
    centroid = torch.stack([(red * rows).sum((1, 2)) / n, (red * cols).sum((1, 2)) / n], 1)
    pos0 = data["object_pos"][:, 0, :2].double()
    corr = [torch.corrcoef(torch.stack([centroid[:, i], pos0[:, i]]))[0, 1].item() for i in (0, 1)]
    print(
        f"red-pixel centroid vs cube position at frame 0: corr {corr[0]:.3f} (x), {corr[1]:.3f} (y)"
    )
    result = root / "result.json"
    if not result.is_file():
        rate = evaluate_success(policy, "PickCube", suite="camera-zoom", episodes=EVAL)
        doc = {
            "fov": FOV,
            "target": TARGET,
            "demos": NUM,
            "steps": STEPS,
            "id_success": f"{rate.successes}/{rate.episodes}",
            "seconds": time.perf_counter() - t0,
        }
        result.write_text(json.dumps(doc, indent=2))
    print(result.read_text(), flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/probes/camera_zoom"))
