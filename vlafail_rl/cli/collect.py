"""``vlafail collect`` and ``vlafail calibrate``: scored rollouts and their thresholds."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from vlafail_rl._io import check_output_file
from vlafail_rl.data.config import CollectConfig
from vlafail_rl.detectors.acc_config import ACCConfig


@dataclass
class Collect(CollectConfig):
    __doc__ = CollectConfig.__doc__

    acc: Annotated[ACCConfig | None, tyro.conf.Suppress] = None
    """No flag: the command line sets ACC by --v-min, --acc-ema and --acc-start."""


def main_collect(cmd: CollectConfig) -> None:
    from vlafail_rl.data.rollouts import collect_rollouts, load_rollouts

    out = collect_rollouts(cmd)
    episodes = load_rollouts(out)
    ok = sum(e.success for e in episodes)
    print(f"{len(episodes)} scored episodes of {cmd.task}/{cmd.suite} in {out} ({ok} successful)")


@dataclass
class Calibrate:
    """Conformal thresholds for LLMD, ACC and FAIL from successful ID calibration rollouts."""

    rollouts: Path
    """A collection of the ID suite (from 'vlafail collect --suite id')."""
    out: Path | None = None
    """Thresholds file (default: <rollouts>/thresholds.json)."""
    cp_alpha: float = 0.05
    """Conformal significance level: the false-alarm rate bounded on successful episodes."""
    bonferroni: bool = False
    """Split alpha between LLMD and ACC so that FAIL's false-alarm rate stays below alpha."""

    def __post_init__(self) -> None:
        if not 0.0 < self.cp_alpha < 1.0:
            raise ValueError(f"--cp-alpha must lie in (0, 1), got {self.cp_alpha!r}")

    def run(self) -> Path:
        from vlafail_rl.data.rollouts import calibrate_rollouts, load_rollouts

        out = check_output_file(self.out or self.rollouts / "thresholds.json", "--out")
        episodes = load_rollouts(self.rollouts)
        ts = calibrate_rollouts(episodes, self.cp_alpha, self.bonferroni, source=self.rollouts)
        return ts.save(out)


def main_calibrate(cmd: Calibrate) -> None:
    path = cmd.run()
    print(f"Thresholds (cp_alpha {cmd.cp_alpha}) written to {path}")


@dataclass
class Score:
    """Add baseline scores (ACE, STAC, Diff) to stored rollouts by replaying the policy."""

    rollouts: Path
    """A collection from 'vlafail collect'."""
    ckpt: Path
    """The checkpoint that collected it."""
    detectors: str = "ace,stac,diff"
    """Comma-separated baselines."""
    samples: int = 32
    """Policy samples per step (the paper: 32)."""
    ace_alpha: float = 0.1
    """ACE's grid cell-size factor."""
    calibration: Path | None = None
    """Collection whose successful episodes set ACE's cell size (default: the rollouts)."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.samples < 2:
            raise ValueError(
                f"--samples must be >= 2 (the baselines compare samples), got {self.samples}"
            )
        if not self.ace_alpha > 0:
            raise ValueError(f"--ace-alpha must be positive, got {self.ace_alpha!r}")


def main_score(cmd: Score) -> None:
    from vlafail_rl.data.replay import score_rollouts

    dets = tuple(d.strip() for d in cmd.detectors.split(",") if d.strip())
    n = score_rollouts(
        cmd.rollouts, cmd.ckpt, dets, cmd.samples, cmd.ace_alpha, cmd.calibration, cmd.seed
    )
    print(f"added {', '.join(dets)} ({cmd.samples} samples) to {n} episodes in {cmd.rollouts}")
