"""report/build.py's settings lines (pure functions on the run's config)."""

from __future__ import annotations

from dataclasses import asdict

from vlafail_rl.pipeline.config import PRESETS
from vlafail_rl.report.build import baselines_line


def test_the_report_names_the_baselines_sample_count_against_the_papers():
    quick = asdict(PRESETS["quick"])
    assert baselines_line(quick) == (
        "Baselines (ACE, STAC, Diff): 8 policy samples per replayed step (the paper uses 32)."
    )
    full = asdict(PRESETS["full"])
    assert baselines_line(full).endswith("32 policy samples per replayed step (the paper's count).")
    none = asdict(PRESETS["full"])
    none["baselines"]["detectors"] = ()
    assert baselines_line(none) is None
    assert baselines_line({}) is None  # a run folder from before the setting was recorded
