"""The LLMD fitting pass: one gradient-free sweep over every sample of the finetuning data."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import torch
from tqdm.auto import tqdm

from vlafail_rl._io import check_output_file
from vlafail_rl.data.demos import load_dataset
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.policies import ChunkedFlowPolicy, load_policy
from vlafail_rl.policies.module import resize_pixels

__all__ = ["fit_llmd", "fit_llmd_from_files"]

logger = logging.getLogger(__name__)


def _feature_batches(
    policy: ChunkedFlowPolicy,
    obs: torch.Tensor,
    pixels: torch.Tensor | None,
    batch_size: int,
    progress: bool,
) -> Iterator[torch.Tensor]:
    n = obs.shape[0]
    size = policy.config.image_size
    for start in tqdm(range(0, n, batch_size), desc="fit LLMD", unit="batch", disable=not progress):
        stop = start + batch_size
        pix = None if pixels is None or not size else resize_pixels(pixels[start:stop], size)
        yield policy.last_layer_features(obs[start:stop].float(), pix)


def fit_llmd(
    policy: ChunkedFlowPolicy,
    obs: torch.Tensor,
    fingerprint: str,
    lam: float = 1e-6,
    token_wise: bool = True,
    batch_size: int = 512,
    progress: bool = False,
    pixels: torch.Tensor | None = None,
) -> LLMDStatistics:
    """Streams ``f*(o)`` of every observation ``[M, O]`` into LLMD statistics.

    An RGB policy (``config.image_size > 0``) also needs the camera images ``[M, S, S, 3]``
    uint8 of those observations (resized to its ``image_size`` batch by batch).

    Raises:
        ValueError: if an RGB policy gets no pixels, or pixels do not match ``obs``.
    """
    if policy.config.image_size:
        if pixels is None:
            raise ValueError(
                f"this policy has an image encoder (image_size={policy.config.image_size}): "
                "pass the pixels of the observations (an RGB demo dataset)"
            )
        if pixels.shape[0] != obs.shape[0]:
            raise ValueError(
                f"pixels hold {pixels.shape[0]} images for {obs.shape[0]} observations"
            )
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    policy.eval()
    return LLMDStatistics.fit(
        _feature_batches(policy, obs, pixels, batch_size, progress),
        lam=lam,
        token_wise=token_wise,
        noise_seed=policy.config.noise_seed,
        checkpoint_fingerprint=fingerprint,
    )


def fit_llmd_from_files(
    ckpt: str | Path,
    data: str | Path,
    out: str | Path | None = None,
    lam: float = 1e-6,
    token_wise: bool = True,
    batch_size: int = 512,
    progress: bool = True,
) -> Path:
    """``vlafail fit-llmd``: fits on every step of every demo and saves next to the checkpoint.

    RGB policies read the dataset's ``pixels`` too (an RGB demo dataset is required).
    """
    name = "llmd_stats.safetensors" if token_wise else "llmd_stats_global.safetensors"
    path = check_output_file(Path(out) if out is not None else Path(ckpt) / name, "--out")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    policy, meta = load_policy(ckpt)
    dataset, doc = load_dataset(data)
    obs = torch.as_tensor(dataset["obs"]).reshape(-1, dataset["obs"].shape[-1])
    pixels = None
    if policy.config.image_size:
        if "pixels" not in dataset.keys():
            raise ValueError(
                f"{ckpt} is an RGB policy (image_size={policy.config.image_size}) but {data} "
                f"holds {doc.get('obs_mode', 'state')!r} demos without pixels"
            )
        pix = torch.as_tensor(dataset["pixels"])
        pixels = pix.reshape(-1, *pix.shape[2:])
    stats = fit_llmd(
        policy, obs, meta["fingerprint"], lam, token_wise, batch_size, progress, pixels=pixels
    )
    stats.save(path)
    logger.info("LLMD statistics over %d samples saved to %s", stats.num_samples, path)
    return path
