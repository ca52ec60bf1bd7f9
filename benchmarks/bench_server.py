"""Per-query cost of a served policy against the same policy in-process, side by side.

A policy of the default architecture (width 128, depth 3, H = 16, R = 8, K = 10 Euler steps)
is saved, served by ``vlafail serve`` in a subprocess (loopback, ``--max-batch 1``; once with
torch's default threads, once with ``--threads 1``), and
queried the way collection queries it (``predict_with_features`` from ``a0*``): in-process and
through :class:`~vlafail_rl.policies.remote.RemotePolicy`, in interleaved rounds, best time of
each, at batch 1 and 16. The served answers are checked equal to the in-process ones.

Run: ``.venv/bin/python -m benchmarks.bench_server [--out DIR]``; writes ``DIR/server.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from benchmarks._timing import interleaved
from vlafail_rl.policies import (
    FlowPolicy,
    FlowPolicyConfig,
    Normalizer,
    load_chunked_policy,
    save_policy,
)


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _measure(local, root: Path, threads: int, rounds: int) -> list[dict]:
    """Rows of in-process against served times, the server on ``threads`` (0: all)."""
    address = root / f"served-{threads}"
    server = subprocess.Popen(
        [
            *(sys.executable, "-m", "vlafail_rl.cli.main", "serve", "--ckpt", str(root / "ckpt")),
            *("--address", str(address), "--port", "0", "--max-batch", "1"),
            *("--threads", str(threads)),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    rows = []
    try:
        deadline = time.time() + 60
        while not (address / "config.json").is_file():
            if server.poll() is not None or time.time() > deadline:
                raise RuntimeError("vlafail serve did not start")
            time.sleep(0.1)
        remote, _ = load_chunked_policy(address)
        for b in (1, 16):
            batch = TensorDict({"observation": torch.randn(b, 42)}, [b])
            a0 = local.prior_noise.expand(b, *local.noise_shape)
            for mine, theirs in zip(
                remote.predict_with_features(batch, a0),
                local.predict_with_features(batch, a0),
                strict=True,
            ):
                assert torch.equal(mine, theirs), "the served answer differs from in-process"
            best = interleaved(
                {
                    "in-process": lambda batch=batch, a0=a0: local.predict_with_features(batch, a0),
                    "served": lambda batch=batch, a0=a0: remote.predict_with_features(batch, a0),
                },
                rounds=rounds,
            )
            rows.append(
                {
                    "server_threads": threads or torch.get_num_threads(),
                    "batch": b,
                    "in_process_ms": 1e3 * best["in-process"],
                    "served_ms": 1e3 * best["served"],
                    "overhead_ms": 1e3 * (best["served"] - best["in-process"]),
                    "ratio": best["served"] / best["in-process"],
                }
            )
        remote.close()
    finally:
        server.kill()
        server.wait()
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/bench"))
    parser.add_argument("--rounds", type=int, default=30)
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    root = Path(tempfile.mkdtemp())
    cfg = FlowPolicyConfig(obs_dim=42, action_dim=4)
    policy = FlowPolicy(cfg, Normalizer.fit(torch.randn(256, 42), torch.rand(256, 4)))
    save_policy(policy.eval(), root / "ckpt")
    local, _ = load_chunked_policy(root / "ckpt")
    rows = []
    for threads in (0, 1):
        rows += _measure(local, root, threads, args.rounds)
    result = {
        "machine": {"cpu": _cpu(), "threads": torch.get_num_threads()},
        "date": time.strftime("%Y-%m-%d"),
        "rows": rows,
    }
    lines = [
        "| server threads | batch | in-process ms | served ms | overhead ms | ratio |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['server_threads']} | {r['batch']} | {r['in_process_ms']:.2f} | "
            f"{r['served_ms']:.2f} | "
            f"{r['overhead_ms']:.2f} | {r['ratio']:.3f} |"
        )
    result["table"] = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "server.json").write_text(json.dumps(result, indent=2))
    print(f"{result['machine']['cpu']}, {result['machine']['threads']} threads\n{result['table']}")
    return result


if __name__ == "__main__":
    main()
