"""Timing helpers for the benchmarks: best-of-repeats wall time, measured side by side, and
the line that names the machine a figure was measured on."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path


def best_time(fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> float:
    """Minimum wall time in seconds of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def interleaved(fns: dict[str, Callable[[], object]], rounds: int = 7) -> dict[str, float]:
    """Best time of each function, alternating between them so that drift hits all alike."""
    for fn in fns.values():
        fn()
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(rounds):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo on Linux, else the platform's word)."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def matmul_peak(threads: int, size: int = 1024, repeats: int = 5) -> float:
    """Best float32 GFLOP/s of a square ``size`` matmul on ``threads`` threads (restored)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        a, b, out = torch.randn(size, size), torch.randn(size, size), torch.empty(size, size)
        seconds = best_time(lambda: torch.mm(a, b, out=out), repeats=repeats)
    finally:
        torch.set_num_threads(before)
    return 2 * size**3 / seconds / 1e9


def machine_line() -> str:
    """One line naming the machine, so that a reader can scale a timing to theirs: CPU model,
    cores, the measured matmul peak on 1 thread and on all cores, the load and the date."""
    import datetime
    import os

    cores = os.cpu_count() or 1
    peaks = f"{matmul_peak(1):.0f}" + (f" / {matmul_peak(cores):.0f}" if cores > 1 else "")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    today = datetime.date.today().isoformat()
    return (
        f"{cpu_model()}, {cores} cores, float32 matmul peak {peaks} GFLOP/s "
        f"(1{f' / {cores}' if cores > 1 else ''} threads), load {load:.2f}, {today}"
    )
