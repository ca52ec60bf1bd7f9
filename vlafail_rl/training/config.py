"""The trainer's config: plain validated dataclasses with no heavy imports (the command line
builds its help from them without loading torch); :mod:`vlafail_rl.training.trainer`
re-exports them."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

__all__ = ["MULTITASK_TASKS", "MultiTaskConfig", "PolicyArch", "TrainConfig"]


@dataclass
class PolicyArch:
    """Architecture of a policy trained from scratch (a checkpoint fine-tuned from keeps its
    own). The data fixes the observation and action sizes."""

    chunk_length: int = 16
    """H, actions per chunk."""
    executed: int = 8
    """R, actions executed per query."""
    width: int = 128
    """Transformer width F (the LLMD feature dimension)."""
    depth: int = 3
    heads: int = 4
    obs_tokens: int = 2
    flow_steps: int = 10
    """Euler steps when sampling."""
    time_sampling: Literal["uniform", "beta"] = "uniform"
    noise_seed: int = 0
    """Seed of the fixed prior noise a0*."""
    image_pool: Literal["spatial-softmax", "mean"] = "spatial-softmax"
    """Image policies: how the encoder pools its feature map (spatial-softmax keeps where
    things are; mean discards it)."""
    object_head: bool = True
    """Image policies: also fit the manipulated object's position from the image token, where
    the demos record it (training only; it teaches the encoder where the object is)."""


@dataclass
class TrainConfig:
    """Fine-tune or train a chunked flow-matching policy on motion-planned demonstrations."""

    task: str = "PickCube"
    """Task the demos are of (also used for evaluation rollouts)."""
    data: Path = Path("data/demos/PickCube")
    """Demo dataset directory (from 'vlafail demos')."""
    out: Path = Path("runs/train/PickCube")
    """Run directory: checkpoints, logs."""
    init_from: Path | None = None
    """Checkpoint to fine-tune from (its architecture and normaliser are kept)."""
    steps: int = 3000
    batch_size: int = 128
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup: int = 200
    grad_clip: float = 1.0
    weight_ema: float = 0.995
    """Decay of the exponential moving average of the weights that is evaluated and saved
    (0 disables)."""
    seed: int = 0
    eval_every: int = 0
    """Evaluate ID success every this many steps (0: only at the end)."""
    eval_episodes: int = 20
    log_every: int = 50
    wandb: bool = True
    """Log to Weights & Biases (offline unless wandb_mode="online")."""
    wandb_mode: Literal["offline", "online", "disabled"] = "offline"
    wandb_group: str | None = None
    """W&B run group (the pipeline: its run folder, resolved)."""
    wandb_name: str | None = None
    """W&B run name (default: train-<task>)."""
    wandb_tags: tuple[str, ...] = ()
    """W&B run tags."""
    arch: PolicyArch = field(default_factory=PolicyArch)
    encoder_steps: int = 1500
    """Image policies with an object head, trained from scratch: first train the image
    encoder and object head alone, on the demos' object positions, for this many steps; then
    train the policy with them frozen (0: train everything together from the start, which on
    PickCube learns the arm's position instead of the cube's; docs/envs.md)."""
    encoder_lr: float = 1e-3
    """Learning rate of the encoder stage (constant)."""
    threads: int = 0
    """torch threads (0: leave torch's default)."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.encoder_steps < 0:
            raise ValueError(f"encoder_steps must be >= 0, got {self.encoder_steps}")
        if not self.encoder_lr > 0:
            raise ValueError(f"encoder_lr must be > 0, got {self.encoder_lr}")
        if not 0 <= self.weight_ema < 1:
            raise ValueError(f"weight_ema must lie in [0, 1), got {self.weight_ema}")
        if self.wandb_mode not in ("offline", "online", "disabled"):
            raise ValueError(
                f"wandb_mode must be offline, online or disabled, got {self.wandb_mode!r}"
            )
        from vlafail_rl._io import check_output_dir

        check_output_dir(self.out, "--out")
        if self.init_from is not None:
            src, out = Path(self.init_from).resolve(), Path(self.out).resolve()
            if out == src or out in src.parents:
                raise ValueError(
                    f"--init-from {self.init_from} lies inside --out {self.out}, whose "
                    "checkpoint training replaces: choose another --out"
                )


MULTITASK_TASKS = ("PickCube", "PushCube", "PullCube", "StackCube", "PlaceSphere")
"""The benchmark's tasks whose demos share their default control mode (``pd_ee_delta_pos``).
LiftPegUpright's default is ``pd_ee_delta_pose`` (7 action dimensions): one policy for all six
acts in that mode's action space, the cube tasks' actions inside it
(:func:`~vlafail_rl.envs.layout.shared_action_layouts`)."""


@dataclass
class MultiTaskConfig(TrainConfig):
    """Train one instruction-conditioned policy on several tasks' demos (each told its task
    by a paraphrased instruction); writes <out>/checkpoint and a copy per task for
    --ckpt-root. (--task and --data are set from the run: "multitask" and --demo-root.)"""

    tasks: tuple[str, ...] = MULTITASK_TASKS
    """The tasks, each with demos under <demo-root>/<task> (one observation mode; end-effector
    control modes may differ)."""
    demo_root: Path = Path("data/demos")
    """The folder of the tasks' demo datasets."""
    max_words: int = 16
    """The text encoder's token slots (a longer instruction is refused)."""
    word_dropout: float = 0.1
    """The fraction of training words replaced by the unknown token."""
    paraphrases: bool = True
    """Train on every paraphrase of each task (False: its ID instruction only)."""
    task_sampling: Literal["windows", "tasks"] = "windows"
    """How a batch draws its samples: uniformly over every task's windows (a task with longer
    or more demos is drawn more often), or each sample's task uniformly first, then one of its
    windows (every task equally often)."""

    def __post_init__(self) -> None:
        self.task = "multitask"
        self.data = self.demo_root
        super().__post_init__()
        self.tasks = tuple(self.tasks)
        if len(self.tasks) < 1 or len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks must name distinct tasks, got {list(self.tasks)}")
        from vlafail_rl.envs.instructions import instructions_of

        for task in self.tasks:
            instructions_of(task)  # KeyError naming the tasks with instructions
        if not 0.0 <= self.word_dropout < 1.0:
            raise ValueError(f"word_dropout must lie in [0, 1), got {self.word_dropout!r}")
        if self.task_sampling not in ("windows", "tasks"):
            raise ValueError(
                f"task_sampling must be 'windows' or 'tasks', got {self.task_sampling!r}"
            )
        if self.max_words < 1:
            raise ValueError(f"max_words must be >= 1, got {self.max_words!r}")
