"""Start-up cost of the command line, as ratios measured side by side in one run.

``vlafail --help`` and ``vlafail pipeline quick --help`` (which build the whole parser,
config defaults included) against a bare ``python -c pass`` and against ``import torch``
(what every command paid before the configs moved into torch-free modules). Aim: ``--help``
under 1 s on the 2-core machine.

Run: ``make bench`` or ``.venv/bin/python -m benchmarks.bench_cli``.
"""

from __future__ import annotations

import subprocess
import sys

from benchmarks._timing import interleaved


def _run(*args: str) -> None:
    subprocess.run([sys.executable, *args], check=True, capture_output=True)


def main() -> None:
    times = interleaved(
        {
            "python -c pass": lambda: _run("-c", "pass"),
            "python -c 'import torch'": lambda: _run("-c", "import torch"),
            "vlafail --help": lambda: _run("-m", "vlafail_rl.cli.main", "--help"),
            "vlafail pipeline quick --help": lambda: _run(
                "-m", "vlafail_rl.cli.main", "pipeline", "quick", "--help"
            ),
        },
        rounds=5,
    )
    base = times["python -c pass"]
    for name, t in times.items():
        print(f"{name:32s} {t * 1000:7.0f} ms  {t / base:5.1f}x python -c pass")
    verdict = "met" if times["vlafail --help"] < 1.0 else "not met"
    print(f"aim: vlafail --help under 1 s: {verdict}")


if __name__ == "__main__":
    main()
