"""Policy checkpoints: safetensors weights + JSON config + normaliser; loading runs no code.

A checkpoint directory holds ``model.safetensors`` (the weights, including the fixed prior
noise ``a0*``), ``config.json`` (the :class:`FlowPolicyConfig` and training metadata) and
``normalizer.safetensors``. Its *fingerprint* (16 hex digits of a SHA-256) covers the weights,
the normaliser and the policy config: LLMD statistics and thresholds record it, and refuse to
serve another checkpoint, including one whose normaliser was swapped in from another run.
Loading treats the files as untrusted: every error names the file and what was expected.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from safetensors.torch import save_file

from vlafail_rl._io import (
    atomic_write,
    atomic_write_text,
    check_output_dir,
    load_tensors,
    read_json,
)
from vlafail_rl.envs.layout import ActionLayout
from vlafail_rl.policies.flow import FlowPolicy, FlowPolicyConfig
from vlafail_rl.policies.normalizer import Normalizer

__all__ = [
    "checkpoint_fingerprint",
    "load_policy",
    "save_policy",
    "trained_action_layout",
    "trained_control_mode",
]

CHECKPOINT_FORMAT = "vlafail-flow-policy"
_FILES = ("model.safetensors", "normalizer.safetensors", "config.json")


def checkpoint_fingerprint(path: str | Path) -> str:
    """SHA-256 (16 hex digits) of a checkpoint's weights, normaliser and policy config.

    Raises:
        FileNotFoundError: if a checkpoint file is missing.
    """
    path = Path(path)
    for name in _FILES:
        if not (path / name).is_file():
            raise FileNotFoundError(f"no policy checkpoint at {path} (missing {name})")
    h = hashlib.sha256()
    for name in _FILES[:2]:
        with open(path / name, "rb") as fh:
            for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                h.update(block)
    config = read_json(path / "config.json", "policy checkpoint config").get("config")
    h.update(json.dumps(config, sort_keys=True).encode())
    return h.hexdigest()[:16]


def save_policy(policy: FlowPolicy, path: str | Path, meta: dict[str, Any] | None = None) -> str:
    """Writes a checkpoint directory atomically file by file; returns its fingerprint."""
    path = check_output_dir(path, "checkpoint folder")
    state = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    atomic_write(path / "model.safetensors", lambda tmp: save_file(state, str(tmp)))
    atomic_write(path / "normalizer.safetensors", policy.normalizer.save)
    doc = {"format": CHECKPOINT_FORMAT, "config": policy.config.to_dict(), "meta": meta or {}}
    atomic_write_text(path / "config.json", json.dumps(doc, indent=2) + "\n")
    return checkpoint_fingerprint(path)


def load_policy(path: str | Path, device: str = "cpu") -> tuple[FlowPolicy, dict[str, Any]]:
    """Loads a checkpoint (no code executed); returns the policy (eval mode) and its metadata.

    Raises:
        FileNotFoundError: if the directory is not a checkpoint.
        ValueError: naming the file, if its config is not a vlafail flow policy, a file is
            corrupt or truncated, holds NaN, or the weights do not fit the config.
    """
    path = Path(path)
    cfg_path = path / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"no policy checkpoint at {path} (missing config.json)")
    doc = read_json(cfg_path, "policy checkpoint config")
    if doc.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{cfg_path} is not a vlafail flow-policy checkpoint config")
    if not isinstance(doc.get("config"), dict):
        raise ValueError(f"{cfg_path} has no policy config object under 'config'")
    fields = dict(doc["config"])
    if fields.get("image_size") and "image_pool" not in fields:
        fields["image_pool"] = "mean"  # image checkpoints written before spatial softmax
    try:
        config = FlowPolicyConfig(**fields)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{cfg_path} has an invalid policy config: {err}") from None
    norm_path = path / "normalizer.safetensors"
    norm = Normalizer.from_tensors(load_tensors(norm_path, "policy normaliser"), norm_path)
    policy = FlowPolicy(config, norm)
    weights_path = path / "model.safetensors"
    try:
        policy.load_state_dict(load_tensors(weights_path, "policy weights"))
    except RuntimeError as err:
        raise ValueError(f"{weights_path}: weights do not match {cfg_path}: {err}") from None
    meta = dict(doc.get("meta") or {})
    meta["fingerprint"] = checkpoint_fingerprint(path)
    return policy.to(device).eval(), meta


def trained_control_mode(meta: dict[str, Any], task: str) -> str | None:
    """The control mode a checkpoint's policy acts in on ``task``: its metadata's
    ``control_mode`` (one mode, or one per task for a multi-task policy); None where the
    metadata names none (a foreign checkpoint), which leaves the task's default.

    Raises:
        ValueError: if a multi-task checkpoint names modes for other tasks only.
    """
    mode = meta.get("control_mode")
    if mode is None or isinstance(mode, str):
        return mode
    if isinstance(mode, dict):
        if task not in mode:
            raise ValueError(
                f"the checkpoint's policy acts on {sorted(mode)}, not {task!r} (its control "
                f"modes: {mode})"
            )
        return str(mode[task])
    raise ValueError(f"a checkpoint's control_mode must be a str or a dict, got {mode!r}")


def trained_action_layout(meta: dict[str, Any], task: str) -> ActionLayout | None:
    """Where ``task``'s actions sit in the policy's actions: the metadata's
    ``action_layout`` entry for the task (a multi-task policy whose tasks act in different
    control modes, :func:`~vlafail_rl.envs.layout.shared_action_layouts`), else None (the
    policy's actions are the control mode's own).

    Raises:
        ValueError: for a malformed entry, quoting it.
    """
    layouts = meta.get("action_layout")
    if layouts is None:
        return None
    if not isinstance(layouts, dict):
        raise ValueError(f"a checkpoint's action_layout must be a dict by task, got {layouts!r}")
    doc = layouts.get(task)
    return None if doc is None else ActionLayout.from_json(doc)
