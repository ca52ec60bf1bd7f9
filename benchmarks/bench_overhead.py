"""The paper's Fig. 1b: per-query wall time of each detector as a ratio to raw sampling.

Everything is measured side by side in one run (interleaved rounds, best time of each) on a
policy of the default architecture (width 128, depth 3, H = 16, R = 8, K = 10 Euler steps):

- ``raw``: one chunk sampled from random noise (what the robot needs anyway);
- ``+LLMD (fixed)``: sampling from ``a0*`` with the t = 0 features, plus the LLMD score;
- ``+LLMD (parallel)``: random sampling with the ``a0*`` pass batched into the first step;
- ``+ACC``: raw sampling plus the incremental ACC update;
- ``FAIL``: fixed sampling + LLMD score + ACC update + the OR alarm (the full online path);
- ``ACE x32`` / ``STAC x32``: 32 sampled chunks per query plus their score;
- ``Diff x32``: raw sampling plus 32 flow-loss evaluations of the sampled chunk.

Run: ``.venv/bin/python -m benchmarks.bench_overhead [--out DIR]``. Writes
``DIR/overhead.json`` (ms and ratios, a Markdown table) and ``DIR/overhead.png``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from benchmarks._timing import interleaved
from vlafail_rl.detectors import (
    ACCConfig,
    ACCState,
    LLMDStatistics,
    acc_step,
    ace_scores,
    mmd_rbf_median,
    or_alarm,
)
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer


def measure(batch: int, samples: int = 32, rounds: int = 15) -> dict[str, float]:
    """Best per-query seconds of every method at ``batch`` envs."""
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=42, action_dim=4)
    policy = FlowPolicy(cfg, Normalizer.fit(torch.randn(256, 42), torch.rand(256, 4)))
    policy.eval()
    h, d, r = cfg.chunk_length, cfg.action_dim, cfg.executed
    stats = LLMDStatistics.fit([policy.last_layer_features(torch.randn(2048, 42))])
    obs = torch.randn(batch, 42)
    acc_cfg = ACCConfig(executed=r)
    state = ACCState.zeros(batch, h, 3)
    tau_llmd, tau_acc = 1e9, 1e9
    cell = torch.full((d,), 0.05)
    prev = policy.sample_chunks(obs, samples)
    t = torch.rand(batch, samples)
    eps = torch.randn(batch, samples, h, d)

    def fixed_llmd():
        _, feats = policy.predict_action_chunk(obs, noise="fixed", return_features=True)
        return stats.score(feats)

    def parallel_llmd():
        _, feats = policy.predict_action_chunk(obs, noise="parallel", return_features=True)
        return stats.score(feats)

    def with_acc():
        chunk = policy.predict_action_chunk(obs)
        return acc_step(state, chunk[..., :3], acc_cfg)

    def fail():
        chunk, feats = policy.predict_action_chunk(obs, noise="fixed", return_features=True)
        s_llmd = stats.score(feats)
        _, s_acc = acc_step(state, chunk[..., :3], acc_cfg)
        return or_alarm([s_llmd, s_acc], [tau_llmd, tau_acc])

    def ace():
        return ace_scores(policy.sample_chunks(obs, samples), cell)

    def stac():
        cur = policy.sample_chunks(obs, samples)
        o = h - r
        return mmd_rbf_median(prev[:, :, r : r + o].flatten(-2), cur[:, :, :o].flatten(-2))

    def diff():
        chunk = policy.predict_action_chunk(obs)
        with torch.no_grad():
            return policy.flow_loss(obs, chunk, t, eps)

    fns = {
        "raw": lambda: policy.predict_action_chunk(obs),
        "+LLMD (fixed)": fixed_llmd,
        "+LLMD (parallel)": parallel_llmd,
        "+ACC": with_acc,
        "FAIL": fail,
        f"ACE x{samples}": ace,
        f"STAC x{samples}": stac,
        f"Diff x{samples}": diff,
    }
    with torch.no_grad():
        return interleaved(fns, rounds=rounds)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="write overhead.json/.png here")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--samples", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=15)
    args = parser.parse_args(argv)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    ms: dict[str, dict[str, float]] = {}
    ratios: dict[str, dict[str, float]] = {}
    for b in args.batches:
        best = measure(b, args.samples, args.rounds)
        key = f"batch {b}"
        ms[key] = {k: v * 1e3 for k, v in best.items()}
        ratios[key] = {k: v / best["raw"] for k, v in best.items()}
        print(f"{key}: raw sampling {ms[key]['raw']:.2f} ms per query")
        for k in best:
            print(f"  {k:>18}: {ms[key][k]:8.2f} ms  {ratios[key][k]:7.3f}x raw")
    methods = list(next(iter(ratios.values())))
    lines = [
        "| Method | "
        + " | ".join(f"{k} (ms)" for k in ms)
        + " | "
        + " | ".join(f"{k} (x raw)" for k in ratios)
        + " |",
        "|" + "---|" * (1 + 2 * len(ms)),
    ]
    for m in methods:
        lines.append(
            f"| {m} | "
            + " | ".join(f"{ms[k][m]:.2f}" for k in ms)
            + " | "
            + " | ".join(f"{ratios[k][m]:.3f}" for k in ratios)
            + " |"
        )
    doc = {
        "ms": ms,
        "ratios": ratios,
        "torch_threads": torch.get_num_threads(),
        "markdown": "\n".join(lines),
    }
    if args.out is not None:
        from vlafail_rl.report.figures import overhead_figure

        args.out.mkdir(parents=True, exist_ok=True)
        png = overhead_figure(ratios, args.out / "overhead.png")
        doc["figure"] = str(png)
        (args.out / "overhead.json").write_text(json.dumps(doc, indent=2) + "\n")
        print(f"written {args.out / 'overhead.json'} and {png}")
    return doc


if __name__ == "__main__":
    main()
