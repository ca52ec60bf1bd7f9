"""The report's warning where the Time control (elapsed fraction of the horizon) does as well
as the best detector: it says whether Time beats the detector or lies within its interval."""

from __future__ import annotations

import math

from vlafail_rl.report.readings import time_warnings


def _doc(time_aucpr: float, fail: tuple[float, float], llmd: tuple[float, float]) -> dict:
    def stat(mean: float, hw: float) -> dict:
        return {"mean": mean, "half_width": hw}

    summary = {
        "fail": {"aucpr": stat(*fail), "aucpdt": stat(0.3, 0.01)},
        "llmd": {"aucpr": stat(*llmd), "aucpdt": stat(0.2, 0.01)},
    }
    time = {"aucpr": {"mean": time_aucpr}, "aucpdt": {"mean": 0.9}}
    reading = {"summary": summary, "time": time, "prefix": {}}
    return {
        "task": "PickCube",
        "protocols": ["end-on-success"],
        "readings": {"end-on-success": reading},
    }


def test_time_above_the_best_detector_is_said_to_beat_it():
    (line,) = time_warnings([_doc(0.957, (0.864, 0.004), (0.851, 0.013))])
    assert "AUCPR 0.957 beats the best detector (FAIL, 0.864 ± 0.004)" in line
    assert line.startswith("Warning (PickCube, end-on-success, whole episodes)")


def test_time_inside_the_interval_but_below_the_mean_is_within_it():
    (line,) = time_warnings([_doc(0.862, (0.864, 0.004), (0.851, 0.013))])
    assert "AUCPR 0.862 is within the 95% CI of the best detector (FAIL, 0.864 ± 0.004)" in line


def test_time_below_the_interval_gives_no_warning_and_one_seed_says_no_ci():
    assert time_warnings([_doc(0.850, (0.864, 0.004), (0.851, 0.013))]) == []
    (line,) = time_warnings([_doc(0.9, (0.864, math.nan), (0.851, math.nan))])
    assert "matches or beats the best detector (FAIL, 0.864; one seed, no CI)" in line
