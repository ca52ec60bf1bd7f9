"""Language instructions of the tasks: what an instruction-conditioned policy is told.

Each task has paraphrases; the first is its ID instruction (what collection tells the policy),
the others are training paraphrases. The words are plain lower-case English, so a word-level
tokenizer over all of them (:func:`vlafail_rl.policies.lerobot_tiny.instruction_vocabulary`)
encodes every one.

The language suites tell the policy something else (:func:`suite_instruction`): a held-out
paraphrase (:data:`HELDOUT_PARAPHRASES`, never trained on), the ID instruction with words
swapped for synonyms (:data:`SYNONYMS`, mostly outside the training vocabulary), another
task's ID instruction (:data:`OTHER_TASK`), an empty instruction, or a garbled one (words in
reverse order, each spelled backwards). Everything else about the episode stays as it is.
"""

from __future__ import annotations

__all__ = [
    "HELDOUT_PARAPHRASES",
    "LANGUAGE_RULES",
    "OTHER_TASK",
    "SYNONYMS",
    "TASK_INSTRUCTIONS",
    "garble",
    "instructions_of",
    "suite_instruction",
    "with_synonyms",
]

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


HELDOUT_PARAPHRASES: dict[str, str] = {
    "PickCube": "raise the red cube up to the goal position",
    "PushCube": "push the cube forward onto the target",
    "PullCube": "pull the cube toward the robot to the goal",
    "StackCube": "put the red cube onto the green cube",
    "LiftPegUpright": "stand the lying peg upright",
    "PegInsertionSide": "insert the peg sideways into the box hole",
    "PlaceSphere": "put the sphere into the small bin",
}
"""One paraphrase per task that no policy trains on (mostly training words, new phrasing)."""

SYNONYMS: dict[str, str] = {
    "pick": "grab",
    "lift": "hoist",
    "raise": "elevate",
    "cube": "block",
    "goal": "destination",
    "target": "marker",
    "push": "shove",
    "pull": "tug",
    "stack": "pile",
    "place": "set",
    "sphere": "orb",
    "ball": "orb",
    "bin": "basket",
    "peg": "pin",
    "hole": "slot",
    "insert": "slide",
    "region": "area",
    "upright": "vertical",
    "red": "crimson",
    "green": "emerald",
}
"""Word-for-word synonyms of the ``synonyms`` suite (outside the training instructions)."""

OTHER_TASK: dict[str, str] = {
    "PickCube": "PushCube",
    "PushCube": "PullCube",
    "PullCube": "PushCube",
    "StackCube": "PickCube",
    "LiftPegUpright": "PickCube",
    "PegInsertionSide": "LiftPegUpright",
    "PlaceSphere": "StackCube",
}
"""Whose ID instruction the ``other-task`` suite gives each task (a task that acts on the
same scene kind, so the instruction is plausible but wrong)."""

LANGUAGE_RULES = ("paraphrase", "synonyms", "other-task", "empty", "garbled")
"""What a language suite may change the instruction to (a :class:`SuiteSpec`'s ``language``)."""


def with_synonyms(text: str) -> str:
    """``text`` with every word of :data:`SYNONYMS` replaced (others kept).

    Example:
        >>> with_synonyms("pick up the red cube")
        'grab up the crimson block'
    """
    return " ".join(SYNONYMS.get(w, w) for w in text.split())


def garble(text: str) -> str:
    """``text`` with its words in reverse order, each spelled backwards (deterministic).

    Example:
        >>> garble("push the cube")
        'ebuc eht hsup'
    """
    return " ".join(w[::-1] for w in reversed(text.split()))


def suite_instruction(task: str, rule: str | None) -> str:
    """What a suite with language ``rule`` tells the policy for ``task`` (None: the ID
    instruction).

    Raises:
        KeyError: if ``task`` has no instructions, naming those that have.
        ValueError: if ``rule`` is not one of :data:`LANGUAGE_RULES`.
    """
    base = instructions_of(task)[0]
    if rule is None:
        return base
    if rule == "paraphrase":
        return HELDOUT_PARAPHRASES[task]
    if rule == "synonyms":
        return with_synonyms(base)
    if rule == "other-task":
        return instructions_of(OTHER_TASK[task])[0]
    if rule == "empty":
        return ""
    if rule == "garbled":
        return garble(base)
    raise ValueError(f"language rule must be one of {list(LANGUAGE_RULES)}, got {rule!r}")
