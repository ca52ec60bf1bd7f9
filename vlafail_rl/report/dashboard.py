"""Deprecated: the W&B code moved to :mod:`vlafail_rl.report.wandb_runs` (the runs a pipeline
logs) and :mod:`vlafail_rl.report.wandb_offline` (reading them back offline, the sync command).

Names imported from here keep working until 0.3, with a DeprecationWarning.
"""

from __future__ import annotations

import importlib
import warnings
from typing import Any

_MOVED = {
    **dict.fromkeys(
        ("OfflineRun", "group_runs", "read_offline_run", "sync_command", "wandb_dirs"),
        "vlafail_rl.report.wandb_offline",
    ),
}


def __getattr__(name: str) -> Any:
    target = _MOVED.get(name, "vlafail_rl.report.wandb_runs")
    module = importlib.import_module(target)
    if not hasattr(module, name):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    warnings.warn(
        f"vlafail_rl.report.dashboard.{name} is deprecated and will be removed in 0.3; "
        f"import it from {target}",
        DeprecationWarning,
        stacklevel=2,
    )
    return getattr(module, name)
