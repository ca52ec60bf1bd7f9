"""The pipeline's configuration: nested, validated dataclasses, with named presets.

``vlafail pipeline <preset> [--group.field value ...]`` starts from a preset and overrides
fields on the command line (``--acc.v-min 0.01``, ``--calibration.cp-alpha 0.1``); nothing in
a config executes code. Each stage's cache key is derived from the sub-configs it reads, so a
change reruns exactly the stages that depend on it. This module imports nothing heavy (the
command line builds its help from it).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from vlafail_rl.data.config import ACC_STARTS
from vlafail_rl.detectors.acc_config import ACCConfig
from vlafail_rl.envs.obs_modes import ObsMode
from vlafail_rl.training.config import MULTITASK_TASKS, PolicyArch

__all__ = [
    "PRESETS",
    "PRESET_DESCRIPTIONS",
    "ACCSettings",
    "BaselineSettings",
    "CalibrationSettings",
    "CollectSettings",
    "DemoSettings",
    "LLMDSettings",
    "PipelineConfig",
    "TrainSettings",
    "preset",
    "preset_of",
]

SAMPLING_MODES = ("fixed", "parallel")
"""``collect.noise``: how the policy's actions are sampled during collection."""

BASELINE_NAMES = ("ace", "stac", "diff")
"""The paper's baselines, the default; any registered replay detector may be named."""


def _positive(owner: str, **values: Any) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{owner}.{name} must be a positive int, got {value!r}")


@dataclass
class DemoSettings:
    """Motion-planned demonstrations (not used with demo_root)."""

    num: int = 150
    """Demonstrations per task."""
    workers: int = 1
    """Parallel simulator processes generating them."""

    def __post_init__(self) -> None:
        _positive("demos", num=self.num, workers=self.workers)


@dataclass
class TrainSettings:
    """Fine-tuning the flow policy (not used with ckpt_root)."""

    steps: int = 3000
    batch_size: int = 128
    lr: float = 3e-4
    eval_episodes: int = 20
    """Rollouts of the trainer's final ID-success evaluation."""
    arch: PolicyArch = field(default_factory=PolicyArch)
    encoder_steps: int = 1500
    """Image policies: steps of the encoder stage before the policy's (TrainConfig)."""

    def __post_init__(self) -> None:
        _positive(
            "train", steps=self.steps, batch_size=self.batch_size, eval_episodes=self.eval_episodes
        )
        if not self.lr > 0:
            raise ValueError(f"train.lr must be positive, got {self.lr!r}")
        if self.encoder_steps < 0:
            raise ValueError(f"train.encoder_steps must be >= 0, got {self.encoder_steps!r}")


@dataclass
class LLMDSettings:
    """The LLMD statistics."""

    lam: float = 1e-6
    """Ridge lambda added to every covariance diagonal."""
    scope: Literal["all", "task"] = "all"
    """For a multi-task, instruction-conditioned policy: fit on the demos of every task it
    was trained on ("all": one statistics file over the fine-tuning set, the paper's) or on
    the run's task only ("task": the per-task ablation). Single-task policies: unused."""

    def __post_init__(self) -> None:
        if not self.lam >= 0:
            raise ValueError(f"llmd.lam must be >= 0, got {self.lam!r}")
        if self.scope not in ("all", "task"):
            raise ValueError(f"llmd.scope must be 'all' or 'task', got {self.scope!r}")


VMIN_RULE = "demos"
"""``acc.v_min = "demos"``: the median per-dimension span of the demonstrations' moving
overlap windows (:func:`vlafail_rl.detectors.vmin_from_demos`), computed once per task."""


