"""What flushing denormal floats saves when an image policy trains and acts on the CPU.

A trained spatial-softmax image encoder and its optimiser state hold denormal floats (below
about 1e-38), and x86 arithmetic on them is many times slower. ``vlafail train`` therefore
runs under :func:`vlafail_rl._numerics.flush_denormals`. Measured side by side in one
process, on one set of weights:

1. the default image policy's encoder and object head (spatial softmax, 64 x 64, width 128)
   are trained for ``WARMUP`` steps of the trainer's encoder stage (AdamW, batches of 128
   real demo images, flushed), so weights and optimiser state are those of a training run;
2. then training continues in alternating blocks of ``BLOCK`` steps, flushed and not, and
   each mode's median step time is reported;
3. one policy query on one image (``predict_action_chunk`` with the fixed noise plus
   ``last_layer_features``, what the collector's actor runs), interleaved call by call.

torch runs with 1 thread. Run: ``.venv/bin/python -m benchmarks.bench_denormals [DATA]``
(DATA: an RGB demo dataset at 64 x 64 with ``object_pos``; default the ``rgb-quick`` run's
PickCube demos; about 3 minutes idle).

Measured on 2 CPU cores shared with other jobs, torch 2.13.0+cpu (results below: read the
ratios). Command: ``.venv/bin/python -m benchmarks.bench_denormals``.

Run of 2026-12-15 09:04 UTC, load (1-minute ``uptime``) 2.7 to 3.0 (a collection pipeline
shared the cores), on the ``rgb-quick`` run's 100 PickCube demos (workspace camera):

==========================================  =========  ===========  ======
part                                        flushed    not flushed  ratio
==========================================  =========  ===========  ======
encoder-stage training step (batch 128)     234 ms     1251 ms      5.35x
policy query (chunk + features, one image)  18.5 ms    20.3 ms      1.10x
==========================================  =========  ===========  ======

300 warm-up steps took 88 s. Training is where denormals cost; acting barely, so collection
workers are left as they are.
"""

from __future__ import annotations

import statistics
import sys
import time

import torch

from benchmarks._timing import interleaved
from vlafail_rl.data.demos import load_dataset
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer

DATA = "runs/pipeline/rgb-quick/PickCube/demos/dataset"
WARMUP, BLOCK, BLOCKS, BATCH = 300, 10, 4, 128


def main(data_dir: str) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    data, doc = load_dataset(data_dir)
    size = doc["image_size"]
    config = FlowPolicyConfig(
        obs_dim=doc["obs_dim"], action_dim=doc["action_dim"], image_size=size, object_head=True
    )
    obs = data["obs"].reshape(-1, doc["obs_dim"])
    policy = FlowPolicy(config, Normalizer.fit(obs, data["action"].reshape(-1, doc["action_dim"])))
    pix = data["pixels"].reshape(-1, size, size, 3).clone()
    pos = data["object_pos"].reshape(-1, 3).clone()
    params = [*policy.image_encoder.parameters(), *policy.object_head.parameters()]
    opt = torch.optim.AdamW(params, lr=1e-3, weight_decay=1e-4)

    def step() -> None:
        idx = torch.randint(0, len(pix), (BATCH,))
        loss = policy.object_loss(policy.image_encoder(pix[idx])[:, 0], pos[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    torch.set_flush_denormal(True)
    start = time.perf_counter()
    for _ in range(WARMUP):
        step()
    print(f"{WARMUP} warm-up steps (flushed): {time.perf_counter() - start:.0f} s")
    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(BLOCKS):
        for flush in (True, False):
            torch.set_flush_denormal(flush)
            for _ in range(BLOCK):
                t = time.perf_counter()
                step()
                times[flush].append(time.perf_counter() - t)
    on, off = statistics.median(times[True]), statistics.median(times[False])
    print(
        f"training step, batch {BATCH}: flushed {on * 1e3:.0f} ms, not flushed {off * 1e3:.0f} ms"
    )
    print(f"  not flushed / flushed: {off / on:.2f}x")

    policy.eval()
    o, p = obs[:1], pix[:1]

    def query() -> None:
        with torch.no_grad():
            policy.predict_action_chunk(o, noise="fixed", pixels=p)
            policy.last_layer_features(o, p)

    def flushed() -> None:
        torch.set_flush_denormal(True)
        query()

    def plain() -> None:
        torch.set_flush_denormal(False)
        query()

    best = interleaved({"flushed": flushed, "not flushed": plain}, rounds=15)
    torch.set_flush_denormal(False)
    print(
        f"policy query (chunk + features, one image): flushed {best['flushed'] * 1e3:.1f} ms, "
        f"not flushed {best['not flushed'] * 1e3:.1f} ms, "
        f"ratio {best['not flushed'] / best['flushed']:.2f}x"
    )


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else DATA)
