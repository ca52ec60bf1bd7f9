"""The policy as a TensorDict module for TorchRL envs and collectors.

:func:`resize_pixels` is the one image resize of the RGB path: demo recording stores camera
images at the dataset's ``image_size`` with it, and :class:`FlowPolicyActor` brings the env's
camera images to the policy's ``image_size`` with it, so training and run-time inputs match
bit for bit.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from vlafail_rl.policies.flow import ChunkedFlowPolicy, NoiseMode

__all__ = ["FlowPolicyActor", "resize_pixels"]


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


class FlowPolicyActor(TensorDictModuleBase):
    """Reads observations, writes the action chunk and (optionally) the LLMD features.

    Args:
        policy: the flow policy.
        noise: sampling noise mode (``"fixed"`` makes LLMD free; see :class:`ChunkedFlowPolicy`).
        features: whether to write the LLMD features.
        observation_key: input key of the state vector; pixels_key: input key of the camera
            images ``[*, S, S, 3]`` uint8, read (and declared in ``in_keys``) only when the
            policy has an image encoder (``config.image_size > 0``); images of another side
            are resized to ``image_size`` with :func:`resize_pixels`.
        action_key: where the chunk ``[*, H, D]`` goes.
        features_key: where the features ``[*, H, F]`` go (``"llmd_features"``).

    Keys the policy writes stay in the collector's process: inside ``ParallelEnv`` workers,
    transforms only see what the env itself writes (see :mod:`vlafail_rl.envs.maniskill`).

    Example:
        >>> from tensordict import TensorDict
        >>> from vlafail_rl.policies import FlowPolicyConfig, Normalizer
        >>> cfg = FlowPolicyConfig(obs_dim=6, action_dim=4, width=32, depth=1, heads=2)
        >>> pol = ChunkedFlowPolicy(cfg, Normalizer.fit(torch.randn(9, 6), torch.rand(9, 4)))
        >>> td = FlowPolicyActor(pol)(TensorDict({"observation": torch.randn(6)}, []))
        >>> td["action"].shape, td["llmd_features"].shape
        (torch.Size([16, 4]), torch.Size([16, 32]))
    """

    def __init__(
        self,
        policy: ChunkedFlowPolicy,
        noise: NoiseMode = "fixed",
        features: bool = True,
        observation_key: str = "observation",
        pixels_key: str = "pixels",
        action_key: str = "action",
        features_key: str = "llmd_features",
    ) -> None:
        super().__init__()
        self.policy = policy
        self.noise = noise
        self.features = features
        self.observation_key = observation_key
        self.pixels_key = pixels_key
        self.action_key = action_key
        self.features_key = features_key
        self.in_keys = [observation_key] + ([pixels_key] if policy.config.image_size else [])
        self.out_keys = [action_key] + ([features_key] if features else [])

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        batch = obs.shape[:-1]
        flat = obs.reshape(-1, obs.shape[-1]).float()
        pixels = None
        if self.policy.config.image_size:
            pix = tensordict.get(self.pixels_key, None)
            if pix is None:
                raise KeyError(
                    f"this policy has an image encoder (image_size={self.policy.config.image_size})"
                    f" but the input has no {self.pixels_key!r} entry: use an env with "
                    "obs_mode='rgb'"
                )
            pix = resize_pixels(pix, self.policy.config.image_size)
            pixels = pix.reshape(-1, *pix.shape[-3:])
        out = self.policy.predict_action_chunk(
            flat, noise=self.noise, pixels=pixels, return_features=self.features
        )
        chunk, feats = out if self.features else (out, None)
        tensordict.set(self.action_key, chunk.reshape(*batch, *chunk.shape[1:]))
        if feats is not None:
            tensordict.set(self.features_key, feats.reshape(*batch, *feats.shape[1:]))
        return tensordict
