"""The project's demonstrations as a LeRobotDataset, written by lerobot's own writer.

Runs in the LeRobot environment (``.venv-lerobot``; lerobot is imported when called). Each
task's RGB demo dataset (``vlafail demos --obs-mode rgb``) gives one LeRobot episode per
demonstration: its state (``observation.state``), its task-camera image (the camera feature,
stored as images, not video; the state is the robot's own with ``rgb`` demos and the full
state vector, object poses included, with ``rgb+state`` ones), its action, and one
instruction string per episode, cycling through the task's paraphrases so that every
paraphrase is seen about equally often.

Tasks whose state sizes differ share the largest: the others' states are zero-padded at the
end, as :class:`~vlafail_rl.policies.lerobot.LeRobotChunkedPolicy` pads a smaller
observation. Only the frames up to a demo's success (``demo_length``) are written: LeRobot
pads a chunk that runs past an episode's end and masks it out of the loss
(``action_is_pad``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

__all__ = ["DEFAULT_CAMERA", "demos_to_lerobot"]

logger = logging.getLogger(__name__)

DEFAULT_CAMERA = "observation.images.base"


def demos_to_lerobot(
    demos: Mapping[str, str | Path],
    instructions: Mapping[str, Sequence[str]],
    out: str | Path,
    *,
    repo_id: str = "vlafail/maniskill-demos",
    fps: int = 20,
    camera: str = DEFAULT_CAMERA,
) -> Path:
    """Writes the demo datasets ``demos`` (task -> folder) as one LeRobotDataset at ``out``.

    Args:
        demos: task name -> an RGB demo dataset of that task (all with the same state and
            action sizes and image side).
        instructions: task name -> its instruction paraphrases (at least one each).
        out: the LeRobotDataset root (must not exist yet).

    Returns:
        ``out``.

    Raises:
        ValueError: naming the dataset, for a state-only dataset, a task without instructions,
            or datasets whose sizes disagree.
        FileExistsError: if ``out`` exists.
    """
    import numpy as np
    import torch

    from vlafail_rl.data.demos import load_dataset

    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists: a LeRobotDataset is written to a new folder")
    loaded = {}
    for task, folder in demos.items():
        paraphrases = list(instructions.get(task, ()))
        if not paraphrases or not all(isinstance(p, str) and p.strip() for p in paraphrases):
            raise ValueError(f"task {task!r} needs at least one non-empty instruction")
        data, doc = load_dataset(folder)
        if doc.get("obs_mode", "state") == "state":
            raise ValueError(
                f"{folder} holds state demos; a LeRobot VLA needs camera images: make them with "
                "vlafail demos --obs-mode rgb (or rgb+state)"
            )
        loaded[task] = (data, doc, paraphrases)
    modes = {doc["obs_mode"] for _, doc, _ in loaded.values()}
    if len(modes) != 1:
        raise ValueError(
            f"the demo datasets disagree on obs_mode ({sorted(modes)}): one policy reads one "
            "kind of observation"
        )
    shapes = {
        (doc["action_dim"], tuple(data["pixels"].shape[-3:])) for data, doc, _ in loaded.values()
    }
    if len(shapes) != 1:
        raise ValueError(f"the demo datasets disagree on (action, image) sizes: {shapes}")
    action_dim, image = shapes.pop()
    # Tasks observe different state sizes: one policy takes the largest, the others
    # zero-padded at the end (as LeRobotChunkedPolicy pads a smaller observation).
    obs_dim = max(doc["obs_dim"] for _, doc, _ in loaded.values())
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (obs_dim,), "names": None},
        camera: {"dtype": "image", "shape": image, "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": None},
    }
    dataset = LeRobotDataset.create(repo_id, fps, features, root=out, use_videos=False)
    episodes = 0
    for task, (data, _, paraphrases) in loaded.items():
        obs, action, pixels = data["obs"], data["action"], data["pixels"]
        if obs.shape[-1] < obs_dim:
            obs = torch.nn.functional.pad(obs.float(), (0, obs_dim - obs.shape[-1]))
        lengths = data["demo_length"].reshape(-1)
        for i in range(obs.shape[0]):
            text = paraphrases[i % len(paraphrases)]
            for t in range(int(lengths[i])):
                dataset.add_frame(
                    {
                        "observation.state": obs[i, t].float().numpy(),
                        camera: np.ascontiguousarray(pixels[i, t].numpy()),
                        "action": action[i, t].float().numpy(),
                        "task": text,
                    }
                )
            dataset.save_episode()
            episodes += 1
        logger.info("LeRobotDataset %s: %d episodes of %s", out, obs.shape[0], task)
    dataset.finalize()
    logger.info("LeRobotDataset %s: %d episodes in all", out, episodes)
    return out
