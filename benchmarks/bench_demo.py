"""What ``make demo`` costs: the quick preset from a clean run folder, each stage's time and the
total, with the machine it ran on.

Runs ``vlafail pipeline quick`` (or another preset) in a fresh folder as a user's first run
does (nothing cached; demonstrations generated, the policy trained), then reads each stage's
recorded time from its ``stage.json`` and prints a table: stage, seconds, share of the total,
with the collection stages also summed. The header line names the CPU, its measured float32
matmul peak on 1 and all threads (scale a figure to your machine by the ratio of peaks), the
load average before and after, and the date: a figure measured on a shared machine says so.

Run: ``.venv/bin/python -m benchmarks.bench_demo`` (minutes to tens of minutes on 2 cores);
``--run-dir`` keeps the folder (default: a temporary one, removed afterwards), ``--preset``
names another preset, and anything after ``--`` goes to ``vlafail pipeline <preset>``.
``--json`` writes the numbers to a file.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks._timing import machine_line


def stage_times(run_dir: Path) -> list[tuple[str, str, float]]:
    """``(task, stage, seconds)`` of every finished stage of a run folder, in run order."""
    rows = []
    for record in run_dir.glob("*/*/stage.json"):
        doc = json.loads(record.read_text())
        if doc.get("done") and "seconds" in doc:
            rows.append((record.parent.parent.name, record.parent.name, float(doc["seconds"])))
    return sorted(
        rows, key=lambda r: (r[0], (run_dir / r[0] / r[1] / "stage.json").stat().st_mtime)
    )


def table(rows: list[tuple[str, str, float]]) -> str:
    """The stage table in Markdown, collection stages summed below it."""
    total = sum(s for *_, s in rows) or 1.0
    out = ["| task | stage | seconds | share |", "|---|---|---:|---:|"]
    out += [f"| {t} | {name} | {s:.0f} | {s / total:.0%} |" for t, name, s in rows]
    collect = [s for _, name, s in rows if name.startswith("rollouts-")]
    if collect:
        out.append(
            f"| | {len(collect)} collection stages | {sum(collect):.0f} | "
            f"{sum(collect) / total:.0%} |"
        )
    out.append(f"| | **stage total** | **{total:.0f}** | |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--run-dir", type=Path, default=None, help="kept; must not exist yet")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.run_dir is not None and args.run_dir.exists():
        parser.error(f"--run-dir {str(args.run_dir)!r} exists: the benchmark needs a clean folder")
    scratch = None if args.run_dir else Path(tempfile.mkdtemp(prefix="bench_demo_"))
    run_dir = args.run_dir or scratch / "run"
    before = machine_line()
    print(f"machine (before): {before}", flush=True)
    cmd = [sys.executable, "-m", "vlafail_rl.cli.main", "pipeline", args.preset]
    cmd += ["--run-dir", str(run_dir), *extra]
    start = time.perf_counter()
    try:
        subprocess.run(cmd, check=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        wall = time.perf_counter() - start
        rows = stage_times(run_dir)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    load_after = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n`vlafail pipeline {args.preset}` from a clean folder, {' '.join(extra)}".rstrip())
    print(f"machine: {before}; load after {load_after:.2f}\n")
    print(table(rows))
    print(f"\nwall time of the command: {wall:.0f} s (stage total plus start-up and the report)")
    result = {
        "preset": args.preset,
        "args": extra,
        "machine": before,
        "load_after": load_after,
        "wall_s": wall,
        "stages": [{"task": t, "stage": s, "seconds": sec} for t, s, sec in rows],
    }
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
