"""The photometric sensor corruptions of the OOD suites, as TorchRL transforms on ``pixels``.

A suite's ``pixel_noise_std``, ``blur_sigma`` and ``jpeg_quality`` corrupt the camera images
after the simulator renders them, as a worse camera would; the scene, the physics and the
state observation are untouched (so their family, ``photometric``, is image-only).
:func:`~vlafail_rl.envs.perturbations.suite_transforms` appends them, in the order a camera
applies them (optics, sensor, encoder):

- :class:`PixelBlur`: a Gaussian blur (separable kernel, reflected borders);
- :class:`PixelNoise`: Gaussian noise on the uint8 pixels, rounded and clipped to 0..255;
- :class:`JpegCompression`: a JPEG encode and decode at a given quality (Pillow).

Each transforms the ``pixels`` entry at reset and after every step and keeps its shape and
dtype (uint8, ``[*, H, W, 3]``), so the observation spec is unchanged. Blur and JPEG are
deterministic functions of the image; the pixel noise draws from a generator kept on the
transform and reseeded at every reset from the episode's seed (as
:class:`~vlafail_rl.envs.perturbations.ObservationNoise` does, with its own salt,
:data:`~vlafail_rl._seeds.PIXEL_NOISE_SALT`), so the same episode gets the same images
wherever it runs.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.envs import Transform

from vlafail_rl._seeds import PIXEL_NOISE_SALT
from vlafail_rl.envs._noise import _NoiseStream
from vlafail_rl.envs.registry import check_jpeg_quality

__all__ = ["JpegCompression", "PixelBlur", "PixelNoise", "gaussian_kernel"]


def gaussian_kernel(sigma: float) -> torch.Tensor:
    """The normalised 1-D Gaussian kernel of standard deviation ``sigma`` pixels, radius
    ``ceil(3 sigma)`` (float32, odd length, sums to 1)."""
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma!r}")
    radius = max(1, math.ceil(3 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    return kernel / kernel.sum()


def _to_uint8(image: torch.Tensor) -> torch.Tensor:
    return image.round().clamp_(0, 255).to(torch.uint8)


class _PixelTransform(Transform):
    """Common part: transforms the image entries at reset and after every step, keeping the
    spec (shape, dtype and bounds) as it is."""

    def __init__(self, in_keys: Sequence[NestedKey] | None) -> None:
        keys = list(in_keys or ["pixels"])
        super().__init__(in_keys=keys, out_keys=keys)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return observation_spec


class PixelBlur(_PixelTransform):
    """Blurs the camera images with a Gaussian of ``sigma`` pixels.

    A separable kernel (:func:`gaussian_kernel`) convolved along the rows, then the columns,
    of every channel, with reflected borders; the result is rounded back to uint8.

    Args:
        sigma: the blur's standard deviation in pixels (> 0).
        in_keys: the image entries (``[*, H, W, C]`` uint8; default ``["pixels"]``).

    Example:
        >>> img = torch.zeros(1, 8, 8, 3, dtype=torch.uint8)
        >>> img[0, 4, 4] = 255
        >>> out = PixelBlur(1.0)._apply_transform(img)
        >>> out.dtype, tuple(out.shape), int(out[0, 4, 4, 0]) < 255 < int(out.sum())
        (torch.uint8, (1, 8, 8, 3), True)
    """

    def __init__(self, sigma: float, in_keys: Sequence[NestedKey] | None = None) -> None:
        if not sigma > 0:
            raise ValueError(f"blur sigma must be > 0 (pixels), got {sigma!r}")
        super().__init__(in_keys)
        self.sigma = float(sigma)
        self.kernel = gaussian_kernel(self.sigma)

    def _apply_transform(self, pixels: torch.Tensor) -> torch.Tensor:
        *batch, h, w, c = pixels.shape
        x = pixels.reshape(-1, h, w, c).permute(0, 3, 1, 2).float().reshape(-1, 1, h, w)
        k = self.kernel.to(x.device)
        r = (len(k) - 1) // 2
        if r >= min(h, w):
            raise ValueError(
                f"blur sigma {self.sigma} needs images larger than {r} pixels, got {h} x {w}"
            )
        x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="reflect"), k.view(1, 1, 1, -1))
        x = F.conv2d(F.pad(x, (0, 0, r, r), mode="reflect"), k.view(1, 1, -1, 1))
        out = x.reshape(-1, c, h, w).permute(0, 2, 3, 1).reshape(*batch, h, w, c)
        return _to_uint8(out)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(sigma={self.sigma}, keys={self.in_keys})"


class PixelNoise(_NoiseStream, _PixelTransform):
    """Adds Gaussian noise to the camera images, at reset and at every step.

    One draw of the image's shape per entry, at the reset and after each step, from a
    generator that lives on the transform and is reseeded at every reset from
    ``episode_seed ^ seed_xor`` of the first env reset; the noisy pixels are rounded and
    clipped to 0..255 (uint8).

    Args:
        std: standard deviation in uint8 units (0 leaves the images as they are).
        in_keys: the image entries (default ``["pixels"]``).
        seed_key: the entry holding the episode seed at reset (``"episode_seed"``).
        seed_xor: XOR-ed with the episode seed to seed the generator
            (:data:`~vlafail_rl._seeds.PIXEL_NOISE_SALT`).
    """

    def __init__(
        self,
        std: float,
        in_keys: Sequence[NestedKey] | None = None,
        seed_key: NestedKey = "episode_seed",
        seed_xor: int = PIXEL_NOISE_SALT,
    ) -> None:
        if not float(std) >= 0:
            raise ValueError(f"pixel noise std must be >= 0 (uint8 units), got {std!r}")
        _PixelTransform.__init__(self, in_keys)
        self._init_noise(std, seed_key, seed_xor)

    def _apply_transform(self, pixels: torch.Tensor) -> torch.Tensor:
        if self.std == 0:
            return pixels
        noise = self._randn(pixels.shape, pixels.device)
        return _to_uint8(pixels.float() + self.std * noise)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        self._reseed(tensordict, tensordict_reset)
        return self._call(tensordict_reset)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(std={self.std}, keys={self.in_keys})"


class JpegCompression(_PixelTransform):
    """Encodes every camera image as a JPEG of ``quality`` and decodes it again (Pillow,
    4:2:0 chroma subsampling, its default), as a compressing camera link would.

    Args:
        quality: the JPEG quality, an int in 1..100 (low: blocky, colour-bled images).
        in_keys: the image entries (``[*, H, W, 3]`` uint8; default ``["pixels"]``).

    Example:
        >>> img = torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8)
        >>> out = JpegCompression(15)._apply_transform(img)
        >>> out.dtype, tuple(out.shape), bool((out != img).any())
        (torch.uint8, (2, 16, 16, 3), True)
    """

    def __init__(self, quality: int, in_keys: Sequence[NestedKey] | None = None) -> None:
        check_jpeg_quality(quality)
        super().__init__(in_keys)
        self.quality = int(quality)

    def _apply_transform(self, pixels: torch.Tensor) -> torch.Tensor:
        from PIL import Image

        *batch, h, w, c = pixels.shape
        if c != 3 or pixels.dtype != torch.uint8:
            raise ValueError(
                f"JpegCompression takes uint8 RGB images [*, H, W, 3], got {pixels.dtype} "
                f"{tuple(pixels.shape)}"
            )
        images = pixels.detach().cpu().reshape(-1, h, w, c).numpy()
        out = np.empty_like(images)
        for i, image in enumerate(images):
            buffer = io.BytesIO()
            Image.fromarray(image).save(buffer, format="JPEG", quality=self.quality)
            buffer.seek(0)
            out[i] = np.asarray(Image.open(buffer).convert("RGB"))
        return torch.from_numpy(out).reshape(*batch, h, w, c).to(pixels.device)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(quality={self.quality}, keys={self.in_keys})"
