"""LLMD: token-wise last-layer Mahalanobis distance.

The action expert's last-layer features ``f*(o)`` in ``R^{H x F}`` (the input of the final
linear layer, at flow time 0 from one fixed prior noise sample ``a0*``) are compared with
statistics fitted in one gradient-free pass over the finetuning data:

- token-wise mean ``mu_s`` and biased covariance ``Sigma_s`` (divide by ``|D|``) per token
  position ``s``, accumulated in float64 with Chan et al.'s parallel update, so memory is
  O(H F^2) whatever the dataset size;
- ``Sigma_s^lambda = Sigma_s + lambda I`` (``lambda = 1e-6`` by default);
- score ``max_s (f*_s - mu_s)^T (Sigma_s^lambda)^{-1} (f*_s - mu_s)`` (squared distance).

The global variant (an ablation) pools one mean and covariance over every token of every
sample; its score is still the maximum over tokens.

Scoring uses the Cholesky factor ``Sigma^lambda = L L^T`` (computed once at fit or load
time): a batched triangular solve ``z = L^{-1} (f - mu)`` per token and ``||z||^2``. The
alternative ``method="whiten"`` multiplies by a precomputed ``L^{-1}`` instead; the tests show
both agree to 1e-9 relative on covariances with condition number 1e8, and the benchmark shows
the solve is the faster of the two on CPU (half the flops of a full matrix product).
Definitions: ``docs/method.md``.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from vlafail_rl._validation import check_finite_tensor

__all__ = ["LLMDAccumulator", "LLMDStatistics"]

logger = logging.getLogger(__name__)

_FORMAT = "vlafail-llmd-stats"
_FORMAT_VERSION = "1"


def _check_features(features: torch.Tensor, name: str = "features") -> None:
    if not isinstance(features, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor [B, H, F], got {type(features).__name__}")
    if features.ndim != 3:
        raise ValueError(
            f"{name} must have shape [B, H, F] (batch, tokens, feature dim), got "
            f"{tuple(features.shape)}"
        )
    if not features.is_floating_point():
        raise ValueError(f"{name} must be floating point, got dtype {features.dtype}")
    check_finite_tensor(features, name)


class LLMDAccumulator:
    """Streaming float64 accumulator of token-wise means and scatter matrices.

    Feed batches with :meth:`update`; memory is ``H * F^2`` doubles whatever the number of
    samples. :meth:`finalize` turns the sums into :class:`LLMDStatistics`.

    Args:
        token_wise: one mean and covariance per token position (True) or pooled (False).

    Example:
        >>> acc = LLMDAccumulator()
        >>> acc.update(torch.randn(32, 4, 8))
        >>> acc.update(torch.randn(16, 4, 8))
        >>> acc.count, acc.finalize().mean.shape
        (48, torch.Size([4, 8]))
    """

    def __init__(self, token_wise: bool = True) -> None:
        self.token_wise = token_wise
        self.count = 0
        self.num_tokens: int | None = None
        self._mean: torch.Tensor | None = None  # [G, F], G = H (token-wise) or 1
        self._m2: torch.Tensor | None = None  # [G, F, F]

    def update(self, features: torch.Tensor) -> None:
        """Adds a batch of features ``[B, H, F]`` (any float dtype and device)."""
        _check_features(features)
        b, h, f = features.shape
        if b == 0:
            return
        if self.num_tokens is None:
            self.num_tokens = h
        elif (h, f) != (self.num_tokens, self._mean.shape[-1]):
            raise ValueError(
                f"features have shape [*, {h}, {f}] but earlier batches had "
                f"[*, {self.num_tokens}, {self._mean.shape[-1]}]"
            )
        # One float64 copy, centred in place; the scatter is added into the running buffer in
        # place (baddbmm), so a batch allocates nothing of size F^2.
        centred = features.to(torch.float64, copy=True)
        centred = centred.transpose(0, 1) if self.token_wise else centred.reshape(1, b * h, f)
        n_b = centred.shape[1]
        mean_b = centred.mean(dim=1)  # [G, F]
        centred.sub_(mean_b.unsqueeze(1))
        if self._mean is None:
            self._mean = mean_b
            self._m2 = torch.bmm(centred.transpose(1, 2), centred)  # [G, F, F]
            self.count = n_b
            return
        n_a = self.count
        n = n_a + n_b
        delta = mean_b - self._mean
        self._m2.baddbmm_(centred.transpose(1, 2), centred)
        self._m2.baddbmm_(delta.unsqueeze(2), delta.unsqueeze(1), alpha=n_a * n_b / n)
        self._mean.add_(delta, alpha=n_b / n)
        self.count = n

    def finalize(
        self,
        lam: float = 1e-6,
        noise_seed: int | None = None,
        checkpoint_fingerprint: str = "",
    ) -> LLMDStatistics:
        """Biased covariance ``M2 / n`` of everything seen so far, as statistics."""
        if self._mean is None or self.count == 0:
            raise ValueError("no feature was accumulated: the fitting data is empty")
        num_samples = self.count if self.token_wise else self.count // self.num_tokens
        return LLMDStatistics(
            mean=self._mean.clone(),
            covariance=self._m2 / self.count,
            lam=lam,
            token_wise=self.token_wise,
            num_tokens=self.num_tokens,
            num_samples=num_samples,
            noise_seed=noise_seed,
            checkpoint_fingerprint=checkpoint_fingerprint,
        )


@dataclass
class LLMDStatistics:
    """Fitted LLMD statistics and the scorer built on them.

    Attributes:
        mean: ``[G, F]`` float64 means, ``G = H`` (token-wise) or 1 (global).
        covariance: ``[G, F, F]`` float64 biased covariances, without the ridge.
        lam: the ridge ``lambda`` added to the covariance diagonal.
        token_wise: whether statistics are per token position.
        num_tokens: H, the number of feature tokens the statistics were fitted on.
        num_samples: ``|D|``, the number of fitted samples.
        noise_seed: seed of the fixed prior noise ``a0*`` the features were computed with.
        checkpoint_fingerprint: fingerprint of the policy checkpoint the features came from.

    Example:
        >>> feats = [torch.randn(64, 4, 8) for _ in range(3)]
        >>> stats = LLMDStatistics.fit(feats)
        >>> stats.score(torch.randn(5, 4, 8)).shape
        torch.Size([5])
    """

    mean: torch.Tensor
    covariance: torch.Tensor
    lam: float = 1e-6
    token_wise: bool = True
    num_tokens: int = 0
    num_samples: int = 0
    noise_seed: int | None = None
    checkpoint_fingerprint: str = ""
    _whitening: torch.Tensor = field(init=False, repr=False)
    _cholesky: torch.Tensor = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.lam >= 0 or self.lam != self.lam:
            raise ValueError(f"lam must be a non-negative number, got {self.lam!r}")
        if self.mean.ndim != 2 or self.covariance.shape != (*self.mean.shape, self.mean.shape[1]):
            raise ValueError(
                f"mean [G, F] and covariance [G, F, F] disagree: {tuple(self.mean.shape)} vs "
                f"{tuple(self.covariance.shape)}"
            )
        if self.token_wise and self.num_tokens and self.mean.shape[0] != self.num_tokens:
            raise ValueError(
                f"token-wise statistics need one mean per token: {self.mean.shape[0]} means "
                f"for {self.num_tokens} tokens"
            )
        if not self.token_wise and self.mean.shape[0] != 1:
            raise ValueError(f"global statistics need one mean, got {self.mean.shape[0]}")
        self.mean = self.mean.to(torch.float64)
        self.covariance = self.covariance.to(torch.float64)
        check_finite_tensor(self.mean, "the LLMD mean")
        check_finite_tensor(self.covariance, "the LLMD covariance")
        f = self.feature_dim
        regularised = self.covariance + self.lam * torch.eye(f, dtype=torch.float64)
        chol, info = torch.linalg.cholesky_ex(regularised)
        if bool((info != 0).any()):
            bad = torch.nonzero(info).flatten().tolist()
            raise ValueError(
                f"the regularised covariance is not positive definite (groups {bad[:5]}); "
                f"increase lam (now {self.lam:g}) or fit on more samples"
            )
        self._cholesky = chol
        eye = torch.eye(f, dtype=torch.float64).expand_as(chol)
        self._whitening = torch.linalg.solve_triangular(chol, eye, upper=False)

    # ----------------------------------------------------------------------------- fitting
    @classmethod
    def fit(
        cls,
        features: Iterable[torch.Tensor],
        lam: float = 1e-6,
        token_wise: bool = True,
        noise_seed: int | None = None,
        checkpoint_fingerprint: str = "",
    ) -> LLMDStatistics:
        """Fits statistics in one streaming pass over batches ``[B, H, F]``.

        Args:
            features: an iterable of feature batches, consumed once and never concatenated.
            lam: ridge added to each covariance diagonal.
            token_wise: per-token statistics (the paper's LLMD) or one pooled set (ablation).
            noise_seed: the seed of ``a0*``, recorded with the statistics.
            checkpoint_fingerprint: the policy checkpoint's fingerprint, recorded likewise.
        """
        acc = LLMDAccumulator(token_wise=token_wise)
        for batch in features:
            acc.update(batch)
        return acc.finalize(lam, noise_seed, checkpoint_fingerprint)

    # ----------------------------------------------------------------------------- scoring
    @property
    def feature_dim(self) -> int:
        return int(self.mean.shape[1])

    def check_features(self, features: torch.Tensor) -> None:
        """Raises a ValueError unless ``features`` is a finite ``[B, H, F]`` batch for these."""
        _check_features(features)
        _, h, f = features.shape
        expected_h = self.num_tokens or h
        if f != self.feature_dim or h != expected_h:
            raise ValueError(
                f"features have shape [B, {h}, {f}] but the statistics were fitted on "
                f"[B, {expected_h}, {self.feature_dim}]"
            )

    def token_distances(
        self, features: torch.Tensor, method: Literal["solve", "whiten"] = "solve"
    ) -> torch.Tensor:
        """Squared Mahalanobis distance of every token, ``[B, H, F]`` -> ``[B, H]`` (float64)."""
        self.check_features(features)
        b, h, f = features.shape
        dev = features.device
        mean = self.mean.to(dev)
        x = features.to(torch.float64).transpose(0, 1)  # [H, B, F]
        if not self.token_wise:
            x = x.reshape(1, b * h, f)
        centred = (x - mean.unsqueeze(1)).transpose(1, 2)  # [G, F, N]
        if method == "whiten":
            z = torch.bmm(self._whitening.to(dev), centred)
        elif method == "solve":
            z = torch.linalg.solve_triangular(self._cholesky.to(dev), centred, upper=False)
        else:
            raise ValueError(f"method must be 'whiten' or 'solve', got {method!r}")
        dist = z.square().sum(dim=1)  # [G, N]
        return dist.reshape(h, b).transpose(0, 1) if not self.token_wise else dist.transpose(0, 1)

    def score(
        self, features: torch.Tensor, method: Literal["solve", "whiten"] = "solve"
    ) -> torch.Tensor:
        """LLMD score per sample: the maximum token distance, ``[B, H, F]`` -> ``[B]`` (float64)."""
        return self.token_distances(features, method).amax(dim=1)

    # ------------------------------------------------------------------------ persistence
    def metadata(self) -> dict[str, str]:
        """The string metadata saved with the tensors."""
        from vlafail_rl import __version__

        return {
            "format": _FORMAT,
            "format_version": _FORMAT_VERSION,
            "library_version": __version__,
            "lam": repr(float(self.lam)),
            "token_wise": json.dumps(self.token_wise),
            "num_tokens": str(self.num_tokens),
            "num_samples": str(self.num_samples),
            "noise_seed": json.dumps(self.noise_seed),
            "checkpoint_fingerprint": self.checkpoint_fingerprint,
        }

    def digest(self) -> str:
        """A content digest (16 hex digits) of the statistics and what they were fitted for.

        Thresholds calibrated on scores of these statistics record it, so that they are not
        used with other statistics. Independent of the file and of the library version.
        """
        h = hashlib.sha256()
        for t in (self.mean, self.covariance):
            h.update(t.contiguous().numpy().tobytes())
        meta = {k: v for k, v in self.metadata().items() if k != "library_version"}
        h.update(json.dumps(meta, sort_keys=True).encode())
        return h.hexdigest()[:16]

    def save(self, path: str | Path) -> Path:
        """Writes a safetensors file (tensors plus string metadata; loading runs no code)."""
        from vlafail_rl._io import atomic_write

        tensors = {"mean": self.mean.contiguous(), "covariance": self.covariance.contiguous()}
        # atomic: an interrupted save never leaves a half-written file or a temporary behind
        atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=self.metadata()))
        logger.info("saved LLMD statistics (%d samples) to %s", self.num_samples, path)
        return path

    @classmethod
    def load(
        cls,
        path: str | Path,
        expected_fingerprint: str | None = None,
        expected_shape: tuple[int, int] | None = None,
        expected_noise_seed: int | None = None,
    ) -> LLMDStatistics:
        """Loads statistics saved by :meth:`save`, checking they fit the caller's policy.

        Args:
            path: the safetensors file.
            expected_fingerprint: if given, the policy checkpoint fingerprint they must carry.
            expected_shape: if given, ``(H, F)`` of the caller's features.
            expected_noise_seed: if given, the ``a0*`` seed they must have been fitted with.

        Raises:
            FileNotFoundError: if the file does not exist.
            ValueError: if the file is not LLMD statistics, is corrupt, or does not match.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no LLMD statistics file at {path}")
        try:
            tensors = load_file(str(path))
            from safetensors import safe_open

            with safe_open(str(path), framework="pt") as fh:
                meta = fh.metadata() or {}
        except (SafetensorError, OSError, ValueError) as err:
            raise ValueError(f"{path} is not a readable safetensors file: {err}") from None
        if meta.get("format") != _FORMAT:
            raise ValueError(
                f"{path} is not an LLMD statistics file (format={meta.get('format')!r})"
            )
        if meta.get("format_version") != _FORMAT_VERSION:
            raise ValueError(
                f"{path} has format version {meta.get('format_version')!r}; this library reads "
                f"version {_FORMAT_VERSION}"
            )
        missing = {"mean", "covariance"} - tensors.keys()
        if missing:
            raise ValueError(f"{path} lacks the tensors {sorted(missing)}")
        try:
            stats = cls(
                mean=tensors["mean"],
                covariance=tensors["covariance"],
                lam=float(meta["lam"]),
                token_wise=bool(json.loads(meta["token_wise"])),
                num_tokens=int(meta["num_tokens"]),
                num_samples=int(meta["num_samples"]),
                noise_seed=json.loads(meta["noise_seed"]),
                checkpoint_fingerprint=meta.get("checkpoint_fingerprint", ""),
            )
        except (KeyError, TypeError, ValueError) as err:  # incl. JSON, NaN and Cholesky errors
            raise ValueError(f"LLMD statistics {path} are invalid: {err}") from None
        stats.check_compatible(expected_fingerprint, expected_shape, expected_noise_seed, path)
        return stats

    def check_compatible(
        self,
        fingerprint: str | None = None,
        shape: tuple[int, int] | None = None,
        noise_seed: int | None = None,
        source: str | Path = "the statistics",
    ) -> None:
        """Raises a ValueError naming the mismatch if these stats do not fit a policy."""
        if fingerprint is not None and fingerprint != self.checkpoint_fingerprint:
            raise ValueError(
                f"{source} were fitted for checkpoint {self.checkpoint_fingerprint!r}, not "
                f"{fingerprint!r}: refit them with `vlafail fit-llmd` for this checkpoint"
            )
        if shape is not None and tuple(shape) != (self.num_tokens, self.feature_dim):
            raise ValueError(
                f"{source} have feature shape (H, F) = {(self.num_tokens, self.feature_dim)}, "
                f"but the policy produces {tuple(shape)}"
            )
        if noise_seed is not None and noise_seed != self.noise_seed:
            raise ValueError(
                f"{source} were fitted with prior-noise seed {self.noise_seed!r}, "
                f"not {noise_seed!r}"
            )
