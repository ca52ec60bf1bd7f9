"""Fine-tuning the flow policy, evaluating success, and the LLMD fitting pass."""

from __future__ import annotations

from vlafail_rl._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "ChunkWindows": "data",
        "PolicyArch": "trainer",
        "SuccessRate": "evaluate",
        "TrainConfig": "trainer",
        "evaluate_success": "evaluate",
        "fit_llmd": "fit_llmd",
        "fit_llmd_from_files": "fit_llmd",
        "train": "trainer",
        "train_mlp_flow": "mlp_flow",
        "warmup_cosine_lr": "schedule",
    },
)

__all__ = [
    "ChunkWindows",
    "PolicyArch",
    "SuccessRate",
    "TrainConfig",
    "evaluate_success",
    "fit_llmd",
    "fit_llmd_from_files",
    "train",
    "train_mlp_flow",
    "warmup_cosine_lr",
]
