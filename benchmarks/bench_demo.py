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
``--json`` writes the numbers to a file. ``--baseline REV`` first runs the same command with
the package at git revision ``REV`` (a temporary worktree; the same interpreter and
dependencies) and prints the two runs' tables side by side: before / after measured in one
run on one machine.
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


ROOT = Path(__file__).resolve().parents[1]


def run_preset(preset: str, run_dir: Path, extra: list[str], tree: Path) -> tuple[list, float]:
    """Runs ``vlafail pipeline <preset>`` with the package of ``tree`` into ``run_dir``;
    returns its stage rows and the command's wall time."""
    cmd = [sys.executable, "-m", "vlafail_rl.cli.main", "pipeline", preset]
    cmd += ["--run-dir", str(run_dir), *extra]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(tree)}
    start = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, cwd=tree)
    return stage_times(run_dir), time.perf_counter() - start


def _summary(rows: list[tuple[str, str, float]]) -> dict[str, float]:
    """Seconds by stage, the collection stages summed into one row."""
    out: dict[str, float] = {}
    for _, name, sec in rows:
        key = "collection (every rollouts- stage)" if name.startswith("rollouts-") else name
        out[key] = out.get(key, 0.0) + sec
    return out


def comparison(before: list, after: list, label: str) -> str:
    """The before / after table by stage (collection summed), with the ratio."""
    b, a = _summary(before), _summary(after)
    out = [f"| stage | {label} s | this tree s | before / after |", "|---|---:|---:|---:|"]
    for name in list(dict.fromkeys([*b, *a])):
        x, y = b.get(name, 0.0), a.get(name, 0.0)
        ratio = f"{x / y:.2f}x" if y >= 0.5 else ""
        out.append(f"| {name} | {x:.0f} | {y:.0f} | {ratio} |")
    tb, ta = sum(b.values()), sum(a.values())
    out.append(f"| **stage total** | **{tb:.0f}** | **{ta:.0f}** | **{tb / ta:.2f}x** |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="quick")
    parser.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="kept (with --baseline also <run-dir>-baseline); must not exist yet",
    )
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument(
        "--baseline",
        default=None,
        metavar="REV",
        help="also run the preset with the package at git revision REV (a temporary "
        "worktree), first, and print the two side by side",
    )
    args = parser.parse_args(argv)
    if args.run_dir is not None and args.run_dir.exists():
        parser.error(f"--run-dir {str(args.run_dir)!r} exists: the benchmark needs a clean folder")
    scratch = Path(tempfile.mkdtemp(prefix="bench_demo_"))
    run_dir = args.run_dir or scratch / "run"
    before = machine_line()
    print(f"machine (before): {before}", flush=True)
    base_rows: list = []
    base_wall = None
    try:
        if args.baseline is not None:
            tree = scratch / "baseline-tree"
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), args.baseline],
                check=True,
                capture_output=True,
            )
            try:
                base_dir = scratch / "baseline-run"
                if args.run_dir is not None:  # kept beside it
                    base_dir = args.run_dir.with_name(args.run_dir.name + "-baseline")
                base_rows, base_wall = run_preset(args.preset, base_dir, extra, tree)
            finally:
                subprocess.run(
                    ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)],
                    check=False,
                )
        rows, wall = run_preset(args.preset, run_dir, extra, ROOT)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    load_after = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n`vlafail pipeline {args.preset}` from a clean folder, {' '.join(extra)}".rstrip())
    print(f"machine: {before}; load after {load_after:.2f}\n")
    print(table(rows))
    print(f"\nwall time of the command: {wall:.0f} s (stage total plus start-up and the report)")
    if args.baseline is not None:
        print(f"\nbaseline {args.baseline} (run first, same machine, same command):\n")
        print(table(base_rows))
        print(f"\nwall time of the command: {base_wall:.0f} s\n")
        print(comparison(base_rows, rows, args.baseline))
    result = {
        "preset": args.preset,
        "args": extra,
        "machine": before,
        "load_after": load_after,
        "wall_s": wall,
        "stages": [{"task": t, "stage": s, "seconds": sec} for t, s, sec in rows],
        **(
            {}
            if args.baseline is None
            else {
                "baseline": args.baseline,
                "baseline_wall_s": base_wall,
                "baseline_stages": [
                    {"task": t, "stage": s, "seconds": sec} for t, s, sec in base_rows
                ],
            }
        ),
    }
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
