"""What vlafail needs of a chunked flow-matching policy: the :class:`ChunkedPolicy` protocol.

Everything outside :mod:`vlafail_rl.policies` (collection, the detector transforms, replay
scoring, the LLMD fit, the pipeline) depends on this protocol, never on a policy class. A
policy provides:

- its shape: ``chunk_length`` (H), ``executed`` (R < H), ``action_dim`` (D), ``feature_dim``
  (F, the LLMD feature width), ``noise_shape`` (the prior noise ``[H, D_noise]``, where
  ``D_noise`` may be a padded action width, as in pi0's 32);
- ``in_keys``: the tensordict entries it reads for one query (``"observation"``, and
  ``"pixels"`` for image policies);
- ``prior_noise`` (``a0*``, ``[H, D_noise]``) and ``noise_seed`` (its seed, or None);
- ``predict_action_chunk(batch, noise=None)``: a chunk ``[B, H, D]`` in the env's action
  units, from the given prior noise ``[B, H, D_noise]`` (None: random);
- ``llmd_features(batch, noise=None)``: the last-layer features ``[B, H, F]`` at the first
  denoising call of a chunk, from ``noise`` ``[B, H, D_noise]`` (None: ``prior_noise``).

Optional capabilities, used when present:

- ``predict_with_features(batch, noise)`` -> ``(chunk, features)``: both from one sampling
  pass (when ``noise`` is ``a0*`` the first denoising call *is* the feature pass);
- ``sample_chunks(batch, n, generator)`` -> ``[B, n, H, D]`` (default: ``n`` random prior
  noises through ``predict_action_chunk``);
- ``flow_loss(batch, chunks, t, noise)`` -> ``[B]``: the flow-matching loss against given
  chunks at flow times ``t [B, n]`` and noises ``[B, n, H, D_noise]`` (the Diff baseline;
  a policy without it cannot be scored by Diff, see :func:`require`).

:func:`vlafail_rl.policies.formats.load_chunked_policy` loads any checkpoint whose
``config.json`` names a registered format (``register_policy_format``); see
``docs/policies.md`` for wrapping your own policy, including LeRobot and openpi ones.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = [
    "OPTIONAL_CAPABILITIES",
    "ChunkedPolicy",
    "MissingCapabilityError",
    "check_env_inputs",
    "conditioning_of",
    "has_capability",
    "noise_from_seed",
    "obs_mode_of",
    "policy_batch",
    "predict_with_features",
    "require",
    "sample_chunks",
]


@runtime_checkable
class ChunkedPolicy(Protocol):
    """A chunked flow-matching policy as vlafail sees it (see the module docstring)."""

    @property
    def chunk_length(self) -> int: ...

    @property
    def executed(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    @property
    def feature_dim(self) -> int: ...

    @property
    def noise_shape(self) -> tuple[int, int]: ...

    @property
    def in_keys(self) -> tuple[str, ...]: ...

    @property
    def prior_noise(self) -> torch.Tensor: ...

    @property
    def noise_seed(self) -> int | None: ...

    def predict_action_chunk(
        self, batch: TensorDictBase, noise: torch.Tensor | None = None
    ) -> torch.Tensor: ...

    def llmd_features(
        self, batch: TensorDictBase, noise: torch.Tensor | None = None
    ) -> torch.Tensor: ...


class MissingCapabilityError(ValueError):
    """A detector needs a capability the policy does not provide."""


OPTIONAL_CAPABILITIES = ("predict_with_features", "sample_chunks", "flow_loss")
"""The optional members of the protocol (:func:`has_capability`)."""
_OPTIONAL = OPTIONAL_CAPABILITIES


def has_capability(policy: Any, name: str) -> bool:
    """Whether ``policy`` provides the optional capability ``name``."""
    if name not in _OPTIONAL:
        raise ValueError(f"unknown capability {name!r}; optional ones: {', '.join(_OPTIONAL)}")
    return callable(getattr(policy, name, None))


def require(policy: Any, name: str, needed_by: str) -> None:
    """Raises :class:`MissingCapabilityError` unless ``policy`` provides ``name``.

    Example:
        >>> class NoLoss:
        ...     pass
        >>> require(NoLoss(), "flow_loss", "the Diff baseline")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        vlafail_rl.policies.interface.MissingCapabilityError: the Diff baseline needs ...
    """
    if not has_capability(policy, name):
        signature = {
            "flow_loss": "flow_loss(batch, chunks, t, noise)",
            "sample_chunks": "sample_chunks(batch, n, generator)",
            "predict_with_features": "predict_with_features(batch, noise)",
        }[name]
        raise MissingCapabilityError(
            f"{needed_by} needs the policy's {signature}, which {type(policy).__name__} does "
            "not provide"
        )


def check_policy(policy: Any) -> ChunkedPolicy:
    """Validates a policy against the protocol, with errors naming what is missing or wrong."""
    missing = [
        name
        for name in (
            "chunk_length",
            "executed",
            "action_dim",
            "feature_dim",
            "noise_shape",
            "in_keys",
            "prior_noise",
            "noise_seed",
            "predict_action_chunk",
            "llmd_features",
        )
        if not hasattr(policy, name)
    ]
    if missing:
        raise TypeError(
            f"{type(policy).__name__} is not a ChunkedPolicy: it lacks {missing} (see "
            "vlafail_rl.policies.interface)"
        )
    h, r = int(policy.chunk_length), int(policy.executed)
    if not 1 <= r < h:
        raise ValueError(f"a chunked policy needs 1 <= executed < chunk_length, got R={r}, H={h}")
    if tuple(policy.prior_noise.shape) != tuple(policy.noise_shape):
        raise ValueError(
            f"prior_noise has shape {tuple(policy.prior_noise.shape)}, noise_shape says "
            f"{tuple(policy.noise_shape)}"
        )
    return policy


def policy_batch(policy: ChunkedPolicy, source: TensorDictBase) -> TensorDict:
    """The entries ``policy`` reads, flattened to one batch dimension ``[B, ...]``.

    ``source`` holds the keys in ``policy.in_keys`` with any leading batch shape; the
    observation's last dimension (and the images' last three) are kept.
    """
    first = source.get(policy.in_keys[0], None)
    if first is None:
        raise KeyError(
            f"the policy reads {list(policy.in_keys)} but the input has no "
            f"{policy.in_keys[0]!r} entry"
        )
    lead = first.shape[: source.batch_dims] if source.batch_dims else first.shape[:-1]
    n = int(torch.Size(lead).numel())
    out = {}
    for key in policy.in_keys:
        value = source.get(key, None)
        if value is None:
            hint = " (an image policy: use an env with obs_mode='rgb')" if key == "pixels" else ""
            raise KeyError(
                f"the policy reads {list(policy.in_keys)} but the input has no {key!r}{hint}"
            )
        out[key] = value.reshape(n, *value.shape[len(lead) :])
    return TensorDict(out, batch_size=[n])


def obs_mode_of(policy: ChunkedPolicy) -> str:
    """The env observations ``policy`` reads: its ``obs_mode`` attribute where it has one (an
    image policy trained with the full state vector says ``"rgb+state"``), else ``"rgb"`` for
    a policy that reads camera images (``"pixels"`` in ``in_keys``) and ``"state"``.

    Raises:
        ValueError: for an ``obs_mode`` attribute that is not an observation mode, or one
            that disagrees with ``in_keys`` (images declared but not read, or the reverse).
    """
    from vlafail_rl.envs.obs_modes import has_images, validate_obs_mode

    reads = "pixels" in policy.in_keys
    declared = getattr(policy, "obs_mode", None)
    if declared is None:
        return "rgb" if reads else "state"
    mode = validate_obs_mode(declared, f"{type(policy).__name__}.obs_mode")
    if has_images(mode) != reads:
        raise ValueError(
            f"{type(policy).__name__} declares obs_mode={mode!r} but reads "
            f"{list(policy.in_keys)}: a policy that reads 'pixels' needs an image mode"
        )
    return mode


def conditioning_of(policy: Any) -> Any:
    """An instruction-conditioned policy's observation layout
    (:class:`~vlafail_rl.policies.text.Conditioning`: its ``conditioning`` attribute), or None
    for a policy that reads the plain state.

    Raises:
        TypeError: if the policy's ``conditioning`` is something else.
    """
    from vlafail_rl.policies.text import Conditioning

    found = getattr(policy, "conditioning", None)
    if found is not None and not isinstance(found, Conditioning):
        raise TypeError(
            f"a policy's conditioning must be a vlafail_rl.policies.text.Conditioning or None, "
            f"got {type(found).__name__}"
        )
    return found


def check_env_inputs(
    policy: ChunkedPolicy,
    obs_mode: str | None = None,
    image_size: int | None = None,
    source: object = "the policy",
) -> tuple[str, int]:
    """The observation mode and image side (0 for state) ``policy`` needs, checked against
    what the caller asks for (None: whatever the policy needs).

    An image policy's side is its ``image_size`` attribute (the project's policies have one);
    a policy without it takes camera images of any side.

    Raises:
        ValueError: naming both modes for an image policy on a state env or the reverse, and
            both sizes for an image size the policy was not trained with.
    """
    need = obs_mode_of(policy)
    if obs_mode is not None and obs_mode != need:
        raise ValueError(
            f"{source} is a {need!r} policy (it reads {list(policy.in_keys)}) but the env was "
            f"asked for obs_mode={obs_mode!r}: use obs_mode={need!r} or a {obs_mode!r} policy"
        )
    images = need != "state"
    size = int(getattr(policy, "image_size", 0) or 0) if images else 0
    if image_size is not None and need == "state" and image_size:
        raise ValueError(
            f"{source} is a 'state' policy: it reads no images, but image_size={image_size} "
            "was asked"
        )
    if image_size is not None and images and size and image_size != size:
        raise ValueError(
            f"{source} was trained on {size}x{size} images, not {image_size}x{image_size}: "
            f"use image_size={size} (or train a policy at {image_size})"
        )
    return need, size if size else int(image_size or 0)


def noise_from_seed(policy: ChunkedPolicy, seed: int) -> torch.Tensor:
    """A prior noise sample ``[H, D_noise]`` drawn from ``seed`` (``torch.Generator``), the
    way :class:`~vlafail_rl.policies.FlowPolicy` draws its ``a0*``: LLMD under another
    ``a0*`` seed is ``policy.llmd_features(batch, noise_from_seed(policy, s).expand(B, ...))``.
    """
    gen = torch.Generator().manual_seed(int(seed))
    return torch.randn(*policy.noise_shape, generator=gen)


def predict_with_features(
    policy: ChunkedPolicy, batch: TensorDictBase, noise: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """A chunk and the LLMD features, in one pass where the policy allows it."""
    if has_capability(policy, "predict_with_features"):
        return policy.predict_with_features(batch, noise)
    return policy.predict_action_chunk(batch, noise), policy.llmd_features(batch)


def sample_chunks(
    policy: ChunkedPolicy,
    batch: TensorDictBase,
    n: int,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """``n`` sampled chunks per input, ``[B, n, H, D]`` (ACE, STAC), with the policy's own
    ``sample_chunks`` if it has one, else ``n`` random prior noises drawn from ``generator``."""
    if has_capability(policy, "sample_chunks"):
        return policy.sample_chunks(batch, n, generator)
    b = batch.batch_size[0]
    rep = batch.apply(lambda x: x.repeat_interleave(n, dim=0), batch_size=[b * n])
    noise = torch.randn(b * n, *policy.noise_shape, generator=generator)
    chunks = policy.predict_action_chunk(rep, noise)
    return chunks.reshape(b, n, *chunks.shape[1:])
