"""Replay cost against its floor: FLOPs of a replayed query, matmul throughput, measured time.

Replaying the sampling baselines (ACE and STAC share 32 sampled chunks per query, 10 Euler
steps each; Diff evaluates 32 flow losses) is the benchmark's largest cost. This measures, on
one policy of the default architecture (width 128, depth 3, 4 heads, 2 observation tokens,
H = 16, D = 4, K = 10, PickCube's 42-dim state) with **random weights** (the time does not
depend on the weights' values) and an episode of PickCube's length (96 control steps / R = 8
= 12 queries):

(a) the FLOPs one replayed query needs, counted by ``torch.utils.flop_counter.FlopCounterMode``
    (with the transformer's fused fast path and fused attention off for the count, so that
    every matmul is visible to it; the count is of the same maths) and, as a check, from the
    layer shapes (linear layers ``2 * rows * in * out``, attention ``4 * L^2 * width`` per
    sample and layer);
(b) this machine's dense float32 matmul throughput at the same thread count: square ``mm``
    of sides 128..1024 and the policy's own linear-layer shapes (``addmm`` with bias, one
    replay block of rows); the best of them is the "peak";
(c) the measured time per replayed query (``replay_scores`` with ACE, STAC and Diff over the
    episode, divided by its queries) before (the whole episode in one forward pass, as replay
    did) and after (passes of ``REPLAY_BLOCK`` samples), asserted equal bit for bit, a sweep
    of the block size, and the ratio achieved / peak;

with 1 and 2 torch threads, all timings as the best of interleaved rounds
(``benchmarks/_timing.py``). Other engineers' jobs share this 2-core machine: the load average
is printed before and after; compare only numbers of one run.

Run: ``.venv/bin/python -m benchmarks.bench_replay`` (about 2 minutes on an idle 2-core
machine; ``--rounds 3`` for a quicker, noisier run, ``--threads 1`` for one setting,
``--queries 30`` for a 240-step task's episode).

Measured at commit ``c7b89c9`` + this change (Intel Xeon Sapphire Rapids VM, 2 cores with
AVX-512, torch 2.13.0+cpu with MKL), load average (1 min) from ``uptime`` before -> after each
run; other engineers' jobs came and went during the runs, so each row is one run's own
side-by-side comparison, and the spread between rows is the machine's:

=================================  =======  ======  =====  ======  =====  =======  ========
run                                threads  peak    floor  before  after  after /  before /
                                            GFLOP/s ms     ms      ms     floor    after
=================================  =======  ======  =====  ======  =====  =======  ========
12 queries, load 0.98 -> 1.51      1        150     51.3   111.3   96.7   1.89x    1.15x
12 queries, load 0.98 -> 1.51      2        275     28.0   74.4    53.3   1.91x    1.40x
12 queries, load 0.55 -> 1.48      1        154     50.1   103.4   80.8   1.61x    1.28x
12 queries, load 0.55 -> 1.48      2        297     25.9   58.2    50.3   1.94x    1.16x
30 queries, load 1.69 -> 2.58 (*)  1        127     60.8   127.0   91.3   1.50x    1.39x
30 queries, load 1.69 -> 2.58 (*)  2        287     26.8   85.7    73.3   2.74x    1.17x
=================================  =======  ======  =====  ======  =====  =======  ========

(*) ``--queries 30 --rounds 3``, on a busier machine (its 1-thread peak is low, so is that
floor). "before": the whole episode in one pass per Euler step, as replay ran until now;
"after": ``replay_scores`` as it runs now, blocks of ``REPLAY_BLOCK = 64`` samples, the same
scores bit for bit (asserted here, pinned by ``tests/data/test_replay_speed.py``).

What the runs show:

- A replayed query needs 7.689 GFLOP: 6.990 for the 32 x 10 sampling steps, 0.699 for Diff's
  32 losses (FlopCounterMode and the layer shapes agree). Only 0.088 GFLOP (1.1%) of it has
  inputs that do not change across the samples and steps (the observation encoder, the
  flow-time MLP, the layer-0 projections of the observation tokens): the observation tokens
  attend to the noisy action tokens in one bidirectional transformer, so from layer 1 on they
  differ per sample and step, and there is no conditioning worth caching.
- Replay runs at 1.5-1.9x its matmul floor (2.7x on the busiest run). The profile: about
  60% of the time is matmuls (themselves below the square-matmul peak at these thin shapes),
  11-13% attention (bmm and a softmax over rows of 18), about 9% copies (bias broadcast into
  the matmul outputs, head layout), 5% GELU, 5% layer norm, 7-10% the rest. The transformer
  layers, matmuls included, run in PyTorch's fused encoder-layer kernel
  (``_transformer_encoder_layer_fwd``); computing them any other way changes the values.
- Changes measured and not used, because they change the scores: the unfused encoder layer
  with ``F.scaled_dot_product_attention`` is no faster (87.8 vs 82.3 ms at 1 thread, 63.7 vs
  52.0 ms at 2) and moves STAC by 1.2e-5 (relative); bfloat16 autocast (AMX matmuls) is 1.7x
  faster at 1 thread (47.5 vs 82.3 ms) and 1.4x at 2 (37.0 vs 52.0 ms) but moves ACE, Diff and
  STAC by up to 7.8e-4, 3.5e-4 and 1.4e-3. Measured and not used although they keep the
  values: ``torch.inference_mode`` instead of ``no_grad`` (the same kernels; 98 vs 101 ms at 1
  thread, within the noise, and it would forbid autograd to registered replay detectors), and
  glibc settings that keep freed memory (``MALLOC_MMAP_THRESHOLD_=268435456
  MALLOC_TRIM_THRESHOLD_=1073741824``: they remove the 1-4 thousand minor page faults per
  query, 0-3% faster in quiet checks; an environment setting, not the library's to make).
- The scores are the same at 1 and 2 threads and for every block tried (1 to 256 samples), so
  splitting episodes over processes would not change them either.
"""