@dataclass
class ACCSettings:
    """Action-chunk consistency."""

    v_min: float | Literal["demos"] = VMIN_RULE
    """Velocity floor (metres): a chunk's motion range below it counts as v_min. "demos"
    (the default) computes it from the task's training demonstrations (the median span of
    their moving overlap windows); a number fixes it."""
    ema: float = ACCConfig.ema
    """Smoothing factor: the weight of the previous smoothed score (0: raw scores)."""
    start: Literal["zero", "debiased"] = ACCConfig.start  # type: ignore[assignment]
    """EMA start: zero (the paper's equation as written) or debiased (divided by 1 - ema^k)."""
    overlaps: tuple[int, ...] = (1, 2, 4)
    """Overlap sizes O of the ablation (the default O = H - R is always included)."""
    ablation_v_min: tuple[float | Literal["demos"], ...] = (1e-3, 1e-2, VMIN_RULE)
    """v_min values of the ACC ablation grid (with every ablation_ema and both starts)."""
    ablation_ema: tuple[float, ...] = (0.0, 0.5, 0.9)
    """Smoothing factors of the ACC ablation grid."""

    def __post_init__(self) -> None:
        for name, v in [("v_min", self.v_min)] + [
            ("ablation_v_min", v) for v in self.ablation_v_min
        ]:
            if v != VMIN_RULE and (isinstance(v, (bool, str)) or not v > 0):
                raise ValueError(
                    f"acc.{name} must be a positive number (metres) or {VMIN_RULE!r} (from the "
                    f"demonstrations), got {v!r}"
                )
        for name, a in [("ema", self.ema)] + [("ablation_ema", a) for a in self.ablation_ema]:
            if isinstance(a, (bool, str)) or not 0.0 <= a < 1.0:
                raise ValueError(f"acc.{name} must lie in [0, 1), got {a!r}")
        if self.start not in ACC_STARTS:
            raise ValueError(
                f"acc.start must be one of {', '.join(ACC_STARTS)}; got {self.start!r}"
            )
        if any(isinstance(o, bool) or not isinstance(o, int) or o < 1 for o in self.overlaps):
            raise ValueError(f"acc.overlaps must be positive ints, got {self.overlaps!r}")

    def needs_demos_rule(self) -> bool:
        """Whether any setting (the main one or the ablation grid's) names the demo rule."""
        return VMIN_RULE in (self.v_min, *self.ablation_v_min)

    @staticmethod
    def metres(v_min: float | str, demos_v_min: float | None) -> float:
        """A ``v_min`` setting in metres: ``demos_v_min`` (what the demonstration rule gave)
        for ``"demos"``, else the number itself."""
        if v_min == VMIN_RULE:
            if demos_v_min is None:
                raise ValueError("acc.v_min = 'demos' needs the demonstration rule's value")
            return float(demos_v_min)
        return float(v_min)

    def config(self, executed: int, demos_v_min: float | None) -> ACCConfig:
        """The run's ACC settings at R = ``executed``, the ``"demos"`` rule resolved."""
        return ACCConfig(
            executed,
            v_min=self.metres(self.v_min, demos_v_min),
            ema=float(self.ema),
            start=str(self.start),
        )


@dataclass
class CollectSettings:
    """Scored rollouts: the calibration set and the test suites."""

    calibration_rollouts: int = 120
    """ID rollouts collected for calibration; their successful ones are the calibration set."""
    test_episodes: int = 50
    """Test rollouts per suite (ID and every OOD suite)."""
    suites: tuple[str, ...] = ()
    """Test suites (empty: id and every OOD suite of the task, of the families if given)."""
    families: tuple[str, ...] = ()
    """With no suites named: only the OOD suites of these families, plus id (empty: every
    family; ignored where suites are named). Presets use it to keep their suite list when
    new families are registered."""
    workers: int = 1
    """Collector worker processes."""
    ablation_executed: tuple[int, ...] = ()
    """Other R (actions executed per query) to run the same checkpoint with, each with its
    own calibration and test rollouts (e.g. 4: twice the queries, a longer overlap)."""
    noise: Literal["fixed", "parallel"] = "fixed"
    """Sampling of every collection (calibration and test rollouts): fixed (actions from the
    fixed prior a0*, the benchmark's default so far) or parallel (actions from fresh noise,
    LLMD from a0* in the same pass, the paper's default). Thresholds are calibrated and used
    under one mode: a change recollects everything after the LLMD fit."""

    def __post_init__(self) -> None:
        if any(not isinstance(f, str) or not f for f in self.families):
            raise ValueError(f"collect.families must be family names, got {self.families!r}")
        if self.noise not in SAMPLING_MODES:
            raise ValueError(
                f"collect.noise must be 'fixed' (actions from a0*) or 'parallel' (fresh noise "
                f"for actions, LLMD from a0*), got {self.noise!r}"
            )
        if any(
            isinstance(r, bool) or not isinstance(r, int) or r < 1 for r in self.ablation_executed
        ):
            raise ValueError(
                f"collect.ablation_executed must be positive ints, got {self.ablation_executed!r}"
            )
        _positive(
            "collect",
            calibration_rollouts=self.calibration_rollouts,
            test_episodes=self.test_episodes,
            workers=self.workers,
        )


