"""``vlafail evaluate``: the metrics table for scores you computed yourself.

The input is a JSON file (it loads without executing code)::

    {
      "failed": [true, false, ...],                  # one label per episode
      "scores": {"llmd": [[...], ...], "acc": ...},  # per detector: per-episode step scores
      "thresholds": {"llmd": 12.3, "acc": 0.4}       # optional, e.g. from `calibrate`
    }

If both ``llmd`` and ``acc`` are present a FAIL row is added (rank fusion for the
threshold-free metrics, the OR rule at the thresholds).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from vlafail_rl._io import atomic_write_text, check_output_file
from vlafail_rl.cli.common import json_dumps


@dataclass
class Evaluate:
    """Print AUCPR, AUCPDT and threshold metrics for per-step scores stored in a JSON file."""

    scores: Path
    """JSON file with "failed", "scores" and optionally "thresholds"."""
    output: Path | None = None
    """Optional path for the metrics as JSON."""

    def run(self) -> dict:
        from vlafail_rl.detectors import fail_members, rank_fusion
        from vlafail_rl.metrics.summary import evaluate_detectors

        if not self.scores.is_file():
            raise FileNotFoundError(f"no scores file at {self.scores}")
        try:
            doc = json.loads(self.scores.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{self.scores} is not valid JSON: {err}") from None
        for key in ("failed", "scores"):
            if key not in doc:
                raise ValueError(f"{self.scores} lacks the key {key!r}")
        scores = doc["scores"]
        if not isinstance(scores, dict) or not scores:
            raise ValueError(f"{self.scores}: 'scores' must map detector names to episodes")
        thresholds = doc.get("thresholds")
        if thresholds is not None:
            if not isinstance(thresholds, dict):
                raise ValueError(f"{self.scores}: 'thresholds' must map detector names to numbers")
            for name, value in thresholds.items():
                ok = isinstance(value, (int, float)) and not isinstance(value, bool)
                if not ok or not math.isfinite(value) or value < 0:
                    raise ValueError(
                        f"{self.scores}: the threshold of {name!r} must be a finite number >= 0, "
                        f"got {value!r} (null marks a calibration with too few successes for "
                        "alpha: recalibrate with more)"
                    )
        members = fail_members()
        fused = None
        if set(members) <= scores.keys():
            fused = rank_fusion(*(scores[m] for m in members))
        return evaluate_detectors(scores, doc["failed"], thresholds, fused, members)


def main(cmd: Evaluate) -> None:
    from vlafail_rl.metrics.summary import format_table

    rows = cmd.run()
    print(format_table(rows))
    if cmd.output is not None:
        atomic_write_text(check_output_file(cmd.output, "--output"), json_dumps(rows) + "\n")
        print(f"\nMetrics written to {cmd.output}")
