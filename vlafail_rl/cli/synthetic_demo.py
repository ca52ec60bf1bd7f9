"""``vlafail synthetic-demo``: fit, score, calibrate and evaluate on synthetic rollouts.

The whole detector core end to end, in seconds and without a simulator: stream a synthetic
"finetuning dataset" through :class:`~vlafail_rl.detectors.LLMDStatistics`, score calibration
and test episodes with LLMD and ACC (the incremental, online form, one policy query at a
time), calibrate conformal thresholds on successful calibration episodes, and print the
metrics table of LLMD, ACC and FAIL.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vlafail_rl.data.config import SyntheticConfig
from vlafail_rl.detectors.acc_config import ACCConfig

if TYPE_CHECKING:
    from vlafail_rl.data.synthetic import SyntheticRollouts

logger = logging.getLogger(__name__)


@dataclass
class SyntheticDemo:
    """Run the detector core on a synthetic scored-rollout set and print the metrics table."""

    world: SyntheticConfig = field(default_factory=SyntheticConfig)
    """The synthetic policy and task distribution."""
    train_samples: int = 20_000
    """Samples in the synthetic finetuning dataset that LLMD statistics are fitted on."""
    calibration_episodes: int = 100
    """Successful ID calibration episodes (never reused for testing)."""
    test_episodes: int = 300
    """Test episodes (failures at the config's failure rate)."""
    cp_alpha: float = 0.05
    """Conformal significance level."""
    v_min: float = ACCConfig.v_min
    """ACC velocity floor."""
    acc_ema: float = ACCConfig.ema
    """ACC smoothing factor."""
    lam: float = 1e-6
    """LLMD covariance ridge."""
    out_dir: Path = Path("runs/synthetic-demo")
    """Where metrics.json and metrics.md are written."""

    def __post_init__(self) -> None:
        if self.train_samples < 1 or self.calibration_episodes < 1 or self.test_episodes < 2:
            raise ValueError(
                "train_samples, calibration_episodes must be >= 1 and test_episodes >= 2, got "
                f"{self.train_samples}, {self.calibration_episodes}, {self.test_episodes}"
            )

    def _score(self, stats: Any, roll: SyntheticRollouts) -> tuple[list[Any], list[Any]]:
        import numpy as np

        from vlafail_rl.detectors import ACCState, acc_step

        cfg = ACCConfig(executed=self.world.executed, v_min=self.v_min, ema=self.acc_ema)
        llmd, acc = [], []
        for feats, chunks in zip(roll.features, roll.chunks, strict=True):
            llmd.append(stats.score(feats).numpy())  # one batched call over the episode
            state = ACCState.zeros(1, self.world.chunk_length, 3)
            acc.append(np.array([float(acc_step(state, c[None], cfg)[1]) for c in chunks]))
        return llmd, acc

    def run(self) -> dict:
        from vlafail_rl._io import json_dumps
        from vlafail_rl._progress import progress as progress_bar
        from vlafail_rl.calibration import calibrate
        from vlafail_rl.data.synthetic import SyntheticPolicyWorld
        from vlafail_rl.detectors import LLMDStatistics, rank_fusion
        from vlafail_rl.metrics.summary import evaluate_detectors, format_table

        start = time.perf_counter()
        world = SyntheticPolicyWorld(self.world)
        batches = world.training_features(self.train_samples)
        n_batches = -(-self.train_samples // 256)
        stats = LLMDStatistics.fit(
            progress_bar(batches, total=n_batches, desc="fit LLMD", unit="batch", leave=False),
            lam=self.lam,
            noise_seed=self.world.seed,
            checkpoint_fingerprint="synthetic",
        )
        calib = world.rollouts(self.calibration_episodes, generator_seed=1, failure_rate=0.0)
        test = world.rollouts(self.test_episodes, generator_seed=2)
        if test.failed.all() or not test.failed.any():
            raise ValueError("the synthetic test set holds a single class; raise test_episodes")
        cal_llmd, cal_acc = self._score(stats, calib)
        test_llmd, test_acc = self._score(stats, test)
        thresholds = calibrate({"llmd": cal_llmd, "acc": cal_acc}, alpha=self.cp_alpha)
        rows = evaluate_detectors(
            {"acc": test_acc, "llmd": test_llmd},
            test.failed,
            thresholds={k: d.threshold for k, d in thresholds.detectors.items()},
            fail_scores=rank_fusion(test_llmd, test_acc),
        )
        self.out_dir.mkdir(parents=True, exist_ok=True)
        thresholds.save(self.out_dir / "thresholds.json")
        stats.save(self.out_dir / "llmd_stats.safetensors")
        table = format_table(rows)
        (self.out_dir / "metrics.md").write_text(table + "\n")
        result = {
            "config": json.loads(json.dumps(asdict(self), default=str)),
            "failure_rate": float(test.failed.mean()),
            "failure_modes": {m: test.mode.count(m) for m in sorted(set(test.mode))},
            "thresholds": {k: d.threshold for k, d in thresholds.detectors.items()},
            "metrics": rows,
            "seconds": time.perf_counter() - start,
        }
        (self.out_dir / "metrics.json").write_text(json_dumps(result) + "\n")
        result["table"] = table
        return result


def main(cmd: SyntheticDemo) -> None:
    result = cmd.run()
    print(
        f"Synthetic scored rollouts: {cmd.test_episodes} test episodes "
        f"({result['failure_rate']:.0%} failed: {result['failure_modes']}), "
        f"{cmd.calibration_episodes} calibration episodes, cp_alpha = {cmd.cp_alpha}\n"
    )
    print(result["table"])
    print(
        "\nAUCPR higher is better, AUCPDT lower is better; Rec..TWA at the conformal thresholds "
        f"(LLMD {result['thresholds']['llmd']:.3g}, ACC {result['thresholds']['acc']:.3g}).\n"
        f"Report: {cmd.out_dir / 'metrics.md'} (and metrics.json) in {result['seconds']:.1f} s"
    )
