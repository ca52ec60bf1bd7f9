"""The README's code runs as written (docs that run)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README has no python example"
    monkeypatch.chdir(tmp_path)
    for block in blocks:
        exec(compile(block.replace("/tmp/", f"{tmp_path}/"), str(README), "exec"), {})


def test_readme_names_the_two_commands():
    text = README.read_text()
    assert "make demo" in text and "make test" in text


DOCS = README.parent / "docs"


def _blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


def _run_as_script(block: str, tmp_path: Path, name: str) -> str:
    """Runs a docs example as a user's script file (spawned workers import it)."""
    import subprocess
    import sys

    script = tmp_path / f"{name}.py"
    script.write_text(block)
    proc = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


@pytest.mark.slow
def test_docs_envs_examples_run_as_written(tmp_path):
    """The failure prevented: the ParallelEnv example failed as a script (no main guard)."""
    from vlafail_rl.envs import list_suites, unregister_suite, unregister_task

    first, second = _blocks(DOCS / "envs.md")
    out = _run_as_script(first, tmp_path, "envs_example")
    assert "torch.Size([4, 16, 4]) torch.Size([2, 2, 16, 4])" in out
    try:
        exec(compile(second, str(DOCS / "envs.md"), "exec"), {})
        assert {"late-4", "pick-heavy"} <= set(list_suites("PickCube"))
        assert "late-4" in list_suites("PokeCube") and "pick-heavy" not in list_suites("PokeCube")
    finally:
        unregister_suite("late-4")
        unregister_suite("pick-heavy")
        unregister_task("PokeCube")


@pytest.mark.slow
def test_docs_distributed_close_collector_example_runs_and_exits(tmp_path):
    (block,) = _blocks(DOCS / "distributed.md")
    out = _run_as_script(block, tmp_path, "close_collector_example")
    assert out.count("torch.Size([2, 2, 16, 4])") == 2
