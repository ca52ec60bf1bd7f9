"""One action space for tasks that act in different control modes.

A multi-task policy outputs one action vector for every task. Where the tasks' demonstrations
use different end-effector control modes (LiftPegUpright turns its peg and acts in
``pd_ee_delta_pose``, ``[x, y, z, rx, ry, rz, gripper]``; the cube tasks act in
``pd_ee_delta_pos``, ``[x, y, z, gripper]``), the policy acts in the widest of them and each
task's controller reads its own entries: an :class:`ActionLayout` is the policy's action width
and, in the task's order, the indices of the entries its controller takes. Training embeds
each task's demo actions (zeros in the entries it does not have), the env selects them
back, so every task acts in the mode its demonstrations were made in.

Only modes whose entries are named in :data:`MODE_ENTRIES` can share a layout, and only when
one of them holds every entry of the others.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

__all__ = ["MODE_ENTRIES", "ActionLayout", "shared_action_layouts"]

MODE_ENTRIES: dict[str, tuple[str, ...]] = {
    "pd_ee_delta_pos": ("x", "y", "z", "gripper"),
    "pd_ee_delta_pose": ("x", "y", "z", "rx", "ry", "rz", "gripper"),
    "pd_ee_target_delta_pos": ("x", "y", "z", "gripper"),
    "pd_ee_target_delta_pose": ("x", "y", "z", "rx", "ry", "rz", "gripper"),
}
"""The entries of the end-effector control modes' actions (a Panda arm with its gripper)."""


@dataclass(frozen=True)
class ActionLayout:
    """Where a task's actions sit in a wider policy action.

    Args:
        width: the policy's action size.
        index: the policy entries the task's controller takes, in the controller's order
            (distinct, each in ``[0, width)``).

    Example:
        >>> layout = ActionLayout(7, (0, 1, 2, 6))  # pd_ee_delta_pos inside pd_ee_delta_pose
        >>> wide = layout.embed(torch.tensor([[0.1, 0.2, 0.3, -1.0]]))
        >>> wide.tolist()
        [[0.10000000149011612, 0.20000000298023224, 0.30000001192092896, 0.0, 0.0, 0.0, -1.0]]
        >>> layout.select(wide).tolist()
        [[0.10000000149011612, 0.20000000298023224, 0.30000001192092896, -1.0]]
    """

    width: int
    index: tuple[int, ...]

    def __post_init__(self) -> None:
        if isinstance(self.width, bool) or not isinstance(self.width, int) or self.width < 1:
            raise ValueError(f"an action layout's width must be a positive int, got {self.width!r}")
        index = tuple(self.index)
        bad = [i for i in index if isinstance(i, bool) or not isinstance(i, int)]
        if not index or bad or len(set(index)) != len(index):
            raise ValueError(f"an action layout's index must be distinct ints, got {self.index!r}")
        if min(index) < 0 or max(index) >= self.width:
            raise ValueError(
                f"an action layout's index {list(index)} must lie in [0, {self.width}) (its width)"
            )
        object.__setattr__(self, "index", index)

    @functools.cached_property
    def _positions(self) -> torch.Tensor:
        """``index`` as a tensor, built once (:meth:`select` runs at every control step) and
        on first use, so that a layout unpickled from another version has it too."""
        return torch.tensor(self.index, dtype=torch.int64)

    @property
    def dim(self) -> int:
        """The task's own action size."""
        return len(self.index)

    def select(self, actions: torch.Tensor) -> torch.Tensor:
        """``[..., width]`` policy actions -> ``[..., dim]`` the task's controller takes."""
        if actions.shape[-1] != self.width:
            raise ValueError(
                f"actions have {actions.shape[-1]} entries; this layout expects {self.width}"
            )
        return actions.index_select(-1, self._positions.to(actions.device))

    def embed(self, actions: torch.Tensor) -> torch.Tensor:
        """``[..., dim]`` task actions -> ``[..., width]``, zeros in the other entries."""
        if actions.shape[-1] != self.dim:
            raise ValueError(
                f"actions have {actions.shape[-1]} entries; this layout's task has {self.dim}"
            )
        out = actions.new_zeros((*actions.shape[:-1], self.width))
        return out.index_copy_(-1, self._positions.to(actions.device), actions)

    def to_json(self) -> dict[str, Any]:
        """The layout as a JSON object (how checkpoints record it)."""
        return {"width": self.width, "index": list(self.index)}

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> ActionLayout:
        """The inverse of :meth:`to_json`; a malformed object is refused, quoting it."""
        if not isinstance(doc, Mapping) or set(doc) != {"width", "index"}:
            raise ValueError(
                f"an action layout is {{'width': int, 'index': [int, ...]}}, got {doc!r}"
            )
        index = doc["index"]
        if not isinstance(index, Sequence) or isinstance(index, str):
            raise ValueError(f"an action layout's index must be a list of ints, got {index!r}")
        return cls(doc["width"], tuple(index))


def shared_action_layouts(
    modes: Mapping[str, tuple[str, int]],
) -> dict[str, ActionLayout | None]:
    """Each task's layout in one policy action for ``{task: (control mode, action size)}``.

    All tasks in one mode (and size): ``None`` for every task (the policy acts in that mode's
    own action space). Otherwise the widest mode's entries are the policy's, a task in that
    mode gets ``None`` and every other task the indices of its entries.

    Raises:
        ValueError: naming the modes, when one of them has no named entries
            (:data:`MODE_ENTRIES`), its action size is not its entries', or no mode holds
            every other mode's entries.

    Example:
        >>> shared_action_layouts({"PickCube": ("pd_ee_delta_pos", 4),
        ...                        "LiftPegUpright": ("pd_ee_delta_pose", 7)})
        {'PickCube': ActionLayout(width=7, index=(0, 1, 2, 6)), 'LiftPegUpright': None}
    """
    if len(set(modes.values())) <= 1:
        return dict.fromkeys(modes)
    unknown = {t: m for t, (m, _) in modes.items() if m not in MODE_ENTRIES}
    if unknown:
        raise ValueError(
            f"the tasks' demos act in different control modes ({dict(modes)}); one policy can "
            f"act for several modes only where their action entries are known "
            f"({sorted(MODE_ENTRIES)}), not {unknown}: make every task's demos in one "
            "control mode (vlafail demos --control-mode)"
        )
    sizes = {t: (m, d) for t, (m, d) in modes.items() if d != len(MODE_ENTRIES[m])}
    if sizes:
        raise ValueError(
            "these demos' action sizes are not their control modes' "
            f"({ {m: len(e) for m, e in MODE_ENTRIES.items()} }): {sizes}"
        )
    wide = max({m for m, _ in modes.values()}, key=lambda m: len(MODE_ENTRIES[m]))
    entries = MODE_ENTRIES[wide]
    out: dict[str, ActionLayout | None] = {}
    for task, (mode, _) in modes.items():
        if mode == wide:
            out[task] = None
            continue
        missing = [e for e in MODE_ENTRIES[mode] if e not in entries]
        if missing:
            raise ValueError(
                f"{task}'s control mode {mode!r} has entries {missing} that {wide!r} lacks, so "
                f"one policy cannot act in both: {dict(modes)}"
            )
        out[task] = ActionLayout(len(entries), tuple(entries.index(e) for e in MODE_ENTRIES[mode]))
    return out
