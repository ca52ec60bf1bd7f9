"""The data layer's configs: what to generate and what to collect.

Plain validated dataclasses with no heavy imports, so that the command line can build its
help without loading torch or the simulator; the modules that do the work re-export them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from vlafail_rl.detectors.acc_config import EMA_STARTS, ACCConfig
from vlafail_rl.envs.obs_modes import OBS_MODES, ObsMode, has_images, validate_obs_mode

__all__ = [
    "ACC_STARTS",
    "BACKENDS",
    "OBS_MODES",
    "PROTOCOLS",
    "CollectConfig",
    "DemoConfig",
    "SyntheticConfig",
    "check_protocol",
]

BACKENDS = ("process", "ray")
PROTOCOLS = ("fixed-horizon", "end-on-success")
"""Episode protocols (see :mod:`vlafail_rl.data.protocols`)."""
ACC_STARTS = EMA_STARTS
"""ACC's EMA starts (see :func:`vlafail_rl.detectors.acc_scores`)."""
RAY_INSTALL_HINT = "pip install -e '.[distributed]'"
CAMERA_SIZE = 128
"""Side of the ManiSkill task cameras (``base_camera``) that ``rgb`` observations read."""

START_METHODS = ("forkserver", "spawn")
"""How local worker processes start (``CollectConfig.start_method``)."""