@dataclass
class CalibrationSettings:
    """The constant conformal band."""

    cp_alpha: float = 0.05
    """Conformal significance level: the false-alarm rate bounded on successful episodes."""
    sizes: tuple[int, ...] = (20, 100)
    """Calibration-set sizes compared (the paper's two settings); the largest is the main one."""

    def __post_init__(self) -> None:
        if not 0.0 < self.cp_alpha < 1.0:
            raise ValueError(f"calibration.cp_alpha must lie in (0, 1), got {self.cp_alpha!r}")
        if not self.sizes or min(self.sizes) < 1:
            raise ValueError(f"calibration.sizes must be positive ints, got {self.sizes!r}")


@dataclass
class BaselineSettings:
    """The replay-scored detectors."""

    detectors: tuple[str, ...] = BASELINE_NAMES
    """Replay detectors to score (the paper's ACE, STAC, Diff; any registered replay detector;
    empty for none)."""
    samples: int = 32
    """Policy samples per step (the paper: 32)."""
    ace_alpha: float = 0.1
    """ACE's grid cell-size factor."""
    workers: int = 1
    """Processes the scores stages replay episodes in, one torch thread each (1: in this
    process, at its thread count); not part of any stage's key: the scores are the same for
    any number. On the 2-core AMD EPYC VM two one-thread workers replayed no faster than one
    two-thread process (0.94-1.13x, python -m benchmarks.bench_replay_workers), so the
    presets keep 1; it is meant for machines with many cores."""

    def __post_init__(self) -> None:
        from vlafail_rl.detectors.registry import detector_names

        _positive("baselines", workers=self.workers)

        valid = detector_names("replay")
        unknown = sorted(set(self.detectors) - set(valid))
        if unknown:
            raise ValueError(
                f"unknown baselines.detectors {unknown}; valid: {', '.join(valid)} (or none)"
            )
        if self.samples < 2 and self.detectors:
            raise ValueError(f"baselines.samples must be >= 2, got {self.samples}")


