"""The CLI's help: plain words, every subcommand, enumerations as choices, fast to start."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from vlafail_rl.cli.main import main

COMMANDS = [
    ["synthetic-demo"], ["demos"], ["suites"], ["train"], ["fit-llmd"], ["collect"],
    ["calibrate"], ["score"], ["evaluate"], ["report"], ["serve"],
    ["pipeline"], ["pipeline", "quick"], ["pipeline", "default"], ["pipeline", "full"],
]  # fmt: skip
MARKUP = re.compile(r"``|`|:class:|:func:|:meth:|:mod:|:data:")


@pytest.mark.parametrize("cmd", COMMANDS, ids=" ".join)
def test_every_subcommand_help_renders_without_markup(cmd, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*cmd, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "usage: vlafail" in out
    assert not MARKUP.search(out), MARKUP.search(out).group(0)


def test_top_level_help_lists_commands_version_debug_and_presets_have_descriptions(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    for name in ("pipeline", "report", "collect", "evaluate", "--version", "--debug", "--plugin"):
        assert name in out
    with pytest.raises(SystemExit):
        main(["pipeline", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "make demo" in out and "six-task benchmark" in out


@pytest.mark.parametrize(
    ("args", "choices"),
    [
        (["collect", "--ckpt", "c", "--stats", "s", "--noise", "wild"], "fixed,parallel"),
        (["collect", "--ckpt", "c", "--stats", "s", "--backend", "mpi"], "process,ray"),
        (["train", "--wandb-mode", "loud"], "offline,online,disabled"),
        (["pipeline", "quick", "--wandb-mode", "loud"], "offline,online,disabled"),
    ],
)
def test_enumerations_reject_a_bad_value_naming_the_choices(args, choices, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(args)
    assert exit_info.value.code == 2
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert (
        choices.replace(",", ", ") in err
        or choices in err
        or all(c in err for c in choices.split(","))
    )


def test_help_imports_neither_torch_nor_the_simulator():
    code = (
        "import sys\n"
        "from vlafail_rl.cli.main import main\n"
        "try:\n    main(['pipeline', 'quick', '--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('torch', 'torchrl', 'tensordict', 'mani_skill', 'sapien') "
        "if m in sys.modules]\n"
        "print('HEAVY', heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "HEAVY []" in out.stdout
