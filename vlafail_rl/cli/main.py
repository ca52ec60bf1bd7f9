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
from vlafail_rl.cli import (
    collect,
    demos,
    evaluate,
    pipeline,
    serve,
    suites,
    synthetic_demo,
    train,
)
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
    | Annotated[
        train.TrainMultitask,
        tyro.conf.subcommand("train-multitask", description=train.TrainMultitask.__doc__),
    ]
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
    | Annotated[serve.Serve, tyro.conf.subcommand("serve", description=serve.Serve.__doc__)]
)

_RUNNERS = {
    synthetic_demo.SyntheticDemo: synthetic_demo.main,
    demos.Demos: demos.main,
    suites.Suites: suites.main,
    train.Train: train.main_train,
    train.TrainMultitask: train.main_train_multitask,
    train.FitLLMD: train.main_fit,
    collect.Collect: collect.main_collect,
    collect.Calibrate: collect.main_calibrate,
    collect.Score: collect.main_score,
    evaluate.Evaluate: evaluate.main,
    PipelineConfig: pipeline.main,
    pipeline.Report: pipeline.main_report,
    serve.Serve: serve.main,
}


COMMANDS = (
    "pipeline",
    "report",
    "demos",
    "train",
    "train-multitask",
    "fit-llmd",
    "collect",
    "calibrate",
    "score",
    "evaluate",
    "serve",
    "suites",
    "synthetic-demo",
)
"""The subcommands, as the command table of the README lists them."""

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
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())  # a plugin module next to the user, as `python -m` finds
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
        try:
            importlib.import_module(name.strip())
        except ImportError:
            raise
        except Exception as err:  # the plugin's own code failed: name it, in one line
            raise _PluginError(
                f"importing plugin module {name.strip()!r} raised {type(err).__name__}: {err}"
            ) from err
    return rest


class _PluginError(ImportError):
    """A ``--plugin`` module raised while it was imported."""


_INTERRUPTED = False


def _on_sigint(signum: int, frame: object) -> None:
    """Notes the interrupt, then raises KeyboardInterrupt as Python's own handler does: an
    error that a library raises while it unwinds (a collector stopped mid-start) is then
    still reported as the interrupt it is."""
    global _INTERRUPTED
    _INTERRUPTED = True
    raise KeyboardInterrupt


def _interrupted_message(cmd: object) -> str:
    where = next(
        (getattr(cmd, a) for a in ("out", "run_dir", "out_dir") if getattr(cmd, a, None)), None
    )
    kept = f" in {where}" if where is not None else ""
    return (
        f"vlafail: interrupted; everything finished so far is kept{kept} (episodes, demos, "
        "stages); run the same command again to resume"
    )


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
        if debug:
            raise
        print(f"vlafail: error: --plugin: {err}", file=sys.stderr)
        return 2
    args = _renamed_flags(args)
    if args[:1] == ["--version"]:
        print(f"vlafail-rl {__version__}")
        return 0
    command = next((a for a in args if not a.startswith("-")), None)
    if command is not None and command not in COMMANDS:
        print(
            f"vlafail: error: unknown command {command!r}; the commands are "
            f"{', '.join(COMMANDS)} (vlafail --help)",
            file=sys.stderr,
        )
        return 2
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
    import signal

    global _INTERRUPTED
    _INTERRUPTED = False
    previous = signal.signal(signal.SIGINT, _on_sigint)
    try:
        _RUNNERS[type(cmd)](cmd)
    except KeyboardInterrupt:
        if debug:
            raise
        print(_interrupted_message(cmd), file=sys.stderr)
        return 130
    except _USER_ERRORS as err:
        if _INTERRUPTED and not debug:  # raised while unwinding from the interrupt
            print(_interrupted_message(cmd), file=sys.stderr)
            return 130
        if debug:
            raise
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"vlafail: error: {msg} (run with --debug for the traceback)", file=sys.stderr)
        return 2
    except Exception:
        # a native call the signal interrupted can fail with another error (pybind11 reports
        # an argument conversion cut short by the pending KeyboardInterrupt as a TypeError)
        if _INTERRUPTED and not debug:
            print(_interrupted_message(cmd), file=sys.stderr)
            return 130
        raise
    finally:
        signal.signal(signal.SIGINT, previous)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
