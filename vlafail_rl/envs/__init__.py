"""ManiSkill3 tasks behind a torch-native TorchRL environment.

- :class:`ManiSkillEnv`: one task and suite as a TorchRL ``EnvBase`` (CPU single env or
  GPU-batched), fixed-horizon episodes, optional receding-horizon chunk execution.
- :func:`list_suites` / :func:`get_suite` / :func:`get_task`: the ID and OOD suites by name;
  :func:`register_task` / :func:`register_suite` add your own.
- :func:`make_env`: a task and suite as an env: the ``ManiSkillEnv`` plus the suite's
  perturbation transforms (:class:`ObservationNoise`, :class:`ActionNoise`,
  :class:`ActionLatency`, and on the camera images :class:`PixelBlur`, :class:`PixelNoise`,
  :class:`JpegCompression`; :func:`suite_transforms`), or the bare env where it perturbs
  nothing.
- :func:`chunk_to_ee_positions`: a chunk's predicted absolute end-effector positions.

Importing this package registers nothing with gymnasium; building an env does.
"""

from __future__ import annotations

from vlafail_rl._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "ActionLatency": "perturbations",
        "ActionNoise": "perturbations",
        "ChunkConfig": "chunking",
        "InstructionObservation": "conditioning",
        "JpegCompression": "photometric",
        "ManiSkillEnv": "maniskill",
        "ObservationNoise": "perturbations",
        "PixelBlur": "photometric",
        "PixelNoise": "photometric",
        "SUITES": "registry",
        "SuiteSpec": "registry",
        "TASK_INSTRUCTIONS": "instructions",
        "TASKS": "registry",
        "TaskSpec": "registry",
        "chunk_to_ee_positions": "chunking",
        "get_suite": "registry",
        "get_task": "registry",
        "instructions_of": "instructions",
        "suite_instruction": "instructions",
        "list_suites": "registry",
        "make_env": "perturbations",
        "register_suite": "registry",
        "register_task": "registry",
        "register_tasks": "registry",
        "reset_with_fresh_contacts": "maniskill",
        "suite_transforms": "perturbations",
        "unregister_suite": "registry",
        "unregister_task": "registry",
    },
)

__all__ = [
    "SUITES",
    "TASKS",
    "TASK_INSTRUCTIONS",
    "ActionLatency",
    "ActionNoise",
    "ChunkConfig",
    "InstructionObservation",
    "JpegCompression",
    "ManiSkillEnv",
    "ObservationNoise",
    "PixelBlur",
    "PixelNoise",
    "SuiteSpec",
    "TaskSpec",
    "chunk_to_ee_positions",
    "get_suite",
    "get_task",
    "instructions_of",
    "list_suites",
    "make_env",
    "register_suite",
    "register_task",
    "register_tasks",
    "reset_with_fresh_contacts",
    "suite_instruction",
    "suite_transforms",
    "unregister_suite",
    "unregister_task",
]
