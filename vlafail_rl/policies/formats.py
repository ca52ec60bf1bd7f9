"""Checkpoint formats: :func:`load_chunked_policy` loads any registered format as a
:class:`~vlafail_rl.policies.interface.ChunkedPolicy`; :func:`register_policy_format` adds
one (see ``docs/policies.md``). The built-in formats are the project's flow policy
(``vlafail-flow-policy``), the MLP flow policy (``vlafail-mlp-flow``) and a policy server's
address folder (``vlafail-remote``); a LeRobot pi0 / pi05 / SmolVLA folder (its own
``config.json``, ``"type"`` instead of ``"format"``) loads through
:mod:`vlafail_rl.policies.lerobot`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from vlafail_rl.policies.interface import ChunkedPolicy, check_policy

__all__ = ["load_chunked_policy", "register_policy_format", "registered_policy_formats"]

PolicyLoader = Callable[[Path, str], tuple[ChunkedPolicy, dict[str, Any]]]
_FORMATS: dict[str, PolicyLoader] = {}


def register_policy_format(name: str, loader: PolicyLoader) -> None:
    """Registers a checkpoint format: ``loader(path, device)`` -> ``(policy, meta)``.

    ``name`` is the ``"format"`` entry of the checkpoint's ``config.json``; ``meta`` must hold
    ``"fingerprint"``, a digest of everything that determines the policy's outputs (weights,
    normalisation, config), which LLMD statistics and thresholds are bound to.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a policy format needs a non-empty name, got {name!r}")
    _register_builtin()
    _FORMATS[name] = loader


def registered_policy_formats() -> list[str]:
    """The checkpoint formats :func:`load_chunked_policy` reads."""
    _register_builtin()
    return sorted(_FORMATS)


def _load_flow_policy(path: Path, device: str) -> tuple[ChunkedPolicy, dict[str, Any]]:
    """The project's own FlowPolicy checkpoints, through their protocol view."""
    from vlafail_rl.policies.checkpoint import load_policy
    from vlafail_rl.policies.module import FlowPolicyAdapter

    policy, meta = load_policy(path, device)
    return FlowPolicyAdapter(policy), meta


def _register_builtin() -> None:
    """The formats this package ships (registered when first needed, never at import)."""
    from vlafail_rl.policies.checkpoint import CHECKPOINT_FORMAT
    from vlafail_rl.policies.mlp_flow import MLP_FLOW_FORMAT, load_mlp_flow
    from vlafail_rl.policies.remote import load_remote
    from vlafail_rl.policies.server import REMOTE_FORMAT

    _FORMATS.setdefault(CHECKPOINT_FORMAT, _load_flow_policy)
    _FORMATS.setdefault(MLP_FLOW_FORMAT, load_mlp_flow)
    _FORMATS.setdefault(REMOTE_FORMAT, load_remote)


def load_chunked_policy(path: str | Path, device: str = "cpu") -> tuple[ChunkedPolicy, dict]:
    """Loads a checkpoint of any registered format as a :class:`ChunkedPolicy`.

    Raises:
        FileNotFoundError: without ``config.json``.
        ValueError: naming the file, for an unknown format or an invalid checkpoint.
    """
    from vlafail_rl._io import read_json

    _register_builtin()
    path = Path(path)
    doc = read_json(path / "config.json", "policy checkpoint config")
    fmt = doc.get("format")
    from vlafail_rl.policies.lerobot import is_lerobot_checkpoint

    if fmt is None and is_lerobot_checkpoint(doc):  # LeRobot's own folder layout
        from vlafail_rl.policies.lerobot import load_lerobot_policy

        policy, meta = load_lerobot_policy(path, device)
        return check_policy(policy), meta
    if fmt not in _FORMATS:
        raise ValueError(
            f"{path / 'config.json'} has checkpoint format {fmt!r}; registered formats: "
            f"{', '.join(sorted(_FORMATS))} (register yours with register_policy_format)"
        )
    policy, meta = _FORMATS[fmt](path, device)
    check_policy(policy)
    if not meta.get("fingerprint"):
        raise ValueError(f"the loader of format {fmt!r} returned no fingerprint for {path}")
    return policy, meta