@dataclass
class PipelineConfig:
    """Demos -> fine-tune -> fit LLMD -> calibrate -> collect -> replay baselines -> report.

    Every stage caches its output under ``run_dir`` and is skipped when its inputs are
    unchanged; an interrupted run resumes where it stopped.
    """

    tasks: tuple[str, ...] = ("PickCube",)
    """Tasks to run."""
    obs_mode: ObsMode = "state"
    """The policy's observations: state vectors, or camera images plus the robot state (rgb:
    demos record images, the policy gets an image encoder, the image-only suites apply), or
    images plus the full state vector (rgb+state: for a --ckpt-root policy trained so, such as
    a LeRobot VLA; the project's trainer makes state and rgb policies)."""
    image_size: int = 64
    """With images: the image side the policy sees (the 128 x 128 camera image is
    area-downsampled to it); a multiple of 8 up to 128."""
    run_dir: Path = Path("runs/pipeline/default")
    """Where every stage writes its output (and its cache key)."""
    demo_root: Path | None = None
    """Use the existing datasets <demo_root>/<task> (from 'vlafail demos') instead of generating."""
    ckpt_root: Path | None = None
    """Use the existing checkpoints <ckpt_root>/<task>/checkpoint instead of training."""
    seed: int = 0
    """Base seed: training, demo seeds, rollout seeds."""
    seeds: int = 1
    """Repeats of the seed-dependent stages (LLMD's a0*, baseline sampling) on the same rollouts."""
    ablations: bool = True
    """Token-wise vs global LLMD, ACC without velocity normalisation, ACC vs overlap size."""
    wandb_mode: Literal["offline", "online", "disabled"] = "offline"
    """Weights & Biases: offline (default; the sync command is printed), online or disabled."""
    figures: bool = True
    """Render the report's PNG figures (matplotlib)."""
    protocol: Literal["fixed-horizon", "end-on-success"] = "fixed-horizon"
    """The episode protocol of the headline tables: fixed-horizon (every episode runs to the
    horizon) or end-on-success (an episode ends at its first success). Rollouts are collected
    at the fixed horizon and read under both protocols (an end-on-success episode is the
    fixed-horizon one cut after its first success); the report shows both."""
    bootstrap_resamples: int = 1000
    """Resamples of the episode bootstrap (episodes resampled within each suite) behind the
    report's episode-bootstrap intervals and the paired FAIL - LLMD differences."""
    demos: DemoSettings = field(default_factory=DemoSettings)
    train: TrainSettings = field(default_factory=TrainSettings)
    llmd: LLMDSettings = field(default_factory=LLMDSettings)
    acc: ACCSettings = field(default_factory=ACCSettings)
    collect: CollectSettings = field(default_factory=CollectSettings)
    calibration: CalibrationSettings = field(default_factory=CalibrationSettings)
    baselines: BaselineSettings = field(default_factory=BaselineSettings)

    def __post_init__(self) -> None:
        self.run_dir = Path(self.run_dir)
        from vlafail_rl.data.config import _check_image_size, check_protocol
        from vlafail_rl.envs.obs_modes import validate_obs_mode

        check_protocol(self.protocol)
        validate_obs_mode(self.obs_mode)
        _check_image_size(self.image_size)
        if self.obs_mode == "rgb+state" and self.ckpt_root is None:
            raise ValueError(
                "obs_mode='rgb+state' needs ckpt_root: the project's trainer makes 'state' and "
                "'rgb' policies; give checkpoints trained on rgb+state demos (a LeRobot VLA "
                "from scripts/lerobot_fine_tune_then_fit.py --obs-mode rgb+state)"
            )
        if not self.tasks:
            raise ValueError("tasks names no task")
        _positive("pipeline", seeds=self.seeds, bootstrap_resamples=self.bootstrap_resamples)
        from vlafail_rl.calibration import min_calibration_size

        need = min_calibration_size(self.calibration.cp_alpha)
        for name, n in (
            ("calibration.sizes", max(self.calibration.sizes)),
            ("collect.calibration_rollouts", self.collect.calibration_rollouts),
        ):
            if n < need:
                raise ValueError(
                    f"{name} allows at most {n} calibration episodes, but conformal thresholds "
                    f"at cp_alpha={self.calibration.cp_alpha} need at least {need} successful "
                    f"ones (with fewer they are infinite and FAIL never alarms): raise {name} "
                    "or calibration.cp_alpha"
                )
        from vlafail_rl.envs.registry import get_suite, get_task

        for task in self.tasks:
            get_task(task)
            for suite in self.collect.suites:
                get_suite(task, suite, self.obs_mode)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


PRESET_DESCRIPTIONS = {
    "rgb-quick": "image observations: PickCube with an image policy, the physical suites and "
    "the image-only ones (recolor, dim, camera, table colour); about 50 minutes on 2 cores",
    "quick": "what 'make demo' runs: PickCube end to end in under 10 minutes on a 2-core "
    "machine (283 s of stage time on an AMD EPYC VM, 2026-12-22, python -m "
    "benchmarks.bench_demo)",
    "default": "paper-style settings on one task (3000 training steps, 120 calibration "
    "rollouts, 50 test rollouts per suite)",
    "full": "the six-task benchmark of docs/results.md (3 seeds)",
    "multitask": "one instruction-conditioned policy for five tasks (docs/results-multitask.md; "
    "give it with --ckpt-root from 'vlafail train-multitask' and --demo-root): the state and "
    "language suites, 3 seeds",
    "multitask6": "the multitask preset over all six tasks: one policy trained on every task's "
    "demos, each in its own control mode (docs/results-multitask6-modes.md) or all in "
    "pd_ee_delta_pose (docs/results-multitask6.md), the state and language suites, 3 seeds",
    "multitask-rgb": "the multitask preset with images: one instruction-conditioned image "
    "policy for PickCube and PushCube (--ckpt-root from 'vlafail train-multitask' on RGB demos, "
    "--demo-root), every image and language suite, 3 seeds",
    "rgb": "the image benchmark: PickCube and PushCube with image policies, every suite "
    "(physical and image-only), 3 seeds; hours on 2 cores",
}

