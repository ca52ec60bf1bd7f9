"""The observation modes an env, a demo dataset, a rollout store and a pipeline agree on.

- ``"state"``: the flat state vector ManiSkill's ``state`` mode gives (robot joints, the
  end-effector pose, the task's object poses and goal).
- ``"rgb"``: the task camera's image (``pixels``) plus the robot's own state only (joints,
  end-effector pose and what the task adds to it without privileged knowledge: PushCube, for
  one, gives neither the cube's nor the goal's position), as a deployed VLA sees the scene.
- ``"rgb+state"``: the image plus the full state vector of ``"state"`` (ManiSkill's
  ``rgb+state_dict``). Privileged: an image policy that also knows where the objects are. It
  separates "cannot localise the object from the image" from "cannot act" when a small image
  policy fails.

Pure constants and helpers (no simulator import).
"""

from __future__ import annotations

from typing import Literal

__all__ = ["OBS_MODES", "ObsMode", "has_images", "maniskill_obs_mode", "validate_obs_mode"]

ObsMode = Literal["state", "rgb", "rgb+state"]

OBS_MODES: tuple[str, ...] = ("state", "rgb", "rgb+state")

_MANISKILL = {"state": "state", "rgb": "rgb", "rgb+state": "rgb+state_dict"}


def validate_obs_mode(obs_mode: str, where: str = "obs_mode") -> str:
    """``obs_mode`` if it is one of :data:`OBS_MODES`; else a ValueError quoting it."""
    if obs_mode not in OBS_MODES:
        raise ValueError(f"{where} must be one of {', '.join(OBS_MODES)}; got {obs_mode!r}")
    return obs_mode


def has_images(obs_mode: str) -> bool:
    """Whether observations of ``obs_mode`` carry the camera image (``pixels``)."""
    return validate_obs_mode(obs_mode) != "state"


def maniskill_obs_mode(obs_mode: str) -> str:
    """The ``obs_mode`` ManiSkill's ``gym.make`` takes for ours."""
    return _MANISKILL[validate_obs_mode(obs_mode)]
