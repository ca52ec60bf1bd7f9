"""A training step against its floor: FLOPs, the matmul throughput, and where the rest goes.

The quick preset's recipe (the default architecture: width 128, depth 3, H = 16; batch 128;
AdamW, gradient clipping, the weight EMA), on random PickCube-sized data (42-d state, 4-d
actions, 100 demos of 96 steps): nothing here depends on what the data mean.

- (a) FLOPs of one step, counted by ``torch.utils.flop_counter.FlopCounterMode`` over the
  forward and backward pass (the optimizer's and the EMA's elementwise work is not counted:
  it is memory-bound and timed apart in (c));
- (b) the float32 matmul throughput at the step's own layer shapes (batch x tokens rows), and
  the floor: the step's FLOPs at that throughput;
- (c) the step's time by part (sampling the batch, forward, backward, clipping, the optimizer,
  the EMA), best of interleaved repeats, and the whole step against the floor.

Run: ``.venv/bin/python -m benchmarks.bench_train`` (about a minute; ``--threads 1 2``).
"""

from __future__ import annotations

import argparse
import copy

import torch
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from benchmarks._timing import best_time, machine_line
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer
from vlafail_rl.training.data import ChunkWindows

OBS_DIM, ACTION_DIM, DEMOS, LENGTH = 42, 4, 100, 96
BATCH = 128


def build() -> tuple[FlowPolicy, ChunkWindows]:
    torch.manual_seed(0)
    data = TensorDict(
        {"obs": torch.randn(DEMOS, LENGTH, OBS_DIM), "action": torch.rand(DEMOS, LENGTH, 4)},
        [DEMOS],
    )
    cfg = FlowPolicyConfig(obs_dim=OBS_DIM, action_dim=ACTION_DIM)
    norm = Normalizer.fit(data["obs"].reshape(-1, OBS_DIM), data["action"].reshape(-1, 4))
    policy = FlowPolicy(cfg, norm).train()
    return policy, ChunkWindows(data, cfg.chunk_length)


def step_flops(policy: FlowPolicy, windows: ChunkWindows) -> int:
    batch = windows.batch(torch.arange(BATCH))
    with FlopCounterMode(display=False) as counter:
        loss, _ = policy(batch)
        loss.backward()
    policy.zero_grad(set_to_none=True)
    return int(counter.get_total_flops())


def layer_throughput(rows: int, width: int) -> float:
    """Best GFLOP/s over the step's linear shapes (rows x width -> 3w, 4w, w), forward."""
    best = 0.0
    for k, n in ((width, 3 * width), (width, 4 * width), (4 * width, width)):
        a, b, c, out = torch.randn(rows, k), torch.randn(k, n), torch.randn(n), torch.empty(rows, n)
        sec = best_time(lambda a=a, b=b, c=c, out=out: torch.addmm(c, a, b, out=out), repeats=7)
        best = max(best, 2 * rows * k * n / sec / 1e9)
    return best


def parts(policy: FlowPolicy, windows: ChunkWindows, rounds: int) -> dict[str, float]:
    """Best seconds of each part of a training step, and of the whole step."""
    gen = torch.Generator().manual_seed(0)
    trained = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trained, lr=3e-4, weight_decay=1e-4)
    ema = copy.deepcopy(policy).eval()
    state: dict[str, object] = {}

    def sample() -> None:
        idx = torch.randint(len(windows), (BATCH,), generator=gen)
        state["batch"] = windows.batch(idx)

    def forward() -> None:
        state["loss"] = policy(state["batch"])[0]

    def backward() -> None:
        opt.zero_grad(set_to_none=True)
        forward()
        state["loss"].backward()

    def clip() -> None:
        torch.nn.utils.clip_grad_norm_(trained, 1.0)

    def optim() -> None:
        opt.step()

    def average() -> None:
        with torch.no_grad():
            for pe, p in zip(ema.parameters(), policy.parameters(), strict=True):
                pe.lerp_(p, 1 - 0.995)

    def whole() -> None:
        sample()
        backward()
        clip()
        optim()
        average()

    sample()
    backward()
    out = {name: best_time(fn, repeats=rounds) for name, fn in {
        "sample the batch": sample,
        "forward": forward,
        "forward + backward": backward,
        "clip gradients": clip,
        "AdamW step": optim,
        "weight EMA": average,
        "whole step": whole,
    }.items()}  # fmt: skip
    out["backward"] = out.pop("forward + backward") - out["forward"]
    return out


def main(argv: list[str] | None = None) -> dict[int, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args(argv)
    print(f"machine: {machine_line()}")
    policy, windows = build()
    flops = step_flops(policy, windows)
    cfg = policy.config
    rows = BATCH * (cfg.chunk_length + cfg.obs_tokens)
    print(f"\n(a) one training step (batch {BATCH}, H {cfg.chunk_length}, width {cfg.width}, "
          f"depth {cfg.depth}): {flops / 1e9:.3f} GFLOP forward + backward")  # fmt: skip
    results = {}
    for threads in args.threads:
        torch.set_num_threads(threads)
        peak = layer_throughput(rows, cfg.width)
        floor = flops / (peak * 1e9)
        times = parts(policy, windows, args.rounds)
        print(f"\n{threads} thread(s): matmul {peak:.0f} GFLOP/s at {rows} rows -> floor "
              f"{floor * 1e3:.1f} ms per step")  # fmt: skip
        print("| part | ms | share of the step |")
        print("|---|---:|---:|")
        for name, sec in times.items():
            if name != "whole step":
                print(f"| {name} | {sec * 1e3:.1f} | {sec / times['whole step']:.0%} |")
        whole = times["whole step"]
        print(f"| **whole step** | **{whole * 1e3:.1f}** | {whole / floor:.2f}x the floor |")
        results[threads] = {"peak_gflops": peak, "floor_s": floor, **times}
    return results


if __name__ == "__main__":
    main()