from __future__ import annotations

import argparse
import os
import resource
from collections.abc import Callable

import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks._timing import best_time, interleaved
from vlafail_rl.data.replay import replay_scores
from vlafail_rl.data.rollouts import Episode
from vlafail_rl.detectors import ace_cell_size, ace_scores, stac_scores
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer
from vlafail_rl.policies.flow import REPLAY_BLOCK

OBS_DIM, ACTION_DIM = 42, 4  # PickCube's state and pd_ee_delta_pos actions
QUERIES = 12  # a PickCube episode: 96 control steps, a query every R = 8
SAMPLES = 32
DETECTORS = ("ace", "stac", "diff")


def build_policy() -> FlowPolicy:
    """The default architecture with random weights (seed 0), in eval mode."""
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=OBS_DIM, action_dim=ACTION_DIM)
    norm = Normalizer.fit(torch.randn(256, OBS_DIM), torch.rand(256, ACTION_DIM))
    return FlowPolicy(cfg, norm).eval()


def make_episode(policy: FlowPolicy, queries: int) -> Episode:
    """An episode of ``queries`` stored steps: random observations, the policy's own chunks."""
    gen = torch.Generator().manual_seed(1)
    obs = torch.randn(queries, OBS_DIM, generator=gen)
    chunks = policy.predict_action_chunk(obs, noise="fixed")
    return Episode(0, 0, True, {"observation": obs, "chunk": chunks}, {})


