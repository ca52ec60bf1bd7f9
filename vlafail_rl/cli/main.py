"""The ``vlafail`` command: one subcommand per stage of the workflow.

Subcommands are dataclasses parsed by tyro (readable ``--help``, no configs that execute
code).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from typing import Annotated

import tyro

from vlafail_rl import __version__
from vlafail_rl.cli import collect, demos, evaluate, pipeline, suites, synthetic_demo, train
from vlafail_rl.cli.common import setup_logging
from vlafail_rl.pipeline.config import PipelineConfig

Command = (
    Annotated[
        synthetic_demo.SyntheticDemo,
        tyro.conf.subcommand("synthetic-demo", description=synthetic_demo.SyntheticDemo.__doc__),
    ]
    | Annotated[demos.Demos, tyro.conf.subcommand("demos", description=demos.Demos.__doc__)]
    | Annotated[suites.Suites, tyro.conf.subcommand("suites", description=suites.Suites.__doc__)]
    | Annotated[train.Train, tyro.conf.subcommand("train", description=train.Train.__doc__)]
    | Annotated[train.FitLLMD, tyro.conf.subcommand("fit-llmd", description=train.FitLLMD.__doc__)]
    | Annotated[
        collect.Collect, tyro.conf.subcommand("collect", description=collect.Collect.__doc__)
    ]
    | Annotated[
        collect.Calibrate, tyro.conf.subcommand("calibrate", description=collect.Calibrate.__doc__)
    ]
    | Annotated[collect.Score, tyro.conf.subcommand("score", description=collect.Score.__doc__)]
    | Annotated[
        evaluate.Evaluate,
        tyro.conf.subcommand("evaluate", description=evaluate.Evaluate.__doc__),
    ]
    | pipeline.PipelineCommand
    | Annotated[
        pipeline.Report, tyro.conf.subcommand("report", description=pipeline.Report.__doc__)
    ]
)

_RUNNERS = {
    synthetic_demo.SyntheticDemo: synthetic_demo.main,
    demos.Demos: demos.main,
    suites.Suites: suites.main,
    train.Train: train.main_train,
    train.FitLLMD: train.main_fit,
    collect.Collect: collect.main_collect,
    collect.Calibrate: collect.main_calibrate,
    collect.Score: collect.main_score,
    evaluate.Evaluate: evaluate.main,
    PipelineConfig: pipeline.main,
    pipeline.Report: pipeline.main_report,
}


_USER_ERRORS = (ValueError, OSError, RuntimeError, KeyError)
"""Errors from bad input (arguments, files, a busy folder): one line, no traceback."""


_RENAMED_FLAGS: dict[str, dict[str, str]] = {
    # One name per concept (0.2): the old flags keep working until 0.3, with a warning.
    "pipeline": {
        "--demos": "--demos.num",
        "--demo-workers": "--demos.workers",
        "--train-steps": "--train.steps",
        "--batch-size": "--train.batch-size",
        "--lr": "--train.lr",
        "--train-eval-episodes": "--train.eval-episodes",
        "--calibration-rollouts": "--collect.calibration-rollouts",
        "--test-episodes": "--collect.test-episodes",
        "--suites": "--collect.suites",
        "--workers": "--collect.workers",
        "--calibration-sizes": "--calibration.sizes",
        "--alpha": "--calibration.cp-alpha",
        "--baselines": "--baselines.detectors",
        "--samples": "--baselines.samples",
        "--ace-alpha": "--baselines.ace-alpha",
        "--lam": "--llmd.lam",
        "--v-min": "--acc.v-min",
        "--ema": "--acc.ema",
        "--overlaps": "--acc.overlaps",
    },
    "collect": {"--ema": "--acc-ema"},
    "train": {"--ema": "--weight-ema"},
    "calibrate": {"--alpha": "--cp-alpha"},
    "synthetic-demo": {
        "--alpha": "--cp-alpha",
        "--ema": "--acc-ema",
        "--world.horizon": "--world.chunk-length",
    },
}
_RENAMED_PREFIXES = {"pipeline": {"--arch.": "--train.arch."}}


def _renamed_flags(args: list[str]) -> list[str]:
    """Rewrites flags renamed in 0.2 to their new names, warning once per flag."""
    command = next((a for a in args if not a.startswith("-")), None)
    table = _RENAMED_FLAGS.get(command or "", {})
    prefixes = _RENAMED_PREFIXES.get(command or "", {})
    out = []
    for a in args:
        flag, eq, value = a.partition("=")
        new = table.get(flag)
        if new is None:
            new = next(
                (n + flag[len(o) :] for o, n in prefixes.items() if flag.startswith(o)), None
            )
        if new is not None:
            print(
                f"vlafail: {flag} is deprecated and will be removed in 0.3; use {new}",
                file=sys.stderr,
            )
            a = new + eq + value
        out.append(a)
    return out


def _import_plugins(args: list[str]) -> list[str]:
    """Imports the modules named by ``--plugin MODULE`` (repeatable) and ``VLAFAIL_PLUGINS``
    (comma-separated), e.g. code that calls ``register_task`` / ``register_suite`` /
    ``register_detector`` / ``register_policy_format``; returns the other arguments."""
    import importlib

    names = [m for m in os.environ.get("VLAFAIL_PLUGINS", "").split(",") if m.strip()]
    rest: list[str] = []
    it = iter(args)
    for a in it:
        if a == "--plugin":
            names.append(next(it, ""))
        elif a.startswith("--plugin="):
            names.append(a.split("=", 1)[1])
        else:
            rest.append(a)
    for name in names:
        if not name.strip():
            raise ImportError("--plugin needs a module name")
        importlib.import_module(name.strip())
    return rest


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``vlafail`` console script.

    Errors caused by bad input print one line naming the argument or file and exit with code
    2; ``--debug`` (anywhere on the command line) or ``VLAFAIL_DEBUG=1`` shows the traceback.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args or os.environ.get("VLAFAIL_DEBUG", "") not in ("", "0")
    quiet = "--quiet" in args or "-q" in args
    bars = "--progress" in args
    args = [a for a in args if a not in ("--debug", "--quiet", "-q", "--progress")]
    try:
        args = _import_plugins(args)
    except ImportError as err:
        print(f"vlafail: error: --plugin: {err}", file=sys.stderr)
        return 2
    args = _renamed_flags(args)
    if args[:1] == ["--version"]:
        print(f"vlafail-rl {__version__}")
        return 0
    try:
        cmd = tyro.cli(
            Command,
            args=args,
            prog="vlafail",
            description=f"vlafail-rl {__version__}: runtime failure detection (LLMD, ACC, FAIL) "
            "for chunked flow-matching robot policies. Options of every command: --quiet "
            "(warnings and errors only, no progress), --progress (progress bars even when "
            "output is not a terminal; by default a terminal gets bars and a file gets log "
            "lines), --debug (debug logs and tracebacks), --plugin MODULE (import your own "
            "tasks, suites, detectors or policy formats first); --version prints the version.",
        )
    except ValueError as err:  # a dataclass __post_init__ refusing an argument's value
        if debug:
            raise
        print(f"vlafail: error: {err}", file=sys.stderr)
        return 2
    from vlafail_rl._progress import set_progress_mode

    setup_logging(verbose=debug, quiet=quiet)
    set_progress_mode("off" if quiet else "bar" if bars else "auto")
    # before any work: the threads torch starts from here on inherit it (vlafail_rl._numerics)
    from vlafail_rl._numerics import flush_denormals_in_process

    flush_denormals_in_process()
    try:
        _RUNNERS[type(cmd)](cmd)
    except _USER_ERRORS as err:
        if debug:
            raise
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"vlafail: error: {msg} (run with --debug for the traceback)", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
