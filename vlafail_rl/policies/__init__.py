"""Chunked flow-matching policies with the interface the detectors need.

- :class:`ChunkedPolicy` (:mod:`vlafail_rl.policies.interface`): the protocol everything
  outside this package depends on; :func:`load_chunked_policy` loads any registered
  checkpoint format as one, :func:`register_policy_format` adds a format.
- :class:`FlowPolicy` (with :class:`FlowPolicyConfig`; formerly ``ChunkedFlowPolicy``, a name
  that keeps working with a DeprecationWarning until 0.3): the project's transformer action
  expert over H noisy action tokens; LeRobot-style ``reset`` / ``forward`` /
  ``predict_action_chunk`` / ``select_action``, plus ``last_layer_features`` (LLMD),
  ``sample_chunks`` and ``flow_loss`` (the baselines); :class:`FlowPolicyAdapter` (formerly
  ``FlowChunkedPolicy``) is its protocol view.
- :class:`PolicyActor` (also ``FlowPolicyActor``): any chunked policy as a TorchRL actor.
- :class:`Normalizer`: statistics kept outside the model.
- :func:`save_policy` / :func:`load_policy`: safetensors checkpoints with a fingerprint.
"""

from __future__ import annotations

from vlafail_rl._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "FlowPolicy": "flow",
        "ChunkedPolicy": "interface",
        "FeatureTap": "tap",
        "FeatureTapError": "tap",
        "FlowPolicyAdapter": "module",
        "FlowPolicyActor": "module",
        "FlowPolicyConfig": "flow",
        "MLPFlowConfig": "mlp_flow",
        "MLPFlowPolicy": "mlp_flow",
        "MissingCapabilityError": "interface",
        "NoiseMode": "flow",
        "Normalizer": "normalizer",
        "PolicyActor": "module",
        "RangeNormalizer": "mlp_flow",
        "as_chunked_policy": "module",
        "check_env_inputs": "interface",
        "checkpoint_fingerprint": "checkpoint",
        "has_capability": "interface",
        "load_chunked_policy": "formats",
        "load_mlp_flow": "mlp_flow",
        "load_policy": "checkpoint",
        "noise_from_seed": "interface",
        "obs_mode_of": "interface",
        "policy_batch": "interface",
        "register_policy_format": "formats",
        "require": "interface",
        "resize_pixels": "module",
        "sample_chunks": "interface",
        "save_mlp_flow": "mlp_flow",
        "save_policy": "checkpoint",
    },
    renamed={
        "ChunkedFlowPolicy": ("FlowPolicy", "0.3"),
        "FlowChunkedPolicy": ("FlowPolicyAdapter", "0.3"),
    },
)

__all__ = [
    "ChunkedPolicy",
    "FeatureTap",
    "FeatureTapError",
    "FlowPolicy",
    "FlowPolicyActor",
    "FlowPolicyAdapter",
    "FlowPolicyConfig",
    "MLPFlowConfig",
    "MLPFlowPolicy",
    "MissingCapabilityError",
    "NoiseMode",
    "Normalizer",
    "PolicyActor",
    "RangeNormalizer",
    "as_chunked_policy",
    "check_env_inputs",
    "checkpoint_fingerprint",
    "has_capability",
    "load_chunked_policy",
    "load_mlp_flow",
    "load_policy",
    "noise_from_seed",
    "obs_mode_of",
    "policy_batch",
    "register_policy_format",
    "require",
    "resize_pixels",
    "sample_chunks",
    "save_mlp_flow",
    "save_policy",
]
