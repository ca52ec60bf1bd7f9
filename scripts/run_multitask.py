"""The multi-task benchmark: one instruction-conditioned policy for five tasks, every state
and language suite, three seeds, published as ``docs/results-multitask.md``.

The policy comes from ``vlafail train-multitask`` (its ``--out`` is ``--pipeline.ckpt-root``)
and its demos (``--pipeline.demo-root``, a folder per task): the LLMD statistics are fitted on
all five tasks' demos (``llmd.scope = "all"``). Every stage is cached, so a rerun recomputes
only what changed. The same flags as ``scripts/run_benchmark.py``, starting from the
``multitask`` preset.

Usage::

    .venv/bin/python scripts/run_multitask.py --pipeline.ckpt-root runs/multitask \\
        --pipeline.demo-root data/demos
    .venv/bin/python scripts/run_multitask.py --pipeline.collect.noise parallel \\
        --pipeline.run-dir runs/pipeline/multitask-parallel \\
        --docs docs/results-multitask-parallel.md ...       # actions from fresh noise
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from run_benchmark import Args, main

from vlafail_rl.pipeline import PRESETS

if __name__ == "__main__":
    main(
        default=Args(
            pipeline=replace(PRESETS["multitask"]),
            docs=Path("docs/results-multitask.md"),
            overhead=False,
            command="scripts/run_multitask.py",
        )
    )
