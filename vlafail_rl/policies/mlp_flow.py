"""MLPFlowPolicy: a second chunked flow-matching policy, built apart from FlowPolicy.

It exists to show that vlafail needs nothing of a policy but the
:class:`~vlafail_rl.policies.interface.ChunkedPolicy` protocol: it shares no class with
:class:`~vlafail_rl.policies.FlowPolicy`, has its own checkpoint format
(``"vlafail-mlp-flow"``), its own normalisation statistics and its own fingerprint, follows
another flow-time convention, and provides its LLMD features through a
:class:`~vlafail_rl.policies.tap.FeatureTap` on its final projection instead of a method of
the network.

The network (:class:`MLPFlowNet`) sees the whole noisy chunk at once:

1. **chunk mixer**: an MLP over ``[normalised observation, flattened noisy chunk (H x D),
   time embedding]`` whose output is reshaped to H token features ``[B, H, F]`` (plus a
   learned per-position embedding);
2. **token head**: a per-token residual MLP shared by all positions (LayerNorm, Linear F->F,
   SiLU), giving the last-layer features ``f [B, H, F]``;
3. **out_proj**: the final ``Linear(F, D)`` mapping each token's features to its velocity.
   LLMD's features are this layer's input, read by the tap.

Flow matching in LeRobot's / openpi's convention (the opposite of the paper's, on purpose):
``x_tau = tau * noise + (1 - tau) * action`` with ``tau = 1`` the noise; the network predicts
``u = noise - action`` and sampling integrates K Euler steps from ``tau = 1`` down to 0. The
first network call of a chunk is therefore the one on the prior noise: the paper's t = 0,
the call the tap keeps. :meth:`MLPFlowPolicy.flow_loss` takes flow times in the paper's
convention (``t = 1 - tau``), as the protocol's other consumers do.

Normalisation (:class:`RangeNormalizer`, kept outside the model, saved beside the weights):
every observation and action dimension is mapped from its demo range to [-1, 1] (LeRobot's
``MIN_MAX`` mode).

Example:
    >>> from tensordict import TensorDict
    >>> cfg = MLPFlowConfig(obs_dim=6, action_dim=4, hidden=64, feature_dim=16)
    >>> norm = RangeNormalizer.fit(torch.randn(50, 6), torch.rand(50, 4))
    >>> policy = MLPFlowPolicy(cfg, norm)
    >>> batch = TensorDict({"observation": torch.randn(3, 6)}, [3])
    >>> policy.predict_action_chunk(batch).shape, policy.llmd_features(batch).shape
    (torch.Size([3, 16, 4]), torch.Size([3, 16, 16]))
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file
from tensordict import TensorDictBase
from torch import nn

from vlafail_rl._io import (
    atomic_write,
    atomic_write_text,
    check_output_dir,
    load_tensors,
    read_json,
)
from vlafail_rl.policies.tap import FeatureTap

__all__ = [
    "MLP_FLOW_FORMAT",
    "MLPFlowConfig",
    "MLPFlowNet",
    "MLPFlowPolicy",
    "RangeNormalizer",
    "load_mlp_flow",
    "mlp_flow_fingerprint",
    "save_mlp_flow",
]

logger = logging.getLogger(__name__)

MLP_FLOW_FORMAT = "vlafail-mlp-flow"
"""The ``"format"`` entry of this policy's ``config.json``."""

# The same file names as the built-in format (common ones: LeRobot's weights are also
# model.safetensors); nothing depends on it, the format is told apart by config.json's
# "format" and identified by mlp_flow_fingerprint.
_CONFIG = "config.json"
_WEIGHTS = "model.safetensors"
_STATS = "normalizer.safetensors"
_STAT_KEYS = ("obs_low", "obs_high", "action_low", "action_high")


