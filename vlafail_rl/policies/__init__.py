"""Chunked flow-matching policies with the interface the detectors need.

- :class:`ChunkedPolicy` (:mod:`vlafail_rl.policies.interface`): the protocol everything
  outside this package depends on; :func:`load_chunked_policy` loads any registered
  checkpoint format as one, :func:`register_policy_format` adds a format.
- :class:`ChunkedFlowPolicy`: the project's transformer action expert over H noisy action
  tokens; LeRobot-style ``reset`` / ``forward`` / ``predict_action_chunk`` / ``select_action``,
  plus ``last_layer_features`` (LLMD), ``sample_chunks`` and ``flow_loss`` (the baselines);
  :class:`FlowChunkedPolicy` is its protocol view.
- :class:`PolicyActor` (also ``FlowPolicyActor``): any chunked policy as a TorchRL actor.
- :class:`Normalizer`: statistics kept outside the model.
- :func:`save_policy` / :func:`load_policy`: safetensors checkpoints with a fingerprint.
"""

from __future__ import annotations

from vlafail_rl.policies.checkpoint import checkpoint_fingerprint, load_policy, save_policy
from vlafail_rl.policies.flow import ChunkedFlowPolicy, FlowPolicyConfig, NoiseMode
from vlafail_rl.policies.interface import (
    ChunkedPolicy,
    MissingCapabilityError,
    has_capability,
    load_chunked_policy,
    noise_from_seed,
    policy_batch,
    register_policy_format,
    require,
    sample_chunks,
)
from vlafail_rl.policies.mlp_flow import (
    MLPFlowConfig,
    MLPFlowPolicy,
    RangeNormalizer,
    load_mlp_flow,
    save_mlp_flow,
    train_mlp_flow,
)
from vlafail_rl.policies.module import (
    FlowChunkedPolicy,
    FlowPolicyActor,
    PolicyActor,
    as_chunked_policy,
    resize_pixels,
)
from vlafail_rl.policies.normalizer import Normalizer
from vlafail_rl.policies.tap import FeatureTap, FeatureTapError

__all__ = [
    "ChunkedFlowPolicy",
    "ChunkedPolicy",
    "FeatureTap",
    "FeatureTapError",
    "FlowChunkedPolicy",
    "FlowPolicyActor",
    "FlowPolicyConfig",
    "MLPFlowConfig",
    "MLPFlowPolicy",
    "MissingCapabilityError",
    "NoiseMode",
    "Normalizer",
    "PolicyActor",
    "RangeNormalizer",
    "as_chunked_policy",
    "checkpoint_fingerprint",
    "has_capability",
    "load_chunked_policy",
    "load_mlp_flow",
    "load_policy",
    "noise_from_seed",
    "policy_batch",
    "register_policy_format",
    "require",
    "resize_pixels",
    "sample_chunks",
    "save_mlp_flow",
    "save_policy",
    "train_mlp_flow",
]
