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
    .venv/bin/python scripts/run_multitask.py --rgb --pipeline.ckpt-root runs/multitask-rgb \
        --pipeline.demo-root data/demos-rgb                  # the image policy

``--rgb`` (first) starts from the ``multitask-rgb`` preset instead (one image policy for
PickCube and PushCube, every image and language suite) and publishes
``docs/results-multitask-rgb.md``.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

from run_benchmark import Args, main

from vlafail_rl.pipeline import PRESETS

if __name__ == "__main__":
    rgb = sys.argv[1:2] == ["--rgb"]
    name = "multitask-rgb" if rgb else "multitask"
    main(
        sys.argv[2:] if rgb else sys.argv[1:],
        default=Args(
            pipeline=replace(PRESETS[name]),
            docs=Path(f"docs/results-{name}.md"),
            overhead=False,
            command="scripts/run_multitask.py" + (" --rgb" if rgb else ""),
        ),
    )