# ------------------------------------------------------------------------------- (a) FLOPs
def counted_flops(policy: FlowPolicy, samples: int) -> dict[str, int]:
    """FLOPs of one query's sampling (``samples`` x K steps) and Diff (``samples`` losses)."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    obs = torch.randn(1, OBS_DIM)
    chunk = policy.predict_action_chunk(obs)
    t, eps = torch.rand(1, samples), torch.randn(1, samples, *chunk.shape[1:])
    out = {}
    previous = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with sdpa_kernel(SDPBackend.MATH), torch.no_grad():
            for name, fn in (
                ("sample", lambda: policy.sample_chunks(obs, samples)),
                ("diff", lambda: policy.flow_loss(obs, chunk, t, eps)),
            ):
                with FlopCounterMode(display=False) as counter:
                    fn()
                out[name] = int(counter.get_total_flops())
    finally:
        torch.backends.mha.set_fastpath_enabled(previous)
    return out


def analytic_flops(cfg: FlowPolicyConfig, samples: int) -> dict[str, int]:
    """The same count from the layer shapes (multiply-adds x 2; no norms, activations)."""
    w, h, d, tokens = cfg.width, cfg.chunk_length, cfg.action_dim, cfg.obs_tokens + cfg.chunk_length
    encoder = 2 * cfg.obs_dim * 2 * w + 2 * 2 * w * cfg.obs_tokens * w
    per_layer = (
        2 * tokens * w * 3 * w  # q, k, v projections
        + 2 * 2 * tokens * tokens * w  # scores and weighted values, all heads
        + 2 * tokens * w * w  # output projection
        + 2 * 2 * tokens * w * 4 * w  # feed-forward
    )
    velocity = 2 * h * d * w + 2 * 2 * w * w + cfg.depth * per_layer + 2 * h * w * d
    return {
        "sample": samples * (encoder + cfg.flow_steps * velocity),  # encoded per sample
        "diff": encoder + samples * velocity,  # the observation is encoded once
    }


# ------------------------------------------------------------------------- (b) throughput
def matmul_throughput(block_rows: int, width: int, rounds: int) -> dict[str, float]:
    """Best GFLOP/s of square ``mm`` and of the policy's linear layers at ``block_rows``."""
    shapes = {f"mm {n}^3": (n, n, n, False) for n in (128, 256, 512, 1024)}
    for name, (k, n) in {
        "qkv": (width, 3 * width),
        "ff1": (width, 4 * width),
        "ff2": (4 * width, width),
    }.items():
        shapes[f"addmm {name} {block_rows}x{k}x{n}"] = (block_rows, k, n, True)
    out = {}
    for name, (m, k, n, bias) in shapes.items():
        a, b = torch.randn(m, k), torch.randn(n, k).t()
        c, res = torch.randn(n), torch.empty(m, n)
        reps = max(1, int(2e8 / (2 * m * k * n)))  # about 0.2 GFLOP per timed call

        def run(a=a, b=b, c=c, res=res, reps=reps, bias=bias) -> None:
            for _ in range(reps):
                torch.addmm(c, a, b, out=res) if bias else torch.mm(a, b, out=res)

        out[name] = 2 * m * k * n * reps / best_time(run, repeats=rounds) / 1e9
    return out


# ------------------------------------------------------------------------------- (c) time
def replay_with_block(
    policy: FlowPolicy, episode: Episode, cell: torch.Tensor, block: int | None, seed: int
) -> dict[str, torch.Tensor]:
    """What ``replay_scores`` computes (same generator order), with an explicit block size
    (None: the whole episode in one forward pass, the replay before this benchmark)."""
    obs, chunks = episode.steps["observation"], episode.steps["chunk"]
    gen = torch.Generator().manual_seed(seed)
    sampled = policy.sample_chunks(obs, SAMPLES, generator=gen, block=block)
    t = torch.rand(obs.shape[0], SAMPLES, generator=gen)
    noise = torch.randn(obs.shape[0], SAMPLES, *chunks.shape[1:], generator=gen)
    with torch.no_grad():
        diff = policy.flow_loss(obs, chunks, t, noise, block=block)
    return {
        "ace": ace_scores(sampled, cell).reshape(-1, 1),
        "diff": diff.reshape(-1, 1),
        "stac": stac_scores(sampled, executed=policy.config.executed).reshape(-1, 1),
    }


def shareable_flops(cfg: FlowPolicyConfig, samples: int) -> int:
    """FLOPs of one query's sampling whose inputs do not change across its samples and steps.

    The observation tokens attend to the noisy action tokens (one bidirectional transformer),
    so from layer 1 on their states depend on each sample and step; what does not is the
    observation encoder (run per sample), the time MLP (per step, not per sample) and the
    layer-0 projections of the observation tokens (2 tokens' q, k, v).
    """
    w, o = cfg.width, cfg.obs_tokens
    encoder = 2 * cfg.obs_dim * 2 * w + 2 * 2 * w * o * w
    time_mlp = 2 * 2 * w * w
    layer0_obs = 2 * o * w * 3 * w
    k = cfg.flow_steps
    return (samples - 1) * encoder + (samples - 1) * k * time_mlp + (samples * k - 1) * layer0_obs