# The OOD families of state-observation suites the presets ran before the robot-state family
# (issue 24) existed: quick, default and full keep their suites (and run time) as they were.
STATE_PRESET_FAMILIES = ("layout", "object", "scene", "sensing", "actuation")


def _multitask_preset(tasks: tuple[str, ...], name: str) -> PipelineConfig:
    """A state multi-task preset: 3 seeds, the state families (the language suites join them
    for an instruction-conditioned policy), 40 calibration rollouts, 10 test rollouts per
    suite."""
    return PipelineConfig(
        tasks=tasks,
        run_dir=Path(f"runs/pipeline/{name}"),
        seeds=3,
        demos=DemoSettings(num=100, workers=2),
        collect=CollectSettings(
            calibration_rollouts=40, test_episodes=10, workers=2, families=STATE_PRESET_FAMILIES
        ),
        calibration=CalibrationSettings(sizes=(20,)),
    )


PRESETS: dict[str, PipelineConfig] = {
    # `make demo`: PickCube end to end in minutes on a 2-core machine.
    "quick": PipelineConfig(
        run_dir=Path("runs/pipeline/quick"),
        # 40 demos / 1500 steps gave 10% ID success (too few successes to calibrate);
        # 150 / 3000 gives 86%. On the same 100 demos, ID success over the trainer's 30
        # evaluation rollouts: 2500 steps at lr 3e-4 70%, 1800 at 1e-3 77%, 1200 at 1e-3
        # 67%, 2500 at batch 64 63%; over 50: 1800 at 1e-3 86%, 1500 at 1e-3 or 1.5e-3 80%,
        # 1300 at 1.5e-3 80%, at 1e-3 78% (docs/results-quick.md). 1300 at 1.5e-3 since
        # 2026-12-22: the training stage is half of make demo's time.
        demos=DemoSettings(num=100, workers=2),
        train=TrainSettings(steps=1300, lr=1.5e-3, eval_episodes=10),
        collect=CollectSettings(
            calibration_rollouts=30, test_episodes=10, workers=2, families=STATE_PRESET_FAMILIES
        ),
        calibration=CalibrationSettings(sizes=(20,)),
        # 8 policy samples per replayed step instead of the paper's 32: the replay takes 36 s
        # instead of 107, and on the same rollouts every baseline's AUCPR and AUCPDT stays
        # inside its episode-bootstrap interval at 32 (docs/results-quick.md).
        baselines=BaselineSettings(samples=8),
    ),
    # Image observations: the quick run with camera images (64 x 64 from the 128 x 128
    # camera), on a subset of suites covering physical, visual, camera and background shifts.
    "rgb-quick": PipelineConfig(
        run_dir=Path("runs/pipeline/rgb-quick"),
        obs_mode="rgb",
        demos=DemoSettings(num=100, workers=2),
        train=TrainSettings(steps=2500, eval_episodes=10),
        collect=CollectSettings(
            calibration_rollouts=30,
            test_episodes=10,
            workers=2,
            suites=("id", "layout", "heavy", "recolor", "dim", "camera-orbit", "table-color"),
        ),
        calibration=CalibrationSettings(sizes=(20,)),
    ),
    # The image benchmark: rgb-quick's demos and training (so its PickCube stages are
    # reusable) on PickCube and the contact-rich PushCube, every suite of each task with
    # images, 3 seeds. 60 calibration rollouts: the calibration set is their successes.
    "rgb": PipelineConfig(
        tasks=("PickCube", "PushCube"),
        run_dir=Path("runs/pipeline/rgb"),
        obs_mode="rgb",
        seeds=3,
        demos=DemoSettings(num=100, workers=2),
        train=TrainSettings(steps=2500, eval_episodes=10),
        collect=CollectSettings(calibration_rollouts=60, test_episodes=10, workers=2),
        calibration=CalibrationSettings(sizes=(20,)),
    ),
    # One instruction-conditioned policy for five tasks (docs/results-multitask.md): trained
    # outside the pipeline (`vlafail train-multitask`) and given with --ckpt-root and
    # --demo-root; the language suites join the state families; 3 seeds. 40 calibration
    # rollouts: the calibration set is their successes (20 at 50% ID success). At least 100
    # demos per task (docs/policies.md trains on 100, StackCube 200).
    "multitask": _multitask_preset(MULTITASK_TASKS, "multitask"),  # train-multitask's default
    # One instruction-conditioned policy for all six tasks of the full benchmark. Every task's
    # demos in its own control mode (LiftPegUpright turns the peg: pd_ee_delta_pose, the cube
    # tasks pd_ee_delta_pos), the policy acting in an action layout shared by both
    # (docs/results-multitask6-modes.md); or every task's demos in pd_ee_delta_pose
    # (`vlafail demos --control-mode pd_ee_delta_pose`, docs/results-multitask6.md).
    # Otherwise as `multitask`.
    "multitask6": _multitask_preset(
        ("PickCube", "PushCube", "PullCube", "StackCube", "PlaceSphere", "LiftPegUpright"),
        "multitask6",
    ),
    # The multitask preset with images: one instruction-conditioned image policy for the two
    # tasks whose workspace camera the image policies learn from (PickCube, PushCube;
    # docs/envs.md), trained by `vlafail train-multitask` on RGB demos; every image suite
    # plus the language suites; 3 seeds. 60 calibration rollouts as in `rgb`.
    "multitask-rgb": PipelineConfig(
        tasks=("PickCube", "PushCube"),
        run_dir=Path("runs/pipeline/multitask-rgb"),
        obs_mode="rgb",
        seeds=3,
        demos=DemoSettings(num=100, workers=2),
        collect=CollectSettings(calibration_rollouts=60, test_episodes=10, workers=2),
        calibration=CalibrationSettings(sizes=(20,)),
    ),
    # The paper-style run: defaults everywhere, plus the R = 4 ablation.
    "default": PipelineConfig(
        collect=CollectSettings(ablation_executed=(4,), families=STATE_PRESET_FAMILIES)
    ),
    # The full benchmark of docs/results.md: six tasks, three seeds, the paper's two
    # calibration settings (n = 20 and 100: 130 calibration rollouts give 100 successes at
    # about 80% ID success) and 12 test rollouts per suite (8-9 suites, so 96-108 test
    # episodes per task). PlaceSphere replaces PegInsertionSide, which no policy learned within
    # the training budget (docs/envs.md). Hours on a 2-core machine.
    "full": PipelineConfig(
        tasks=(
            "PickCube",
            "PushCube",
            "PullCube",
            "StackCube",
            "LiftPegUpright",
            "PlaceSphere",
        ),
        run_dir=Path("runs/pipeline/full"),
        seeds=3,
        collect=CollectSettings(
            calibration_rollouts=130,
            test_episodes=12,
            workers=2,
            ablation_executed=(4,),
            families=STATE_PRESET_FAMILIES,
        ),
        calibration=CalibrationSettings(sizes=(20, 100)),
    ),
}


def preset_of(run_dir: str | Path) -> str | None:
    """The preset a run folder is named after (``runs/pipeline/quick`` -> ``"quick"``), for
    its W&B labels; None for a folder of another name."""
    name = Path(run_dir).resolve().name
    return name if name in PRESETS else None


def preset(name: str, **overrides: Any) -> PipelineConfig:
    """A preset with some fields replaced (validated again)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)
