"""Experiment (issue 13): can the image encoder learn the cube's position when trained for it
alone, and does that hold on demos it was not trained on?

The encoder and object head of the default image architecture (spatial softmax), freshly
initialised, trained on the first 90 demos of an RGB PickCube dataset to predict
``object_pos`` from the image alone (frames 0-79, AdamW at 1e-3, batches of 128, denormals
flushed), then the mean error at the first frame (cube on the table, arm at rest), on those 90
demos and on the 10 held out, every 500 steps.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python experiments/probe_pretrain_encoder.py DATA [STEPS]``
(DATA: an RGB demo dataset at 64 x 64 with ``object_pos``; STEPS default 1500; about 5 min
on one thread). Measured 2026-12-15 at 1500 steps, first-frame error x / y, with the spread of
the predictions (the cubes' own spread is about 5.4 cm; docs/envs.md):

- workspace camera (``runs/probes/camera_zoom/demos``, from ``experiments/probe_camera_zoom.py``):
  training demos 0.44 / 0.25 cm, held out 0.75 / 0.65 cm (spread 5.3 / 7.0 cm);
- ManiSkill's camera (``runs/probes/rgb-quick-maniskill-camera/PickCube/demos/dataset``: the
  100 demos of ``vlafail pipeline rgb-quick``
  at commit 0592b49, before the workspace camera): training demos 1.78 / 2.78 cm, held out
  3.25 / 4.79 cm (spread 2.9 / 2.7 cm).
"""

import sys
import time

import torch

from vlafail_rl._numerics import flush_denormals
from vlafail_rl.data.demos import load_dataset
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer

TRAIN_DEMOS, FRAMES, BATCH = 90, 80, 128


def first_frame_error(policy: FlowPolicy, pixels, object_pos) -> str:
    with torch.no_grad():
        predicted = policy.object_head(policy.image_encoder(pixels)[:, 0]) / 10
    error = (predicted - object_pos).abs().mean(0) * 100
    spread = predicted.std(0) * 100
    return (
        f"error x {error[0]:.2f} y {error[1]:.2f} cm "
        f"(predictions spread x {spread[0]:.1f} y {spread[1]:.1f} cm)"
    )


def main(data_dir: str, steps: int) -> None:
    torch.manual_seed(0)
    data, doc = load_dataset(data_dir)
    size = doc["image_size"]
    config = FlowPolicyConfig(
        obs_dim=doc["obs_dim"], action_dim=doc["action_dim"], image_size=size, object_head=True
    )
    obs = data["obs"].reshape(-1, doc["obs_dim"])
    normalizer = Normalizer.fit(obs, data["action"].reshape(-1, doc["action_dim"]))
    policy = FlowPolicy(config, normalizer)  # only its encoder and head train here
    pix = data["pixels"][:TRAIN_DEMOS, :FRAMES].reshape(-1, size, size, 3).clone()
    pos = data["object_pos"][:TRAIN_DEMOS, :FRAMES].reshape(-1, 3).clone()
    params = [*policy.image_encoder.parameters(), *policy.object_head.parameters()]
    opt = torch.optim.AdamW(params, lr=1e-3)
    t0 = time.perf_counter()
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(pix), (BATCH,))
        loss = policy.object_loss(policy.image_encoder(pix[idx])[:, 0], pos[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 500 == 0 or step == steps:
            print(f"step {step}: loss {loss.item():.4f} at {time.perf_counter() - t0:.0f} s")
            for name, part in (
                ("training", slice(0, TRAIN_DEMOS)),
                ("held out", slice(TRAIN_DEMOS, None)),
            ):
                frame0 = data["pixels"][part, 0].clone(), data["object_pos"][part, 0]
                print(
                    f"  first frame, {name} demos: {first_frame_error(policy, *frame0)}", flush=True
                )


if __name__ == "__main__":
    torch.set_num_threads(1)
    with flush_denormals():
        main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 1500)
