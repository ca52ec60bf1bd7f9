"""The pipeline's configuration: one validated dataclass, with named presets.

``vlafail pipeline <preset> [--field value ...]`` starts from a preset and overrides fields
on the command line; nothing in a config executes code.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from vlafail_rl.training.trainer import PolicyArch

__all__ = ["PRESETS", "PipelineConfig"]

BASELINE_NAMES = ("ace", "stac", "diff")
"""The paper's baselines, the default; any registered replay detector may be named."""


@dataclass
class PipelineConfig:
    """Demos -> fine-tune -> fit LLMD -> calibrate -> collect -> replay baselines -> report.

    Every stage caches its output under ``run_dir`` and is skipped when its inputs are
    unchanged; an interrupted run resumes where it stopped.
    """

    tasks: tuple[str, ...] = ("PickCube",)
    """Tasks to run (state observations)."""
    run_dir: Path = Path("runs/pipeline/default")
    """Where every stage writes its output (and its cache key)."""
    demos: int = 150
    """Motion-planned demonstrations per task."""
    demo_workers: int = 1
    """Parallel simulator processes generating demos."""
    demo_root: Path | None = None
    """Use the existing datasets <demo_root>/<task> (from `vlafail demos`) instead of generating."""
    ckpt_root: Path | None = None
    """Use the existing checkpoints <ckpt_root>/<task>/checkpoint instead of training."""
    train_steps: int = 3000
    batch_size: int = 128
    lr: float = 3e-4
    arch: PolicyArch = field(default_factory=PolicyArch)
    train_eval_episodes: int = 20
    """Rollouts of the trainer's final ID-success evaluation."""
    calibration_rollouts: int = 120
    """ID rollouts collected for calibration; their successful ones are the calibration set."""
    calibration_sizes: tuple[int, ...] = (20, 100)
    """Calibration-set sizes compared (the paper's two settings); the largest is the main one."""
    test_episodes: int = 50
    """Test rollouts per suite (ID and every OOD suite)."""
    suites: tuple[str, ...] = ()
    """Test suites (empty: id and every OOD suite of the task)."""
    workers: int = 1
    """Collector worker processes."""
    baselines: tuple[str, ...] = BASELINE_NAMES
    """Replay-scored detectors (the paper's baselines ACE, STAC, Diff; any registered replay
    detector)."""
    samples: int = 32
    """Policy samples per step for the baselines (the paper: 32)."""
    ace_alpha: float = 0.1
    seeds: int = 1
    """Repeats of the seed-dependent stages (LLMD's a0*, baseline sampling) on the same rollouts."""
    alpha: float = 0.05
    """Conformal significance level."""
    ablations: bool = True
    """Token-wise vs global LLMD, ACC without velocity normalisation, ACC vs overlap size."""
    overlaps: tuple[int, ...] = (1, 2, 4)
    """ACC overlap sizes O for the ablation (the default O = H - R is always included)."""
    lam: float = 1e-6
    v_min: float = 1e-3
    ema: float = 0.9
    seed: int = 0
    """Base seed: training, demo seeds, rollout seeds."""
    wandb_mode: str = "offline"
    """Weights & Biases: offline (default; the sync command is printed), online or disabled."""
    figures: bool = True
    """Render the report's PNG figures (matplotlib)."""

    def __post_init__(self) -> None:
        self.run_dir = Path(self.run_dir)
        if not self.tasks:
            raise ValueError("tasks names no task")
        positive = (
            "demos",
            "demo_workers",
            "train_steps",
            "batch_size",
            "train_eval_episodes",
            "calibration_rollouts",
            "test_episodes",
            "workers",
            "samples",
            "seeds",
        )
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.samples < 2 and {"ace", "stac"} & set(self.baselines):
            raise ValueError(f"ACE and STAC need samples >= 2, got {self.samples}")
        if not self.calibration_sizes or min(self.calibration_sizes) < 1:
            raise ValueError(
                f"calibration_sizes must be positive ints, got {self.calibration_sizes!r}"
            )
        from vlafail_rl.detectors import detector_names

        valid = detector_names("replay")
        unknown = sorted(set(self.baselines) - set(valid))
        if unknown:
            raise ValueError(f"unknown baselines {unknown}; valid: {', '.join(valid)} (or none)")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must lie in (0, 1), got {self.alpha!r}")
        from vlafail_rl.calibration import min_calibration_size

        need = min_calibration_size(self.alpha)
        for name, n in (
            ("calibration_sizes", max(self.calibration_sizes)),
            ("calibration_rollouts", self.calibration_rollouts),
        ):
            if n < need:
                raise ValueError(
                    f"{name} allows at most {n} calibration episodes, but conformal thresholds "
                    f"at alpha={self.alpha} need at least {need} successful ones (with fewer "
                    f"they are infinite and FAIL never alarms): raise {name} or alpha"
                )
        if self.wandb_mode not in ("offline", "online", "disabled"):
            raise ValueError(
                f"wandb_mode must be offline, online or disabled, got {self.wandb_mode!r}"
            )
        if any(o < 1 for o in self.overlaps):
            raise ValueError(f"overlaps must be positive ints, got {self.overlaps!r}")
        from vlafail_rl.envs import get_suite, get_task

        for task in self.tasks:
            get_task(task)
            for suite in self.suites:
                get_suite(task, suite)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


PRESETS: dict[str, PipelineConfig] = {
    # The paper-style run: defaults everywhere.
    "default": PipelineConfig(),
    # `make demo`: PickCube end to end in minutes on a 2-core machine.
    "quick": PipelineConfig(
        run_dir=Path("runs/pipeline/quick"),
        # 40 demos / 1500 steps gave 10% ID success (too few successes to calibrate);
        # 150 / 3000 gives 86%. 100 / 2500 keeps the run within minutes.
        demos=100,
        demo_workers=2,
        train_steps=2500,
        train_eval_episodes=10,
        calibration_rollouts=30,
        calibration_sizes=(20,),
        test_episodes=10,
        workers=2,
        samples=32,
    ),
    # The full benchmark of docs/results.md: all six tasks, three seeds. Sized for about an
    # hour of a 2-core machine: 60 calibration rollouts (settings n = 20 and 50 rather than
    # the paper's 20 and 100: the baselines' 32-sample replay dominates the cost) and 12 test
    # rollouts per suite (8-9 suites, so 96-108 test episodes per task).
    "full": PipelineConfig(
        tasks=(
            "PickCube",
            "PushCube",
            "PullCube",
            "StackCube",
            "LiftPegUpright",
            "PegInsertionSide",
        ),
        run_dir=Path("runs/pipeline/full"),
        seeds=3,
        calibration_rollouts=60,
        calibration_sizes=(20, 50),
        test_episodes=12,
        workers=2,
    ),
}


def preset(name: str, **overrides: Any) -> PipelineConfig:
    """A preset with some fields replaced (validated again)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)
