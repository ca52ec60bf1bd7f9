"""The policy as a TensorDict module for TorchRL envs and collectors.

- :class:`FlowPolicyAdapter`: the project's :class:`FlowPolicy` seen through the
  :class:`~vlafail_rl.policies.interface.ChunkedPolicy` protocol (what every consumer
  outside ``policies/`` uses);
- :class:`PolicyActor`: any ``ChunkedPolicy`` as a TorchRL actor writing the chunk and the
  LLMD features (``FlowPolicyActor`` is the same class, under its first name).

:func:`resize_pixels` is the one image resize of the RGB path: demo recording stores camera
images at the dataset's ``image_size`` with it, and :class:`FlowPolicyAdapter` brings the env's
camera images to the policy's ``image_size`` with it, so training and run-time inputs match
bit for bit.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from vlafail_rl.policies.flow import FlowPolicy, FlowPolicyConfig, NoiseMode
from vlafail_rl.policies.interface import ChunkedPolicy, check_policy, policy_batch
from vlafail_rl.policies.text import Conditioning

__all__ = ["FlowPolicyActor", "FlowPolicyAdapter", "PolicyActor", "resize_pixels"]


def resize_pixels(pixels: torch.Tensor, size: int) -> torch.Tensor:
    """Resizes channel-last uint8 images ``[..., S, S, 3]`` to ``[..., size, size, 3]``.

    Area interpolation (for an integer factor, the mean of each block of pixels), rounded
    half to even back to uint8; images already of side ``size`` are returned unchanged.
    Deterministic, so a dataset recorded at ``size`` and a camera image resized at run time
    agree exactly.

    Example:
        >>> img = torch.arange(16, dtype=torch.uint8).reshape(4, 4, 1).expand(4, 4, 3)
        >>> resize_pixels(img, 2)[..., 0].tolist()
        [[2, 4], [10, 12]]
    """
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ValueError(f"size must be a positive int, got {size!r}")
    if pixels.ndim < 3 or pixels.shape[-1] != 3 or pixels.shape[-3] != pixels.shape[-2]:
        raise ValueError(
            f"pixels must be square channel-last images [..., S, S, 3], got {tuple(pixels.shape)}"
        )
    if pixels.dtype != torch.uint8:
        raise ValueError(f"pixels must be uint8, got {pixels.dtype}")
    if pixels.shape[-2] == size:
        return pixels
    lead = pixels.shape[:-3]
    x = pixels.reshape(-1, *pixels.shape[-3:]).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=(size, size), mode="area")
    out = x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
    return out.reshape(*lead, size, size, 3).contiguous()


class FlowPolicyAdapter:
    """A :class:`FlowPolicy` as a :class:`~vlafail_rl.policies.interface.ChunkedPolicy`.

    Reads ``observation_key`` (and, for a policy with an image encoder, ``pixels_key``:
    channel-last uint8 images of any side, resized to the policy's ``image_size`` with
    :func:`resize_pixels`) from a tensordict batch.

    Example:
        >>> from tensordict import TensorDict
        >>> from vlafail_rl.policies import FlowPolicyConfig, Normalizer
        >>> cfg = FlowPolicyConfig(obs_dim=6, action_dim=4, width=32, depth=1, heads=2)
        >>> pol = FlowPolicy(cfg, Normalizer.fit(torch.randn(9, 6), torch.rand(9, 4)))
        >>> p = FlowPolicyAdapter(pol)
        >>> batch = TensorDict({"observation": torch.randn(3, 6)}, [3])
        >>> p.predict_action_chunk(batch).shape, p.llmd_features(batch).shape
        (torch.Size([3, 16, 4]), torch.Size([3, 16, 32]))
    """

    def __init__(
        self,
        policy: FlowPolicy,
        observation_key: str = "observation",
        pixels_key: str = "pixels",
    ) -> None:
        self.module = policy
        self.observation_key = observation_key
        self.pixels_key = pixels_key
        c = policy.config
        self.in_keys: tuple[str, ...] = (observation_key,) + ((pixels_key,) if c.image_size else ())

    # ------------------------------------------------------------------------ shape
    @property
    def config(self) -> FlowPolicyConfig:
        """The wrapped policy's config (for code that trains this policy)."""
        return self.module.config

    @property
    def chunk_length(self) -> int:
        return self.module.config.chunk_length

    @property
    def executed(self) -> int:
        return self.module.config.executed

    @property
    def action_dim(self) -> int:
        return self.module.config.action_dim

    @property
    def feature_dim(self) -> int:
        return self.module.config.width

    @property
    def noise_shape(self) -> tuple[int, int]:
        return (self.chunk_length, self.action_dim)

    @property
    def prior_noise(self) -> torch.Tensor:
        return self.module.fixed_noise

    @property
    def noise_seed(self) -> int | None:
        return self.module.config.noise_seed

    @property
    def image_size(self) -> int:
        """The side of the images the policy was trained on (0: a state policy)."""
        return self.module.config.image_size

    @property
    def conditioning(self) -> Conditioning | None:
        """The observation layout of an instruction-conditioned policy (None: plain state)."""
        c = self.module.config
        return Conditioning(c.state_dim) if c.vocabulary else None

    def check_instruction(self, text: str) -> None:
        """Raises ValueError (one line, naming it and the limit) if the policy's text encoder
        cannot take ``text``; unknown words are fine (they become the unknown token)."""
        if self.module.tokenizer is None:
            raise ValueError("this policy reads no instruction (its vocabulary is empty)")
        self.module.tokenizer.encode(text)

    # ------------------------------------------------------------------------ queries
    def _inputs(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        obs = batch.get(self.observation_key).float()
        size = self.module.config.image_size
        if not size:
            return obs, None
        pix = batch.get(self.pixels_key, None)
        if pix is None:
            raise KeyError(
                f"this policy has an image encoder (image_size={size}) but the input has no "
                f"{self.pixels_key!r} entry: use an env with obs_mode='rgb'"
            )
        return obs, resize_pixels(pix, size)

    def _is_prior(self, noise: torch.Tensor | None) -> bool:
        return noise is not None and torch.equal(
            noise, self.prior_noise.expand(noise.shape[0], -1, -1)
        )

    def predict_action_chunk(
        self, batch: TensorDictBase, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        obs, pixels = self._inputs(batch)
        if self._is_prior(noise):
            return self.module.predict_action_chunk(obs, noise="fixed", pixels=pixels)
        return self.module.predict_action_chunk(
            obs, noise="random", pixels=pixels, initial_noise=noise
        )

    def predict_with_features(
        self, batch: TensorDictBase, noise: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Chunk and features in one pass: free from ``a0*``, one batched half-pass else."""
        obs, pixels = self._inputs(batch)
        mode: NoiseMode = "fixed" if noise is None or self._is_prior(noise) else "parallel"
        return self.module.predict_action_chunk(
            obs,
            noise=mode,
            pixels=pixels,
            return_features=True,
            initial_noise=None if mode == "fixed" else noise,
        )

    def llmd_features(
        self, batch: TensorDictBase, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        obs, pixels = self._inputs(batch)
        return self.module.last_layer_features(obs, pixels, noise=noise)

    def sample_chunks(
        self, batch: TensorDictBase, n: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        obs, pixels = self._inputs(batch)
        return self.module.sample_chunks(obs, n, pixels=pixels, generator=generator)

    def flow_loss(
        self,
        batch: TensorDictBase,
        chunks: torch.Tensor,
        t: torch.Tensor,
        noise: torch.Tensor,
    ) -> torch.Tensor:
        obs, pixels = self._inputs(batch)
        with torch.no_grad():
            return self.module.flow_loss(obs, chunks, t, noise, pixels)

    def eval(self) -> FlowPolicyAdapter:
        self.module.eval()
        return self


def as_chunked_policy(
    policy: FlowPolicy | ChunkedPolicy,
    observation_key: str = "observation",
    pixels_key: str = "pixels",
) -> ChunkedPolicy:
    """The protocol view of a policy: the project's :class:`FlowPolicy` is wrapped
    (reading ``observation_key`` and ``pixels_key``), any other is checked and returned."""
    if isinstance(policy, FlowPolicy):
        return FlowPolicyAdapter(policy, observation_key, pixels_key)
    return check_policy(policy)


class PolicyActor(TensorDictModuleBase):
    """Any chunked policy as a TorchRL actor: writes the chunk and (optionally) the LLMD
    features of every query.

    Args:
        policy: a :class:`~vlafail_rl.policies.interface.ChunkedPolicy` (or the project's
            :class:`FlowPolicy`, wrapped in :class:`FlowPolicyAdapter`).
        noise: ``"fixed"`` (start from ``a0*``: deterministic, and LLMD comes free),
            ``"parallel"`` (random start; the features from ``a0*`` in the same batched pass
            where the policy allows it) or ``"random"`` (random start; features separately).
        features: whether to write the LLMD features.
        action_key: where the chunk ``[*, H, D]`` goes.
        features_key: where the features ``[*, H, F]`` go (``"llmd_features"``).

    The actor reads the entries in ``policy.in_keys``. Keys it writes stay in the collector's
    process: inside ``ParallelEnv`` workers, transforms only see what the env itself writes
    (see :mod:`vlafail_rl.envs.maniskill`).

    Example:
        >>> from tensordict import TensorDict
        >>> from vlafail_rl.policies import FlowPolicyConfig, Normalizer
        >>> cfg = FlowPolicyConfig(obs_dim=6, action_dim=4, width=32, depth=1, heads=2)
        >>> pol = FlowPolicy(cfg, Normalizer.fit(torch.randn(9, 6), torch.rand(9, 4)))
        >>> td = PolicyActor(pol)(TensorDict({"observation": torch.randn(6)}, []))
        >>> td["action"].shape, td["llmd_features"].shape
        (torch.Size([16, 4]), torch.Size([16, 32]))
    """

    def __init__(
        self,
        policy: FlowPolicy | ChunkedPolicy,
        noise: NoiseMode = "fixed",
        features: bool = True,
        action_key: str = "action",
        features_key: str = "llmd_features",
    ) -> None:
        super().__init__()
        if noise not in ("fixed", "parallel", "random"):
            raise ValueError(f"noise must be 'fixed', 'parallel' or 'random', got {noise!r}")
        self.chunked = as_chunked_policy(policy)
        module = getattr(self.chunked, "module", self.chunked)
        if isinstance(module, torch.nn.Module):
            self.policy = module  # a submodule: collectors sync its weights to their workers
        self.noise = noise
        self.features = features
        self.action_key = action_key
        self.features_key = features_key
        self.in_keys = list(self.chunked.in_keys)
        self.out_keys = [action_key] + ([features_key] if features else [])

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from vlafail_rl.policies.interface import predict_with_features

        p = self.chunked
        first = tensordict.get(p.in_keys[0])
        lead = first.shape[: tensordict.batch_dims] if tensordict.batch_dims else first.shape[:-1]
        batch = policy_batch(p, tensordict)
        b = batch.batch_size[0]
        if self.noise == "fixed":
            noise = p.prior_noise.expand(b, *p.noise_shape)
        elif self.noise == "parallel":
            noise = torch.randn(b, *p.noise_shape)
        else:
            noise = None
        if self.features and self.noise != "random":
            chunk, feats = predict_with_features(p, batch, noise)
        else:
            chunk = p.predict_action_chunk(batch, noise)
            feats = p.llmd_features(batch) if self.features else None
        tensordict.set(self.action_key, chunk.reshape(*lead, *chunk.shape[1:]))
        if feats is not None:
            tensordict.set(self.features_key, feats.reshape(*lead, *feats.shape[1:]))
        return tensordict


FlowPolicyActor = PolicyActor
"""The first name of :class:`PolicyActor` (kept: scripts and notebooks use it)."""
