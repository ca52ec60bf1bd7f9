"""Training samples from a demo dataset: (observation, next-H-actions chunk) windows."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDict

__all__ = ["ChunkWindows", "encode_images", "image_samples"]


def encode_images(
    encode: Callable[[torch.Tensor], torch.Tensor], pixels: torch.Tensor, block: int = 512
) -> torch.Tensor:
    """``encode`` applied to ``pixels`` ``[M, S, S, 3]``, ``block`` images at a time, without
    gradients, the results concatenated (a frozen encoder's tokens for every sample)."""
    if block < 1:
        raise ValueError(f"block must be >= 1, got {block}")
    with torch.no_grad():
        return torch.cat([encode(pixels[i : i + block]) for i in range(0, len(pixels), block)])


class ChunkWindows:
    """Every step of every demo as a training sample: ``obs[t]`` and ``action[t : t + H]``.

    Demos are padded to the horizon with stationary actions; windows running past the horizon
    repeat the last (stationary) action, so chunks near the end teach the policy to hold still.
    When the dataset holds camera images (``pixels`` ``[N, T, S, S, 3]`` uint8, from RGB demos),
    every sample also carries ``pixels[t]`` (kept uint8; the policy's encoder scales them),
    and, where the dataset records it, the manipulated object's position ``object_pos[t]``
    (a training-only target for the image encoder). After :meth:`cache_image_tokens`,
    samples carry the (frozen) encoder's ``image_tokens[t]`` instead of the images.

    Args:
        data: a demo dataset (batch ``[N]``; ``obs`` ``[N, T, O]``, ``action`` ``[N, T, D]``,
            optionally ``pixels``).
        chunk_length: H.

    Example:
        >>> data = TensorDict({"obs": torch.randn(2, 5, 3), "action": torch.randn(2, 5, 4)}, [2])
        >>> w = ChunkWindows(data, chunk_length=3)
        >>> len(w), w.obs.shape, w.chunks.shape
        (10, torch.Size([10, 3]), torch.Size([10, 3, 4]))
    """

    def __init__(self, data: TensorDict, chunk_length: int) -> None:
        obs = torch.as_tensor(data["obs"]).float()
        act = torch.as_tensor(data["action"]).float()
        if obs.ndim != 3 or act.ndim != 3 or obs.shape[:2] != act.shape[:2]:
            raise ValueError(
                f"expected obs [N, T, O] and action [N, T, D], got {tuple(obs.shape)} and "
                f"{tuple(act.shape)}"
            )
        n, t, d = act.shape
        pad = act[:, -1:].expand(n, chunk_length - 1, d)
        padded = torch.cat([act, pad], dim=1)  # [N, T + H - 1, D]
        chunks = padded.unfold(1, chunk_length, 1).permute(0, 1, 3, 2)  # [N, T, H, D]
        self.obs = obs.reshape(n * t, -1)
        self.chunks = chunks.reshape(n * t, chunk_length, d).contiguous()
        self.pixels: torch.Tensor | None = None
        if "pixels" in data.keys():
            pix = torch.as_tensor(data["pixels"])
            if (
                pix.ndim != 5
                or pix.shape[:2] != (n, t)
                or pix.shape[-1] != 3
                or pix.dtype != torch.uint8
            ):
                raise ValueError(
                    f"expected pixels [N, T, S, S, 3] uint8 with N, T = {n}, {t}, got "
                    f"{tuple(pix.shape)} {pix.dtype}"
                )
            self.pixels = pix.reshape(n * t, *pix.shape[2:])
        self.object_pos: torch.Tensor | None = None
        if "object_pos" in data.keys():
            pos = torch.as_tensor(data["object_pos"]).float()
            if pos.shape != (n, t, 3):
                raise ValueError(
                    f"expected object_pos [N, T, 3] with N, T = {n}, {t}, got {tuple(pos.shape)}"
                )
            self.object_pos = pos.reshape(n * t, 3)
        self.image_tokens: torch.Tensor | None = None
        self.frames_per_demo = t

    def cache_image_tokens(
        self, encode: Callable[[torch.Tensor], torch.Tensor], block: int = 512
    ) -> None:
        """Encodes every sample's image once, ``block`` images at a time, without gradients;
        from then on :meth:`batch` yields ``image_tokens`` in place of ``pixels``.

        For training with a frozen image encoder: the tokens are what the encoder would give
        for each batch, computed once instead of at every step.
        """
        if self.pixels is None:
            raise ValueError("these windows hold no images to encode")
        self.image_tokens = encode_images(encode, self.pixels, block)

    def first_frames(self) -> torch.Tensor:
        """The sample index of every demo's first frame (where the arm is at rest)."""
        return torch.arange(0, len(self), self.frames_per_demo)

    @property
    def image_size(self) -> int:
        """Side of the images (0 without pixels)."""
        return 0 if self.pixels is None else int(self.pixels.shape[-2])

    def __len__(self) -> int:
        return self.obs.shape[0]

    def batch(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"obs": self.obs[index], "action": self.chunks[index], **image_samples(self, index)}


def image_samples(windows: Any, index: torch.Tensor) -> dict[str, torch.Tensor]:
    """The image part of samples ``index`` of windows with ``pixels``, ``image_tokens`` and
    ``object_pos`` attributes (each None where absent): the cached tokens in place of the
    images once there are any, and the object positions (empty for state windows)."""
    out = {}
    if windows.image_tokens is not None:
        out["image_tokens"] = windows.image_tokens[index]
    elif windows.pixels is not None:
        out["pixels"] = windows.pixels[index]
    if windows.object_pos is not None:
        out["object_pos"] = windows.object_pos[index]
    return out