_CATEGORIES = {
    "aten::addmm": "matmul (linear layers)",
    "aten::mm": "matmul (linear layers)",
    "aten::_addmm_activation": "matmul (linear layers)",
    "aten::bmm": "attention (bmm, softmax)",
    "aten::_softmax": "attention (bmm, softmax)",
    "aten::gelu_": "gelu",
    "aten::gelu": "gelu",
    "aten::native_layer_norm": "layer norm",
    "aten::copy_": "copies (bias broadcast, head layout)",
    "aten::_transform_bias_rescale_qkv": "copies (bias broadcast, head layout)",
}


def time_breakdown(fn: Callable[[], object]) -> dict[str, float]:
    """Share of the profiled self CPU time of ``fn()`` by kind of op."""
    from torch.profiler import ProfilerActivity, profile

    fn()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    shares: dict[str, float] = {}
    for event in prof.key_averages():
        kind = _CATEGORIES.get(event.key, "other ops")
        shares[kind] = shares.get(kind, 0.0) + event.self_cpu_time_total
    total = sum(shares.values())
    return {k: v / total for k, v in sorted(shares.items(), key=lambda kv: -kv[1])}


def alternatives(
    policy: FlowPolicy, episode: Episode, cell: torch.Tensor, rounds: int
) -> dict[str, tuple[float, dict[str, float]]]:
    """Seconds per replay and the largest deviation of each score (relative to its largest
    value) of two changes that do *not* keep the values: the transformer's unfused path with
    ``F.scaled_dot_product_attention``, and bfloat16 autocast (AMX matmuls)."""

    def exact() -> dict[str, torch.Tensor]:
        return replay_with_block(policy, episode, cell, REPLAY_BLOCK, seed=0)

    def sdpa() -> dict[str, torch.Tensor]:
        previous = torch.backends.mha.get_fastpath_enabled()
        torch.backends.mha.set_fastpath_enabled(False)
        try:
            return exact()
        finally:
            torch.backends.mha.set_fastpath_enabled(previous)

    def bf16() -> dict[str, torch.Tensor]:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return exact()

    ref = exact()
    fns = {"exact (block 64)": exact, "unfused layer + SDPA": sdpa, "bfloat16 autocast": bf16}
    best = interleaved(fns, rounds=rounds)
    out = {}
    for name, fn in fns.items():
        got = fn()
        dev = {
            k: float((got[k].float() - ref[k]).abs().max() / ref[k].abs().max().clamp_min(1e-30))
            for k in ref
        }
        out[name] = (best[name], dev)
    return out


