"""The LLMD fitting pass: one gradient-free sweep over every sample of the finetuning data."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import torch
from tensordict import TensorDict

from vlafail_rl._io import check_output_file, check_writable
from vlafail_rl._progress import progress as progress_bar
from vlafail_rl.data.demos import load_dataset
from vlafail_rl.detectors import LLMDStatistics
from vlafail_rl.policies import (
    ChunkedPolicy,
    FlowPolicy,
    as_chunked_policy,
    load_chunked_policy,
    noise_from_seed,
    obs_mode_of,
)

__all__ = ["fit_llmd", "fit_llmd_from_files"]

logger = logging.getLogger(__name__)


def _feature_batches(
    policy: ChunkedPolicy,
    inputs: dict[str, torch.Tensor],
    noise: torch.Tensor | None,
    batch_size: int,
    progress: bool,
) -> Iterator[torch.Tensor]:
    n = next(iter(inputs.values())).shape[0]
    for start in progress_bar(
        range(0, n, batch_size), desc="fit LLMD", unit="batch", enabled=progress
    ):
        stop = min(start + batch_size, n)
        batch = TensorDict({k: v[start:stop] for k, v in inputs.items()}, batch_size=[stop - start])
        # the protocol's noise is per query, [B, H, D_noise] (a LeRobot policy refuses [H, D])
        given = None if noise is None else noise.expand(stop - start, *noise.shape)
        with torch.no_grad():
            yield policy.llmd_features(batch, given)


def fit_llmd(
    policy: ChunkedPolicy | FlowPolicy,
    obs: torch.Tensor,
    fingerprint: str,
    lam: float = 1e-6,
    token_wise: bool = True,
    batch_size: int = 512,
    progress: bool = False,
    pixels: torch.Tensor | None = None,
    noise_seed: int | None = None,
) -> LLMDStatistics:
    """Streams ``f*(o)`` of every observation ``[M, O]`` into LLMD statistics.

    Any :class:`~vlafail_rl.policies.ChunkedPolicy` works; an image policy (one that reads
    ``"pixels"``) also needs the camera images ``[M, S, S, 3]`` uint8 of those observations.
    ``noise_seed`` fits under the prior noise drawn from that seed
    (:func:`~vlafail_rl.policies.noise_from_seed`) instead of the policy's own ``a0*``; the
    statistics record which.

    Raises:
        ValueError: if an image policy gets no pixels, or pixels do not match ``obs``.
    """
    policy = as_chunked_policy(policy)
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    inputs = {"observation": obs.float()}
    if "pixels" in policy.in_keys:
        if pixels is None:
            raise ValueError(
                "this policy reads camera images: pass the pixels of the observations (an RGB "
                "demo dataset)"
            )
        if pixels.shape[0] != obs.shape[0]:
            raise ValueError(
                f"pixels hold {pixels.shape[0]} images for {obs.shape[0]} observations"
            )
        inputs["pixels"] = pixels
    noise = None
    if noise_seed is not None and noise_seed != policy.noise_seed:
        noise = noise_from_seed(policy, noise_seed)
    recorded = policy.noise_seed if noise_seed is None else noise_seed
    if hasattr(policy, "eval"):
        policy.eval()
    return LLMDStatistics.fit(
        _feature_batches(policy, inputs, noise, batch_size, progress),
        lam=lam,
        token_wise=token_wise,
        noise_seed=recorded,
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
    check_writable(path.parent, "the folder of --out")  # before the fit, not after it
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    policy, meta = load_chunked_policy(ckpt)
    dataset, doc = load_dataset(data)
    obs = torch.as_tensor(dataset["obs"]).reshape(-1, dataset["obs"].shape[-1])
    pixels = None
    need, have = obs_mode_of(policy), doc.get("obs_mode", "state")
    if need != "state" and have not in (need, "state"):
        raise ValueError(
            f"{ckpt} is a {need!r} policy but {data} holds {have!r} demos, whose state vector "
            f"is another one: fit on {need!r} demos (vlafail demos --obs-mode {need})"
        )
    if "pixels" in policy.in_keys:
        if "pixels" not in dataset.keys():
            raise ValueError(
                f"{ckpt} is an image policy but {data} holds "
                f"{doc.get('obs_mode', 'state')!r} demos without pixels"
            )
        pix = torch.as_tensor(dataset["pixels"])
        pixels = pix.reshape(-1, *pix.shape[2:])
    stats = fit_llmd(
        policy, obs, meta["fingerprint"], lam, token_wise, batch_size, progress, pixels=pixels
    )
    stats.save(path)
    logger.info("LLMD statistics over %d samples saved to %s", stats.num_samples, path)
    return path
