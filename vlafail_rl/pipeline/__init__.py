"""The end-to-end pipeline: demos -> fine-tune -> fit LLMD -> calibrate -> collect ->
replay baselines -> evaluate -> report, each stage cached under a run directory.

- :class:`PipelineConfig` and :data:`PRESETS` (``default``, ``quick``, ``full``);
- :func:`run_pipeline`;
- :class:`StageCache`: the stage cache (skips stages whose inputs are unchanged).
"""

from __future__ import annotations

from vlafail_rl.pipeline.cache import StageCache
from vlafail_rl.pipeline.config import PRESETS, PipelineConfig, preset
from vlafail_rl.pipeline.run import run_pipeline

__all__ = ["PRESETS", "PipelineConfig", "StageCache", "preset", "run_pipeline"]