def main(threads: tuple[int, ...] = (1, 2), rounds: int = 5, queries: int = QUERIES) -> None:
    policy = build_policy()
    cfg = policy.config
    episode = make_episode(policy, queries)
    cell = ace_cell_size(episode.steps["chunk"], 0.1)
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"torch {torch.__version__}; load average before: {load}")
    print(
        f"policy: default architecture (width {cfg.width}, depth {cfg.depth}, heads "
        f"{cfg.heads}, H {cfg.chunk_length}, K {cfg.flow_steps}), random weights; episode of "
        f"{queries} queries, {SAMPLES} samples; REPLAY_BLOCK = {REPLAY_BLOCK}"
    )

    counted = counted_flops(policy, SAMPLES)
    shapes = analytic_flops(cfg, SAMPLES)
    flops = sum(counted.values())
    print("\n(a) FLOPs per replayed query (GFLOP)       FlopCounterMode   from layer shapes")
    for name, title in (
        ("sample", f"sampling {SAMPLES} x {cfg.flow_steps} steps"),
        ("diff", f"Diff {SAMPLES} losses"),
    ):
        print(f"    {title:<38}{counted[name] / 1e9:>10.3f}{shapes[name] / 1e9:>20.3f}")
    print(f"    {'total':<38}{flops / 1e9:>10.3f}{sum(shapes.values()) / 1e9:>20.3f}")
    shared = shareable_flops(cfg, SAMPLES)
    print(
        f"    inputs unchanged across samples and steps (encoder, time MLP, layer-0 "
        f"observation q/k/v): {shared / 1e9:.3f} GFLOP = {shared / flops:.1%} of the query"
    )

    block_rows = REPLAY_BLOCK * (cfg.obs_tokens + cfg.chunk_length)
    previous_threads = torch.get_num_threads()
    rows = []
    try:
        for n_threads in threads:
            torch.set_num_threads(n_threads)
            gflops = matmul_throughput(block_rows, cfg.width, rounds)
            peak = max(gflops.values())
            print(f"\n(b) matmul throughput, {n_threads} thread(s), float32 (GFLOP/s)")
            for name, value in gflops.items():
                print(f"    {name:<38}{value:>10.1f}")

            before = replay_with_block(policy, episode, cell, None, seed=0)
            after = replay_scores(policy, episode, DETECTORS, SAMPLES, cell, seed=0)
            for k in DETECTORS:
                assert torch.equal(before[k], after[k]), f"{k} differs from the one-pass replay"
            fns: dict[str, Callable[[], object]] = {
                "before: one pass per episode": lambda: replay_with_block(
                    policy, episode, cell, None, seed=0
                ),
                f"after: replay_scores (block {REPLAY_BLOCK})": lambda: replay_scores(
                    policy, episode, DETECTORS, SAMPLES, cell, seed=0
                ),
            }
            for block in (32, 128, 256):
                fns[f"block {block}"] = lambda b=block: replay_with_block(
                    policy, episode, cell, b, seed=0
                )
            faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            best = interleaved(fns, rounds=rounds)
            faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
            base = best["before: one pass per episode"]
            print(
                f"\n(c) time per replayed query, {n_threads} thread(s)"
                + " " * 9
                + "ms  achieved GFLOP/s   of peak  vs before"
            )
            for name, sec in best.items():
                per_query = sec / queries
                achieved = flops / per_query / 1e9
                print(
                    f"    {name:<38}{per_query * 1e3:>6.1f}{achieved:>12.1f}"
                    f"{achieved / peak:>12.1%}{sec / base:>10.2f}x"
                )
            calls = (rounds + 1) * len(fns)
            print(f"    minor page faults per replayed query: {faults / calls / queries:.0f}")
            rows.append((n_threads, peak, base / queries, best[list(fns)[1]] / queries))

            shares = time_breakdown(
                lambda: replay_scores(policy, episode, DETECTORS, SAMPLES, cell, seed=0)
            )
            print(f"\n(d) where the time of replay_scores goes, {n_threads} thread(s) (profiler)")
            for kind, share in shares.items():
                print(f"    {kind:<38}{share:>10.1%}")

            print(f"\n(e) changes that do not keep the values, {n_threads} thread(s) (not used)")
            print(f"    {'':<26}ms/query  max relative deviation: ace, diff, stac")
            for name, (sec, dev) in alternatives(policy, episode, cell, rounds).items():
                devs = ", ".join(f"{dev[k]:.1e}" for k in ("ace", "diff", "stac"))
                print(f"    {name:<26}{sec / queries * 1e3:>8.1f}  {devs}")
    finally:
        torch.set_num_threads(previous_threads)

    print("\nsummary (ms per replayed query; floor = FLOPs / peak matmul throughput)")
    print(
        "| threads | peak GFLOP/s | floor ms | before ms | after ms | after / floor "
        "| before / after |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n_threads, peak, before_s, after_s in rows:
        floor_s = flops / (peak * 1e9)
        print(
            f"| {n_threads} | {peak:.0f} | {floor_s * 1e3:.1f} | {before_s * 1e3:.1f} | "
            f"{after_s * 1e3:.1f} | {after_s / floor_s:.2f}x | {before_s / after_s:.2f}x |"
        )
    print("load average after: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--queries", type=int, default=QUERIES)
    args = parser.parse_args()
    main(tuple(args.threads), args.rounds, args.queries)
