"""ManiSkill3 tasks behind a torch-native TorchRL environment.

- :class:`ManiSkillEnv`: one task and suite as a TorchRL ``EnvBase`` (CPU single env or
  GPU-batched), fixed-horizon episodes, optional receding-horizon chunk execution.
- :func:`list_suites` / :func:`get_suite` / :func:`get_task`: the ID and OOD suites by name;
  :func:`register_task` / :func:`register_suite` add your own.
- :func:`chunk_to_ee_positions`: a chunk's predicted absolute end-effector positions.

Importing this package registers nothing with gymnasium; building an env does.
"""

from __future__ import annotations

from vlafail_rl.envs.chunking import ChunkConfig, chunk_to_ee_positions
from vlafail_rl.envs.maniskill import ManiSkillEnv, reset_with_fresh_contacts
from vlafail_rl.envs.registry import (
    SUITES,
    TASKS,
    SuiteSpec,
    TaskSpec,
    get_suite,
    get_task,
    list_suites,
    register_suite,
    register_task,
    register_tasks,
    unregister_suite,
    unregister_task,
)

__all__ = [
    "SUITES",
    "TASKS",
    "ChunkConfig",
    "ManiSkillEnv",
    "SuiteSpec",
    "TaskSpec",
    "chunk_to_ee_positions",
    "get_suite",
    "get_task",
    "list_suites",
    "register_suite",
    "register_task",
    "register_tasks",
    "reset_with_fresh_contacts",
    "unregister_suite",
    "unregister_task",
]