# ----------------------------------------------------------------------------- config
@dataclass
class MLPFlowConfig:
    """Architecture and flow-matching settings, validated on construction.

    Args:
        obs_dim: state observation size O.
        action_dim: D.
        chunk_length: H, actions per chunk.
        executed: R, actions executed per query (``1 <= R < H``).
        hidden: width of the chunk mixer.
        mixer_depth: hidden layers of the chunk mixer.
        feature_dim: F, the per-token feature width (the LLMD feature dimension).
        time_dim: size of the flow-time embedding.
        flow_steps: K, Euler steps when sampling.
        time_sampling: training flow times: ``"beta"`` (``tau = 0.001 + 0.999 u^(2/3)``,
            i.e. Beta(1.5, 1): more weight on noisy times, as pi0) or ``"uniform"``.
        noise_seed: seed of the fixed prior noise ``a0*`` (drawn with ``torch.Generator``,
            as :func:`~vlafail_rl.policies.noise_from_seed` draws).
    """

    obs_dim: int
    action_dim: int
    chunk_length: int = 16
    executed: int = 8
    hidden: int = 512
    mixer_depth: int = 2
    feature_dim: int = 64
    time_dim: int = 32
    flow_steps: int = 10
    time_sampling: str = "beta"
    noise_seed: int = 0

    def __post_init__(self) -> None:
        for name in (
            "obs_dim",
            "action_dim",
            "chunk_length",
            "executed",
            "hidden",
            "mixer_depth",
            "feature_dim",
            "flow_steps",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.executed >= self.chunk_length:
            raise ValueError(
                f"executed (R={self.executed}) must be smaller than chunk_length "
                f"(H={self.chunk_length}) so that consecutive chunks overlap"
            )
        if not isinstance(self.time_dim, int) or self.time_dim < 2 or self.time_dim % 2:
            raise ValueError(f"time_dim must be an even int >= 2, got {self.time_dim!r}")
        if self.time_sampling not in ("beta", "uniform"):
            raise ValueError(
                f"time_sampling must be 'beta' or 'uniform', got {self.time_sampling!r}"
            )
        if isinstance(self.noise_seed, bool) or not isinstance(self.noise_seed, int):
            raise ValueError(f"noise_seed must be an int, got {self.noise_seed!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ------------------------------------------------------------------------- normaliser
@dataclass
class RangeNormalizer:
    """Per-dimension ranges of observations and actions, mapped to [-1, 1].

    Ranges narrower than ``min_range`` (a dimension that barely moves in the demos) are
    widened symmetrically to it, so run-time jitter is not blown up.

    Example:
        >>> obs, act = torch.randn(100, 5) * 3 + 1, torch.rand(100, 2)
        >>> norm = RangeNormalizer.fit(obs, act)
        >>> a = norm.normalize_action(act)
        >>> bool(a.min() >= -1 and a.max() <= 1)
        True
        >>> torch.allclose(norm.unnormalize_action(a), act, atol=1e-6)
        True
    """

    obs_low: torch.Tensor
    obs_high: torch.Tensor
    action_low: torch.Tensor
    action_high: torch.Tensor

    @staticmethod
    def _range(x: torch.Tensor, min_range: float) -> tuple[torch.Tensor, torch.Tensor]:
        x = x.reshape(-1, x.shape[-1]).double()
        low, high = x.min(0).values, x.max(0).values
        pad = (min_range - (high - low)).clamp_min(0) / 2
        return (low - pad).float(), (high + pad).float()

    @classmethod
    def fit(
        cls, obs: torch.Tensor, actions: torch.Tensor, min_range: float = 2e-2
    ) -> RangeNormalizer:
        """Ranges over ``[..., O]`` observations and ``[..., D]`` actions."""
        return cls(*cls._range(obs, min_range), *cls._range(actions, min_range))

    @staticmethod
    def _to_unit(x: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
        low, high = low.to(x), high.to(x)
        return 2 * (x - low) / (high - low) - 1

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return self._to_unit(obs, self.obs_low, self.obs_high)

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return self._to_unit(action, self.action_low, self.action_high)

    def unnormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        low, high = self.action_low.to(action), self.action_high.to(action)
        return (action + 1) / 2 * (high - low) + low

    def toload_tensors(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k).detach().cpu().contiguous() for k in _STAT_KEYS}

    @classmethod
    def fromload_tensors(cls, tensors: dict[str, torch.Tensor], source: object) -> RangeNormalizer:
        """From the tensors of a statistics file; errors name ``source``."""
        missing = [k for k in _STAT_KEYS if k not in tensors]
        if missing:
            raise ValueError(f"normalisation statistics {source} lack the tensors {missing}")
        t = {k: tensors[k].float() for k in _STAT_KEYS}
        for side in ("obs", "action"):
            low, high = t[f"{side}_low"], t[f"{side}_high"]
            if low.ndim != 1 or low.shape != high.shape or not bool((high > low).all()):
                raise ValueError(
                    f"normalisation statistics {source}: {side}_low/{side}_high must be 1-D "
                    "of one length with high > low"
                )
        return cls(*(t[k] for k in _STAT_KEYS))


# ---------------------------------------------------------------------------- network
def _fourier_features(tau: torch.Tensor, dim: int) -> torch.Tensor:
    """``[B]`` flow times -> ``[B, dim]`` sines and cosines at geometric frequencies."""
    half = dim // 2
    freqs = torch.exp(torch.linspace(0.0, math.log(200.0), half, device=tau.device))
    angles = tau[:, None].float() * freqs * math.pi
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class MLPFlowNet(nn.Module):
    """The velocity network ``u(o, x_tau, tau)``: chunk mixer, token head, ``out_proj``.

    Works in normalised units: ``obs [B, O]``, ``x [B, H, D]``, ``tau [B]`` (1 = noise);
    returns ``[B, H, D]``. The fixed prior noise ``a0*`` is the buffer ``prior_noise``.
    """

    def __init__(self, config: MLPFlowConfig) -> None:
        super().__init__()
        c = config
        self.config = config
        self.time_embed = nn.Sequential(nn.Linear(c.time_dim, c.time_dim), nn.SiLU())
        layers: list[nn.Module] = [
            nn.Linear(c.obs_dim + c.chunk_length * c.action_dim + c.time_dim, c.hidden),
            nn.SiLU(),
        ]
        for _ in range(c.mixer_depth - 1):
            layers += [nn.Linear(c.hidden, c.hidden), nn.SiLU()]
        layers.append(nn.Linear(c.hidden, c.chunk_length * c.feature_dim))
        self.mixer = nn.Sequential(*layers)
        self.token_pos = nn.Parameter(0.02 * torch.randn(c.chunk_length, c.feature_dim))
        self.token_head = nn.Sequential(
            nn.LayerNorm(c.feature_dim), nn.Linear(c.feature_dim, c.feature_dim), nn.SiLU()
        )
        self.out_proj = nn.Linear(c.feature_dim, c.action_dim)
        gen = torch.Generator().manual_seed(c.noise_seed)
        self.register_buffer(
            "prior_noise", torch.randn(c.chunk_length, c.action_dim, generator=gen)
        )

    def forward(self, obs: torch.Tensor, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        c = self.config
        emb = self.time_embed(_fourier_features(tau, c.time_dim))
        h = self.mixer(torch.cat([obs, x.flatten(1), emb], dim=-1))
        h = h.reshape(-1, c.chunk_length, c.feature_dim) + self.token_pos
        features = h + self.token_head(h)  # [B, H, F]: what LLMD reads
        return self.out_proj(features)


# ----------------------------------------------------------------------------- policy
class MLPFlowPolicy:
    """The MLP flow policy as a :class:`~vlafail_rl.policies.interface.ChunkedPolicy`.

    Reads raw observations ``[B, O]`` from ``observation_key`` of a tensordict batch and
    returns chunks in raw action units; noise is in normalised action units ``[B, H, D]``.

    Args:
        config: the architecture.
        normalizer: the demo ranges.
        module: the network (a new one from ``config`` if None).
        observation_key: where the observation is read.

    Attributes:
        module: the :class:`MLPFlowNet` (an ``nn.Module``: collectors sync its weights).
        tap: the :class:`~vlafail_rl.policies.tap.FeatureTap` on ``module.out_proj``.
    """

    def __init__(
        self,
        config: MLPFlowConfig,
        normalizer: RangeNormalizer,
        module: MLPFlowNet | None = None,
        observation_key: str = "observation",
    ) -> None:
        self.config = config
        self.normalizer = normalizer
        self.module = MLPFlowNet(config) if module is None else module
        self.observation_key = observation_key
        self.in_keys: tuple[str, ...] = (observation_key,)
        self.tap = FeatureTap(self.module, "out_proj", call=0, tokens=config.chunk_length)

    # ------------------------------------------------------------------------ shape
    @property
    def chunk_length(self) -> int:
        return self.config.chunk_length

    @property
    def executed(self) -> int:
        return self.config.executed

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    @property
    def feature_dim(self) -> int:
        return self.config.feature_dim

    @property
    def noise_shape(self) -> tuple[int, int]:
        return (self.config.chunk_length, self.config.action_dim)

    @property
    def prior_noise(self) -> torch.Tensor:
        return self.module.prior_noise

    @property
    def noise_seed(self) -> int | None:
        return self.config.noise_seed

    @property
    def device(self) -> torch.device:
        return self.module.prior_noise.device

    # -------------------------------------------------------------------- internals
    def _obs(self, batch: TensorDictBase) -> torch.Tensor:
        obs = batch.get(self.observation_key, None)
        if obs is None:
            raise KeyError(f"the policy reads {self.observation_key!r}, which the batch lacks")
        if obs.ndim != 2 or obs.shape[-1] != self.config.obs_dim:
            raise ValueError(
                f"{self.observation_key!r} must have shape [B, {self.config.obs_dim}], got "
                f"{tuple(obs.shape)}"
            )
        return self.normalizer.normalize_obs(obs.to(self.device, torch.float32))

    def _noise(self, noise: torch.Tensor | None, b: int) -> torch.Tensor:
        shape = (b, *self.noise_shape)
        if noise is None:
            return self.prior_noise.expand(shape)
        if noise.ndim == 2:
            noise = noise.expand(shape)
        if tuple(noise.shape) != shape:
            raise ValueError(
                f"noise must have shape {shape} (or {self.noise_shape}), got {tuple(noise.shape)}"
            )
        return noise.to(self.device, torch.float32)

    def _is_prior(self, noise: torch.Tensor) -> bool:
        return torch.equal(noise, self.prior_noise.expand_as(noise))

    def _integrate(self, obs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """K Euler steps from ``tau = 1`` (the noise ``x``) to 0; normalised units."""
        k = self.config.flow_steps
        dt = -1.0 / k
        for step in range(k):
            tau = torch.full((x.shape[0],), 1.0 + step * dt, device=x.device)
            x = x + dt * self.module(obs, x, tau)
        return x

    # ---------------------------------------------------------------------- protocol
    @torch.no_grad()
    def predict_action_chunk(
        self, batch: TensorDictBase, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """A chunk ``[B, H, D]`` (raw units) from ``noise`` ``[B, H, D]`` (None: random)."""
        obs = self._obs(batch)
        if noise is None:
            x = torch.randn(obs.shape[0], *self.noise_shape, device=self.device)
        else:
            x = self._noise(noise, obs.shape[0])
        return self.normalizer.unnormalize_action(self._integrate(obs, x))

    @torch.no_grad()
    def predict_with_features(
        self, batch: TensorDictBase, noise: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Chunk and LLMD features; from ``a0*`` (or None) both come from one sampling pass."""
        obs = self._obs(batch)
        x = self._noise(noise, obs.shape[0])
        if noise is None or self._is_prior(x):
            chunk, features = self.tap.run(self._integrate, obs, x)
            return self.normalizer.unnormalize_action(chunk), features
        chunk = self.normalizer.unnormalize_action(self._integrate(obs, x))
        return chunk, self.llmd_features(batch)

    @torch.no_grad()
    def llmd_features(
        self, batch: TensorDictBase, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``[B, H, F]``: the input of ``out_proj`` at the first denoising call (one network
        call: the tap stops the sampler after it), from ``noise`` (None: ``a0*``)."""
        obs = self._obs(batch)
        _, features = self.tap.run(
            self._integrate, obs, self._noise(noise, obs.shape[0]), stop=True
        )
        return features

    @torch.no_grad()
    def sample_chunks(
        self, batch: TensorDictBase, n: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """``n`` chunks per input ``[B, n, H, D]``, noises drawn from ``generator`` as
        :func:`vlafail_rl.policies.sample_chunks` draws them (so both give the same chunks)."""
        obs = self._obs(batch)
        b = obs.shape[0]
        noise = torch.randn(b * n, *self.noise_shape, generator=generator).to(self.device)
        chunks = self._integrate(obs.repeat_interleave(n, dim=0), noise)
        return self.normalizer.unnormalize_action(chunks).reshape(b, n, *self.noise_shape)

    @torch.no_grad()
    def flow_loss(
        self,
        batch: TensorDictBase,
        chunks: torch.Tensor,
        t: torch.Tensor,
        noise: torch.Tensor,
    ) -> torch.Tensor:
        """``[B]`` flow-matching loss against raw ``chunks [B, H, D]`` at the paper's flow
        times ``t [B, n]`` (0 = noise) and noises ``[B, n, H, D]`` (the Diff baseline)."""
        obs = self._obs(batch)
        n = t.shape[1]
        a1 = self.normalizer.normalize_action(chunks.to(self.device, torch.float32))[:, None]
        eps = noise.to(self.device, torch.float32)
        tau = (1.0 - t.to(self.device, torch.float32))[..., None, None]  # this policy's time
        x = tau * eps + (1 - tau) * a1
        u = self.module(obs.repeat_interleave(n, dim=0), x.flatten(0, 1), tau.flatten())
        return (u.reshape(eps.shape) - (eps - a1)).square().mean(dim=(1, 2, 3))

    # ---------------------------------------------------------------------- training
    def loss(
        self, obs: torch.Tensor, chunks: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """The training loss of raw ``obs [B, O]`` and demo chunks ``[B, H, D]`` (a scalar)."""
        o = self.normalizer.normalize_obs(obs.to(self.device, torch.float32))
        a1 = self.normalizer.normalize_action(chunks.to(self.device, torch.float32))
        b = a1.shape[0]
        eps = torch.randn(a1.shape, generator=generator).to(self.device)
        u = torch.rand(b, generator=generator).to(self.device)
        tau = 0.001 + 0.999 * u.pow(2.0 / 3.0) if self.config.time_sampling == "beta" else u
        tt = tau[:, None, None]
        pred = self.module(o, tt * eps + (1 - tt) * a1, tau)
        return (pred - (eps - a1)).square().mean()

    def eval(self) -> MLPFlowPolicy:
        self.module.eval()
        return self

    def train(self, mode: bool = True) -> MLPFlowPolicy:
        self.module.train(mode)
        return self

    def to(self, device: str | torch.device) -> MLPFlowPolicy:
        self.module.to(device)
        return self


# ------------------------------------------------------------------------- checkpoint
def mlp_flow_fingerprint(path: str | Path) -> str:
    """SHA-256 (16 hex digits) over this format's name, its weights and normalisation files
    and the policy config of ``config.json`` (not its free-form ``meta``).

    Raises:
        FileNotFoundError: if a checkpoint file is missing.
    """
    path = Path(path)
    for name in (_CONFIG, _WEIGHTS, _STATS):
        if not (path / name).is_file():
            raise FileNotFoundError(f"no {MLP_FLOW_FORMAT} checkpoint at {path} (missing {name})")
    h = hashlib.sha256(f"{MLP_FLOW_FORMAT}\0".encode())
    for name in (_WEIGHTS, _STATS):
        h.update(f"{name}\0".encode())
        with open(path / name, "rb") as fh:
            for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                h.update(block)
    doc = read_json(path / _CONFIG, "policy checkpoint config")
    h.update(
        json.dumps(
            {"format": doc.get("format"), "config": doc.get("config")}, sort_keys=True
        ).encode()
    )
    return h.hexdigest()[:16]


def save_mlp_flow(
    policy: MLPFlowPolicy, path: str | Path, meta: dict[str, Any] | None = None
) -> str:
    """Writes a checkpoint directory (each file atomically); returns its fingerprint."""
    path = check_output_dir(path, "checkpoint folder")
    state = {k: v.detach().cpu().contiguous() for k, v in policy.module.state_dict().items()}
    atomic_write(path / _WEIGHTS, lambda tmp: save_file(state, str(tmp)))
    stats = policy.normalizer.toload_tensors()
    atomic_write(path / _STATS, lambda tmp: save_file(stats, str(tmp)))
    doc = {
        "format": MLP_FLOW_FORMAT,
        "version": 1,
        "config": policy.config.to_dict(),
        "meta": meta or {},
    }
    atomic_write_text(path / _CONFIG, json.dumps(doc, indent=2) + "\n")
    return mlp_flow_fingerprint(path)


def load_mlp_flow(path: str | Path, device: str = "cpu") -> tuple[MLPFlowPolicy, dict[str, Any]]:
    """Loads a checkpoint (no code executed): the policy (eval mode) and its metadata,
    ``meta["fingerprint"]`` included. The loader of ``"vlafail-mlp-flow"`` for
    :func:`~vlafail_rl.policies.load_chunked_policy`.

    Raises:
        FileNotFoundError: if the directory is not a checkpoint.
        ValueError: naming the file, for another format, an invalid config, a corrupt file,
            NaN, or weights that do not fit the config.
    """
    path = Path(path)
    cfg_path = path / _CONFIG
    doc = read_json(cfg_path, "policy checkpoint config")
    if doc.get("format") != MLP_FLOW_FORMAT:
        raise ValueError(f"{cfg_path} is not a {MLP_FLOW_FORMAT} checkpoint config")
    if not isinstance(doc.get("config"), dict):
        raise ValueError(f"{cfg_path} has no policy config object under 'config'")
    try:
        config = MLPFlowConfig(**doc["config"])
    except (TypeError, ValueError) as err:
        raise ValueError(f"{cfg_path} has an invalid policy config: {err}") from None
    stats_path = path / _STATS
    norm = RangeNormalizer.fromload_tensors(
        load_tensors(stats_path, "normalisation statistics"), stats_path
    )
    for side, dim in (("obs", config.obs_dim), ("action", config.action_dim)):
        if norm.toload_tensors()[f"{side}_low"].shape != (dim,):
            raise ValueError(f"{stats_path}: {side} statistics do not have {dim} dimensions")
    module = MLPFlowNet(config)
    weights_path = path / _WEIGHTS
    try:
        module.load_state_dict(load_tensors(weights_path, "policy weights"))
    except RuntimeError as err:
        raise ValueError(f"{weights_path}: weights do not match {cfg_path}: {err}") from None
    meta = dict(doc.get("meta") or {})
    meta["fingerprint"] = mlp_flow_fingerprint(path)
    return MLPFlowPolicy(config, norm, module).to(device).eval(), meta
