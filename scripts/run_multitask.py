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
    .venv/bin/python scripts/run_multitask.py --six --pipeline.ckpt-root runs/multitask6 \
        --pipeline.demo-root data/demos-pose                 # all six tasks

``--rgb`` (first) starts from the ``multitask-rgb`` preset instead (one image policy for
PickCube and PushCube, every image and language suite) and publishes
``docs/results-multitask-rgb.md``; ``--six`` (first) from the ``multitask6`` preset (one
policy for all six tasks) and publishes ``docs/results-multitask6.md`` (give ``--docs
docs/results-multitask6-modes.md`` for the policy whose tasks act in their own control modes).
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

from run_benchmark import Args, main

from vlafail_rl.pipeline import PRESETS

VARIANTS = {"--rgb": "multitask-rgb", "--six": "multitask6"}

if __name__ == "__main__":
    variant = sys.argv[1] if sys.argv[1:2] and sys.argv[1] in VARIANTS else None
    name = VARIANTS.get(variant or "", "multitask")
    main(
        sys.argv[2:] if variant else sys.argv[1:],
        default=Args(
            pipeline=replace(PRESETS[name]),
            docs=Path(f"docs/results-{name}.md"),
            overhead=False,
            command="scripts/run_multitask.py" + (f" {variant}" if variant else ""),
        ),
    )
