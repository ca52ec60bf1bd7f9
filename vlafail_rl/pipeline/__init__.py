"""The end-to-end pipeline: demos -> fine-tune -> fit LLMD -> calibrate -> collect ->
replay baselines -> evaluate -> report, each stage cached under a run directory.

- :class:`PipelineConfig` and :data:`PRESETS` (``default``, ``quick``, ``full``);
- :func:`run_pipeline`;
- :class:`StageCache`: the stage cache (skips stages whose inputs are unchanged).
"""

from __future__ import annotations

from vlafail_rl._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "PRESETS": "config",
        "PipelineConfig": "config",
        "StageCache": "cache",
        "preset": "config",
        "run_pipeline": "run",
    },
)

__all__ = ["PRESETS", "PipelineConfig", "StageCache", "preset", "run_pipeline"]
