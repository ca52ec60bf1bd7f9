"""The full benchmark: six tasks, ID and every OOD suite, three seeds, and the overhead plot.

Runs the overhead benchmark (``benchmarks/bench_overhead.py``) into the run directory, then
``vlafail pipeline full`` (every stage cached: a rerun recomputes only what changed), then
copies the report into ``docs/results.md`` with its figures under ``docs/results/``.

Usage::

    .venv/bin/python scripts/run_benchmark.py                   # everything (hours on 2 cores)
    .venv/bin/python scripts/run_benchmark.py --pipeline.tasks PickCube --pipeline.seeds 1
    .venv/bin/python scripts/run_benchmark.py --pipeline.ckpt-root runs/train \
        --pipeline.demo-root data/demos                         # reuse trained checkpoints

Any pipeline field can be overridden with ``--pipeline.<field>``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import tyro

from vlafail_rl.pipeline import PRESETS, PipelineConfig, run_pipeline
from vlafail_rl.pipeline.run import report_from_cache
from vlafail_rl.report.publish import appendix_section, publish


@dataclass
class Args:
    pipeline: PipelineConfig = field(default_factory=lambda: replace(PRESETS["full"]))
    docs: Path = Path("docs/results.md")
    """Where the report is copied (figures go to <docs without .md>/figures)."""
    overhead: bool = True
    """Run the overhead benchmark first (skipped when its result exists in the run dir)."""
    command: str = "scripts/run_benchmark.py"
    """How this run was invoked (written into docs/results.md)."""
    preamble: Path | None = None
    """Markdown inserted after the header of docs/results.md (e.g. how this run was made)."""
    appendix: tuple[Path, ...] = ()
    """Published pages appended after the report, each under its own heading (e.g.
    docs/results-rgb.md, the image benchmark); their generated-page header lines are dropped."""
    report_only: bool = False
    """Only rebuild the report from the run's finished stages (tasks not finished are left
    out and named) and publish it."""


def main(argv: list[str] | None = None, default: Args | None = None) -> dict:
    """Runs (or, with ``--report-only``, reads) the pipeline and publishes its report;
    ``default`` replaces the defaults the flags override (e.g. another preset's)."""
    args = tyro.cli(Args, args=argv, default=default)
    cfg = args.pipeline
    cfg.run_dir.mkdir(parents=True, exist_ok=True)
    if args.overhead and not (cfg.run_dir / "overhead.json").is_file():
        from benchmarks import bench_overhead

        bench_overhead.main(["--out", str(cfg.run_dir)])
    if args.report_only:
        result = report_from_cache(cfg.run_dir, cfg.tasks, figures=cfg.figures)
        if result["missing"]:
            print(f"Not finished (left out): {', '.join(result['missing'])}")
    else:
        result = run_pipeline(cfg)
    report = Path(result["report"]["markdown"])
    preamble = args.preamble.read_text() if args.preamble is not None else ""
    appendix = tuple(appendix_section(page) for page in args.appendix)
    docs = publish(report, args.docs, args.command, preamble, appendix)
    print(f"Report: {report}\nPublished: {docs}")
    return {**result, "docs": docs}


if __name__ == "__main__":
    main()
