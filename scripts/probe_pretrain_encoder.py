"""Experiment (issue 13): can the image encoder learn the cube's position when trained for it
alone?

The encoder and object head of the default image architecture, freshly initialised, trained
on the demos of ``scripts/probe_camera_zoom.py`` (run that first) to predict ``object_pos``
from the image alone (frames 0-79, 1500 AdamW steps of 128 images), then the per-frame error
on the same images (in-sample: the question is whether it can fit them at all).

Run: ``OMP_NUM_THREADS=2 .venv/bin/python scripts/probe_pretrain_encoder.py [STEPS]``
(about 23 min on 2 cores). Measured 2026-12-15: frame-0 error 0.7 / 0.4 cm; see docs/envs.md.
"""

import sys
import time

import torch

from vlafail_rl.data.demos import load_dataset
from vlafail_rl.policies import load_policy


def main(steps: int) -> None:
    torch.manual_seed(0)
    torch.set_num_threads(2)
    policy, _ = load_policy("runs/probes/camera_zoom/train/checkpoint")  # architecture only
    for m in (policy.image_encoder, policy.object_head):
        for p in m.modules():
            if hasattr(p, "reset_parameters"):
                p.reset_parameters()
    enc, head = policy.image_encoder, policy.object_head
    data, _ = load_dataset("runs/probes/camera_zoom/demos")
    pix = data["pixels"][:, :80].reshape(-1, 64, 64, 3).clone()
    pos = data["object_pos"][:, :80].reshape(-1, 3).clone() * 10
    params = list(enc.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=1e-3)
    t0 = time.perf_counter()
    for step in range(steps + 1):
        idx = torch.randint(0, len(pix), (128,))
        loss = ((head(enc(pix[idx])[:, 0]) - pos[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 250 == 0:
            t = time.perf_counter() - t0
            print(f"step {step} loss {loss.item():.4f} at {t:.0f} s", flush=True)
    with torch.no_grad():
        for frame in (0, 10, 20, 40):
            p = data["pixels"][:, frame].clone()
            pred = head(enc(p)[:, 0]) / 10
            err = (pred - data["object_pos"][:, frame]).abs().mean(0) * 100
            print(
                f"frame {frame}: |error| x {err[0]:.1f} cm, y {err[1]:.1f} cm; "
                f"spread {(pred.std(0) * 100)[:2].tolist()}",
                flush=True,
            )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1500)
