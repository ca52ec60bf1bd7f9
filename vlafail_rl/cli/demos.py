"""``vlafail demos``: motion-planned demonstrations for a task, resumable and in parallel."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from vlafail_rl.data.config import DemoConfig
from vlafail_rl.envs.obs_modes import ObsMode


@dataclass
class Demos:
    """Generate successful demonstrations with ManiSkill's motion planner, padded to the horizon."""

    task: str = "PickCube"
    """Task name (vlafail suites lists them): PickCube, StackCube, PlaceSphere, ..."""
    num: int = 10
    """Successful demos wanted."""
    out: Path | None = None
    """Dataset directory (default: data/demos/<task>). Rerunning continues an interrupted run."""
    workers: int = 1
    """Parallel simulator processes."""
    control_mode: str | None = None
    """Control mode of the stored actions (default: the task's)."""
    start_seed: int = 0
    """First seed tried."""
    max_seeds: int | None = None
    """Stop after trying this many seeds (default: 20 x num)."""
    obs_mode: ObsMode = "state"
    """state; rgb: also store every step's camera image (pixels) for image policies, with the
    robot's own state; rgb+state: the image and the full (privileged) state vector."""
    image_size: int = 64
    """With images: side of the stored images (the 128x128 camera area-downsampled; 0: 128)."""
    suite: str = "id"
    """Suite whose scene the demos are planned and recorded in (vlafail suites lists them)."""

    def run(self) -> Path:
        from vlafail_rl.data.demos import generate_demos

        cfg = DemoConfig(
            task=self.task,
            num=self.num,
            out_dir=self.out or Path("data/demos") / self.task,
            control_mode=self.control_mode,
            start_seed=self.start_seed,
            max_seeds=self.max_seeds,
            workers=self.workers,
            obs_mode=self.obs_mode,
            image_size=self.image_size,
            suite=self.suite,
        )
        return generate_demos(cfg)


def main(cmd: Demos) -> None:
    from vlafail_rl.data.demos import load_dataset

    path = cmd.run()
    _, doc = load_dataset(path)
    lengths = doc["demo_lengths"]
    obs = doc.get("obs_mode", "state")
    if obs != "state":
        obs = f"{obs} {doc['image_size']}x{doc['image_size']}"
    if doc.get("suite", "id") != "id":
        obs += f" observations, suite {doc['suite']}"
    else:
        obs += " observations"
    print(
        f"{doc['num_episodes']} {doc['task']} demos ({doc['control_mode']}, {obs}, "
        f"horizon {doc['horizon']}, demo lengths {min(lengths)}-{max(lengths)} steps) in {path}"
    )