def check_protocol(protocol: object, owner: str = "protocol") -> str:
    """``protocol`` if it names an episode protocol.

    Raises:
        ValueError: quoting the bad value and naming the valid ones.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"{owner} must be one of {', '.join(PROTOCOLS)}; got {protocol!r}")
    return str(protocol)


@dataclass(frozen=True)
class DemoConfig:
    """What to generate.

    Args:
        task: task name.
        num: successful demos wanted.
        out_dir: dataset directory (episodes/, data/, dataset.json).
        control_mode: the policy's control mode; defaults to the task's.
        episode_length: padded length T in control steps; defaults to the task's.
        start_seed: first seed tried; seeds are tried in increasing order.
        max_seeds: give up after trying this many seeds (None: 20 x ``num``).
        workers: parallel processes (each runs its own simulator).
        obs_mode: ``"state"``, ``"rgb"`` (also store every step's camera image as
            ``pixels``; the state vector is then the one ``ManiSkillEnv(obs_mode="rgb")``
            writes, without object poses) or ``"rgb+state"`` (the image and the full state
            vector; :mod:`vlafail_rl.envs.obs_modes`).
        image_size: with images, the stored image side: the 128 x 128 camera image is
            area-downsampled to it (0 keeps the camera's 128; must be a multiple of 8, as the
            policy's image encoder requires). Ignored with ``"state"``.
        suite: the suite whose scene the demos are planned and recorded in (default ``"id"``;
            image-only suites need an obs_mode with images). A suite registered at run time
            (:func:`~vlafail_rl.envs.registry.register_suite`) exists only in its own process,
            so it needs ``workers=1``.
    """

    task: str = "PickCube"
    num: int = 10
    out_dir: Path = Path("data/demos/PickCube")
    control_mode: str | None = None
    episode_length: int | None = None
    start_seed: int = 0
    max_seeds: int | None = None
    workers: int = 1
    obs_mode: ObsMode = "state"
    image_size: int = 64
    suite: str = "id"

    def __post_init__(self) -> None:
        from vlafail_rl.envs.registry import get_suite, get_task

        get_task(self.task)  # a clear error naming the valid tasks
        if self.num < 1:
            raise ValueError(f"num must be >= 1, got {self.num}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.start_seed < 0:
            raise ValueError(f"start_seed must be >= 0, got {self.start_seed}")
        validate_obs_mode(self.obs_mode)
        _check_image_size(self.image_size)
        get_suite(self.task, self.suite, self.obs_mode)  # naming the valid suites

    @property
    def stored_image_size(self) -> int:
        """The side of the stored images (0 for state demos)."""
        if not has_images(self.obs_mode):
            return 0
        return self.image_size or CAMERA_SIZE


def _check_image_size(image_size: int) -> None:
    if (
        isinstance(image_size, bool)
        or not isinstance(image_size, int)
        or image_size < 0
        or image_size % 8
        or image_size > CAMERA_SIZE
    ):
        raise ValueError(
            f"image_size must be 0 (the camera's {CAMERA_SIZE}) or a multiple of 8 up to "
            f"{CAMERA_SIZE}, got {image_size!r}"
        )


@dataclass
class CollectConfig:
    """Collect scored rollouts (LLMD, ACC, FAIL per step) of a policy on a task suite."""

    ckpt: Path
    """Policy checkpoint."""
    stats: Path
    """LLMD statistics of that checkpoint."""
    task: str = "PickCube"
    suite: str = "id"
    episodes: int = 20
    out: Path = Path("runs/rollouts/PickCube-id")
    workers: int = 1
    seed: int = 0
    """Base seed of the episode seeds (disjoint from demo seeds for any seed)."""
    noise: Literal["fixed", "parallel"] = "fixed"
    """Policy sampling noise: fixed (deterministic, LLMD for free) or parallel."""
    thresholds: Path | None = None
    """Calibrated thresholds: adds FAIL's alarms to every step."""
    v_min: float | None = None
    """ACC's velocity floor (metres): below it, a chunk's motion range counts as this. None:
    the value the --thresholds were calibrated with, else the rule from the --demos (the
    pipeline's default), else ACC's default (with a warning)."""
    acc_ema: float | None = None
    """ACC's smoothing factor (the EMA weight of the previous score; 0: raw scores). None:
    the --thresholds' value, else ACC's default."""
    acc_start: Literal["zero", "debiased"] | None = None
    """ACC's EMA start: zero (the paper's equation) or debiased (divided by 1 - ema^k). None:
    the --thresholds' value, else ACC's default."""
    demos: Path | None = None
    """Demonstrations the policy was trained on: ACC's v_min then follows the pipeline's rule
    (the median span of their moving overlap windows), unless --v-min or --thresholds set it."""
    protocol: Literal["fixed-horizon", "end-on-success"] = "fixed-horizon"
    """Episode protocol: fixed-horizon (every episode runs to the horizon) or end-on-success
    (an episode ends at its first success; a failure runs to the horizon)."""
    obs_mode: ObsMode | None = None
    """The env's observations; None: what the policy reads (rgb for an image policy). A
    mode the policy cannot read is an error naming both."""
    image_size: int | None = None
    """With images: the image side the policy must have been trained on (None: the policy's)."""
    executed: int | None = None
    """R, actions executed per policy query (None: the policy's own). Another R runs the same
    checkpoint with a longer or shorter overlap H - R; thresholds are then R's own."""
    backend: Literal["process", "ray"] = "process"
    """Where the workers run: process (local subprocesses) or ray (Ray actors, local or a
    cluster; needs 'pip install -e '.[distributed]'')."""
    ray_address: str | None = None
    """With --backend ray: address of a running Ray cluster (e.g. 10.0.0.1:6379 or auto);
    None starts a local Ray instance with --workers CPUs."""
    start_method: Literal["forkserver", "spawn"] = "forkserver"
    """How local workers (--workers > 1) start: forkserver (Linux: torch, TorchRL and
    ManiSkill imported once by a server process, each worker forked from it) or spawn (a
    fresh interpreter per worker, about 10 s more per collection on 2 cores). Same episodes."""
    acc: ACCConfig | None = None
    """ACC's settings as one object (what the pipeline passes; no command-line flag): used as
    they are, instead of v_min, acc_ema and acc_start (which must then be None); its
    ``executed`` must be the collection's R."""

    def __post_init__(self) -> None:
        if self.v_min is not None and (
            isinstance(self.v_min, bool)
            or not (isinstance(self.v_min, (int, float)) and math.isfinite(self.v_min))
            or self.v_min <= 0
        ):
            raise ValueError(f"v_min must be a positive number (metres), got {self.v_min!r}")
        if self.acc_ema is not None and not 0.0 <= self.acc_ema < 1.0:
            raise ValueError(
                f"acc_ema (ACC's smoothing factor) must lie in [0, 1), got {self.acc_ema!r}"
            )
        if self.episodes < 1 or self.workers < 1:
            raise ValueError(
                f"episodes and workers must be >= 1, got {self.episodes}, {self.workers}"
            )
        if self.acc_start is not None and self.acc_start not in ACC_STARTS:
            raise ValueError(
                f"acc_start must be one of {', '.join(ACC_STARTS)}; got {self.acc_start!r}"
            )
        check_protocol(self.protocol)
        if self.obs_mode is not None:
            validate_obs_mode(self.obs_mode, "obs_mode (or None: the policy's)")
        if self.image_size is not None:
            _check_image_size(self.image_size)
        if self.executed is not None and (
            isinstance(self.executed, bool)
            or not isinstance(self.executed, int)
            or self.executed < 1
        ):
            raise ValueError(f"executed must be a positive int or None, got {self.executed!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be 'process' or 'ray', got {self.backend!r}")
        if self.start_method not in START_METHODS:
            raise ValueError(
                f"start_method must be 'forkserver' or 'spawn', got {self.start_method!r}"
            )
        if self.ray_address is not None and self.backend != "ray":
            raise ValueError(
                f"ray_address={self.ray_address!r} needs backend='ray', got {self.backend!r}"
            )
        if self.acc is not None:
            if not isinstance(self.acc, ACCConfig):
                raise ValueError(f"acc must be an ACCConfig or None, got {self.acc!r}")
            given = [n for n in ("v_min", "acc_ema", "acc_start") if getattr(self, n) is not None]
            if given:
                raise ValueError(f"give acc or {', '.join(given)}, not both")
            if self.executed is not None and self.acc.executed != self.executed:
                raise ValueError(
                    f"acc.executed={self.acc.executed} differs from executed={self.executed}"
                )
        if self.noise not in ("fixed", "parallel"):
            raise ValueError(
                f"noise must be 'fixed' or 'parallel' (reproducible), got {self.noise!r}"
            )


@dataclass(frozen=True)
class SyntheticConfig:
    """Sizes and difficulty of the synthetic rollout set."""

    chunk_length: int = 16
    """H, actions per chunk."""
    executed: int = 8  # R
    feature_dim: int = 32  # F
    latent_dim: int = 6
    steps: int = 40  # policy queries per episode
    failure_rate: float = 0.4
    shift_scale: float = 2.0  # how far failing latent states drift (in ID standard deviations)
    jitter_scale: float = 0.03  # chunk disagreement of erratic failures (path units)
    seed: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.executed < self.chunk_length:
            raise ValueError(
                f"need 1 <= executed < chunk_length, got {self.executed}, {self.chunk_length}"
            )
        if not 0.0 < self.failure_rate < 1.0:
            raise ValueError(f"failure_rate must lie in (0, 1), got {self.failure_rate}")
        if self.steps < 2:
            raise ValueError(f"steps must be >= 2, got {self.steps}")
