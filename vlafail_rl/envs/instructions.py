"""Language instructions of the tasks: what an instruction-conditioned policy is told.

Each task has paraphrases; the first is its ID instruction (what collection tells the policy),
the others are training paraphrases. The words are plain lower-case English, so a word-level
tokenizer over all of them (:func:`vlafail_rl.policies.lerobot_tiny.instruction_vocabulary`)
encodes every one.
"""

from __future__ import annotations

__all__ = ["TASK_INSTRUCTIONS", "instructions_of"]

TASK_INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "PickCube": (
        "pick up the red cube and lift it to the goal",
        "grasp the red cube and raise it to the green target",
        "lift the red cube to the target position",
    ),
    "PushCube": (
        "push the cube to the goal region",
        "slide the cube onto the red and white target",
        "move the cube forward to the target by pushing it",
    ),
    "PullCube": (
        "pull the cube back to the goal region",
        "drag the cube toward the robot onto the target",
        "move the cube back to the target by pulling it",
    ),
    "StackCube": (
        "stack the red cube on the green cube",
        "put the red cube on top of the green cube",
        "place the red cube onto the green one",
    ),
    "LiftPegUpright": (
        "lift the peg and stand it upright",
        "pick up the lying peg and set it upright",
        "turn the peg so that it stands upright",
    ),
    "PegInsertionSide": (
        "insert the peg into the hole in the box",
        "push the peg sideways into the hole",
        "put the peg into the hole from the side",
    ),
    "PlaceSphere": (
        "place the sphere into the bin",
        "put the ball in the small bin",
        "drop the sphere into the container",
    ),
}


def instructions_of(task: str) -> tuple[str, ...]:
    """The paraphrases of ``task`` (the first is its ID instruction).

    Raises:
        KeyError: naming the tasks that have instructions.
    """
    try:
        return TASK_INSTRUCTIONS[task]
    except KeyError:
        raise KeyError(
            f"no instructions for task {task!r}; tasks with instructions: "
            f"{', '.join(sorted(TASK_INSTRUCTIONS))}"
        ) from None
