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
    max_mb: int = 1024
    """Largest scores file read (MB); parsing takes about 3-4 times its size in memory."""

    def _read(self) -> dict:
        if not self.scores.is_file():
            raise FileNotFoundError(f"no scores file at {self.scores}")
        size = self.scores.stat().st_size
        if size > self.max_mb * 1e6:
            raise ValueError(
                f"{self.scores} is {size / 1e6:.0f} MB, more than --max-mb {self.max_mb} (reading "
                "it takes 3-4 times that in memory); raise --max-mb if it is meant"
            )
        with open(self.scores, "rb") as fh:
            head = fh.read(4096).lstrip()
        if not head.startswith(b"{"):
            raise ValueError(f"{self.scores} is not a JSON object (it does not start with '{{')")
        try:
            doc = json.loads(self.scores.read_bytes())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{self.scores} is not valid JSON: {err}") from None
        if not isinstance(doc, dict):
            raise ValueError(f"{self.scores} must hold a JSON object")
        return doc

    def run(self) -> dict:
        try:
            return self._evaluate(self._read())
        except (ValueError, TypeError) as err:
            msg = str(err)
            raise ValueError(msg if str(self.scores) in msg else f"{self.scores}: {msg}") from None

    def _evaluate(self, doc: dict) -> dict:
        from vlafail_rl.detectors import fail_members, rank_fusion
        from vlafail_rl.metrics.summary import evaluate_detectors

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
