"""Per-query cost of the policy's noise modes and of the sampling baselines, as ratios.

All measured side by side in one run (interleaved, best of repeats) on a policy of the default
architecture (width 128, depth 3, H = 16, K = 10 Euler steps), state observations:

- ``random`` sampling (raw), ``fixed`` with LLMD features (targets: <= 1.02x raw),
  ``parallel`` with features (target: <= 1.15x raw);
- 32-sample baselines: ACE and STAC need 32 sampled chunks, Diff 32 flow-loss evaluations.

Run: ``make bench`` or ``.venv/bin/python -m benchmarks.bench_policy``.
"""

from __future__ import annotations

import torch

from benchmarks._timing import interleaved
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer


def main(batch: int = 1, samples: int = 32) -> None:
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=42, action_dim=4)
    norm = Normalizer.fit(torch.randn(256, 42), torch.rand(256, 4))
    policy = FlowPolicy(cfg, norm).eval()
    obs = torch.randn(batch, 42)
    t = torch.rand(batch, samples)
    eps = torch.randn(batch, samples, cfg.chunk_length, cfg.action_dim)
    chunk = policy.predict_action_chunk(obs)

    def diff():
        with torch.no_grad():
            return policy.flow_loss(obs, chunk, t, eps)

    fns = {
        "random": lambda: policy.predict_action_chunk(obs),
        "fixed+llmd": lambda: policy.predict_action_chunk(obs, noise="fixed", return_features=True),
        "parallel+llmd": lambda: policy.predict_action_chunk(
            obs, noise="parallel", return_features=True
        ),
        f"sample x{samples} (ACE/STAC)": lambda: policy.sample_chunks(obs, samples),
        f"diff x{samples}": diff,
    }
    best = interleaved(fns, rounds=15)
    raw = best["random"]
    print(f"policy (batch {batch}): random sampling {raw * 1e3:.2f} ms per query")
    for name, sec in best.items():
        if name != "random":
            print(f"  {name}: {sec * 1e3:.2f} ms = {sec / raw:.3f}x raw")


if __name__ == "__main__":
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    main(batch=1)
    main(batch=16)
