"""FlowPolicy: a small flow-matching action expert with the structure LLMD needs.

The faithful small counterpart of a VLA's action expert (pi0.5, X-VLA): a transformer over the
H noisy action tokens, conditioned on observation tokens and the flow time, whose *final linear
layer* maps each token's F-dimensional feature to one action (the velocity of that token). LLMD
reads the input of that layer, :meth:`FlowPolicy.last_layer_features`; ACC reads the
overlapping chunks.

Flow matching (the paper's convention): ``a_t = (1 - t) a_0 + t a_1`` between prior noise
``a_0 ~ N(0, I)`` (t = 0) and the normalised demonstration chunk ``a_1`` (t = 1); the network
predicts the velocity ``a_1 - a_0``. Training flow times are uniform on [0, 1] by default
(``time_sampling="beta"`` puts more weight on noisy times, as pi0 does; see
:class:`FlowPolicyConfig`). Sampling integrates ``K`` Euler steps from t = 0.

Noise modes for sampling:

- ``random``: a fresh ``a_0`` per query (multi-modal behaviour);
- ``fixed``: start from the fixed prior noise ``a0*`` (drawn once from ``noise_seed`` and saved
  with the model); the t = 0 pass of sampling *is* the LLMD pass, so features cost nothing;
- ``parallel``: random sampling, with the ``a0*`` pass batched into the first integration step.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

import torch
from torch import nn

from vlafail_rl.policies.normalizer import Normalizer

__all__ = ["IMAGE_POOLS", "REPLAY_BLOCK", "FlowPolicy", "FlowPolicyConfig", "NoiseMode"]

IMAGE_POOLS = ("spatial-softmax", "mean")

NoiseMode = Literal["random", "fixed", "parallel"]
_NOISE_MODES = ("random", "fixed", "parallel")

REPLAY_BLOCK = 64
"""Policy samples per forward pass in :meth:`FlowPolicy.sample_chunks` and
:meth:`FlowPolicy.flow_loss` (the replayed baselines, 32 samples per query).

One pass over a whole episode (12 queries x 32 samples x 18 tokens) spills the activations
out of the cores' caches; passes of two queries' samples keep them there, 1.15-1.4x faster
at 1 and 2 threads (``benchmarks/bench_replay.py``). The block changes no value, bit for bit
(``tests/data/test_replay_speed.py``): the samples of a pass do not interact, the observation
encoder and the flow-time MLP (one row per sample, where the BLAS may round a matmul of a few
rows differently) still run over all rows at once, and the per-block layers multiply at least
16 rows per sample."""


def _check_block(block: int | None) -> None:
    if block is not None and (isinstance(block, bool) or not isinstance(block, int) or block < 1):
        raise ValueError(f"block must be a positive int or None, got {block!r}")


@dataclass
class FlowPolicyConfig:
    """Architecture and flow-matching settings, validated on construction.

    Args:
        obs_dim: state observation size.
        action_dim: D.
        chunk_length: H, actions per chunk.
        executed: R, actions executed per query (``1 <= R < H`` so that chunks overlap).
        width: F, the transformer width (= the LLMD feature dimension).
        depth: transformer layers.
        heads: attention heads (must divide ``width``).
        obs_tokens: observation tokens the state encoder produces.
        image_size: with RGB observations, the square image side (0: state only).
        image_pool: how the image encoder turns its last feature map into a token:
            ``"spatial-softmax"`` (default: the expected image coordinates of each channel's
            activation, which keeps *where* things are, as Diffusion Policy and robomimic do)
            or ``"mean"`` (global average pooling: it discards positions, and a PickCube
            policy trained with it never found the cube; kept to load older checkpoints).
        object_head: image policies: a linear head on the image token that training fits to
            the manipulated object's position (``batch["object_pos"]``, in decimetres), so the
            encoder learns where the object is; unused when acting and by the detectors.
        flow_steps: K, Euler steps when sampling.
        time_sampling: ``"uniform"`` (t ~ U[0, 1]) or ``"beta"`` (t = 1 - s, s ~ Beta(1.5, 1):
            more weight on noisy times, as pi0 does).
        noise_seed: seed of the fixed prior noise ``a0*``.
        dropout: transformer dropout.
        vocabulary: an instruction-conditioned policy's known words (empty: no language).
            Its observations end with the instruction's UTF-8 bytes
            (:data:`~vlafail_rl.policies.text.INSTRUCTION_BYTES` of them, counted in
            ``obs_dim``), which a :class:`~vlafail_rl.policies.text.WordTokenizer` over
            ``vocabulary`` turns into ``max_words`` tokens; their embeddings, pooled, are one
            more context token.
        max_words: the text encoder's token slots (a longer instruction is refused).
    """

    obs_dim: int
    action_dim: int
    chunk_length: int = 16
    executed: int = 8
    width: int = 128
    depth: int = 3
    heads: int = 4
    obs_tokens: int = 2
    image_size: int = 0
    image_pool: str = "spatial-softmax"
    object_head: bool = False
    flow_steps: int = 10
    time_sampling: str = "uniform"
    noise_seed: int = 0
    dropout: float = 0.0
    vocabulary: tuple[str, ...] = ()
    max_words: int = 16

    def __post_init__(self) -> None:
        # JSON gives a list; a tuple keeps the config hashable and comparable
        object.__setattr__(self, "vocabulary", tuple(self.vocabulary))
        positive = (
            "obs_dim",
            "action_dim",
            "chunk_length",
            "executed",
            "width",
            "depth",
            "heads",
            "obs_tokens",
            "flow_steps",
            "max_words",
        )
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.executed >= self.chunk_length:
            raise ValueError(
                f"executed (R={self.executed}) must be smaller than chunk_length "
                f"(H={self.chunk_length}) so that consecutive chunks overlap"
            )
        if self.width % self.heads:
            raise ValueError(f"heads ({self.heads}) must divide width ({self.width})")
        if self.time_sampling not in ("uniform", "beta"):
            raise ValueError(
                f"time_sampling must be 'uniform' or 'beta', got {self.time_sampling!r}"
            )
        if self.image_size < 0 or (self.image_size and self.image_size % 8):
            raise ValueError(
                f"image_size must be 0 or a positive multiple of 8, got {self.image_size}"
            )
        if self.image_pool not in IMAGE_POOLS:
            raise ValueError(
                f"image_pool must be one of {list(IMAGE_POOLS)}, got {self.image_pool!r}"
            )
        if self.object_head and not self.image_size:
            raise ValueError("object_head needs an image encoder (image_size > 0)")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must lie in [0, 1), got {self.dropout}")
        if self.vocabulary:
            from vlafail_rl.policies.text import INSTRUCTION_BYTES, WordTokenizer

            WordTokenizer(self.vocabulary, self.max_words)  # validates the words
            if self.obs_dim <= INSTRUCTION_BYTES:
                raise ValueError(
                    f"an instruction-conditioned policy's obs_dim counts the state and the "
                    f"{INSTRUCTION_BYTES} instruction bytes, got obs_dim={self.obs_dim}"
                )

    @property
    def state_dim(self) -> int:
        """The state part of the observation (``obs_dim`` less the instruction bytes)."""
        if not self.vocabulary:
            return self.obs_dim
        from vlafail_rl.policies.text import INSTRUCTION_BYTES

        return self.obs_dim - INSTRUCTION_BYTES

    def to_dict(self) -> dict:
        out = asdict(self)
        if not self.vocabulary:  # checkpoints without language stay as they were
            del out["vocabulary"], out["max_words"]
        else:
            out["vocabulary"] = list(self.vocabulary)
        return out


def _time_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device, dtype=t.dtype) / half)
    angles = t[..., None] * freqs * 100.0
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class _SpatialSoftmax(nn.Module):
    """``[B, C, h, w]`` -> ``[B, 2C]``: each channel's softmax-weighted mean (x, y) in [-1, 1]."""

    def __init__(self) -> None:
        super().__init__()
        self.temperature = nn.Parameter(torch.ones(()))
        # coordinate grids, built on the first call and kept while shape, device and dtype hold
        # (plain attributes, not buffers: checkpoints stay as they were)
        self._grids: tuple[torch.Tensor, torch.Tensor] | None = None

    def _coords(self, h: int, w: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        g = self._grids
        if (
            g is None
            or g[0].numel() != h
            or g[1].numel() != w
            or g[0].device != like.device
            or g[0].dtype != like.dtype
        ):
            g = (
                torch.linspace(-1.0, 1.0, h, device=like.device, dtype=like.dtype),
                torch.linspace(-1.0, 1.0, w, device=like.device, dtype=like.dtype),
            )
            self._grids = g
        return g

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        ys, xs = self._coords(h, w, x)
        attn = torch.softmax(x.reshape(b, c, h * w) / self.temperature, dim=-1)
        attn = attn.reshape(b, c, h, w)
        ex = (attn.sum(dim=2) * xs).sum(dim=-1)  # [B, C]
        ey = (attn.sum(dim=3) * ys).sum(dim=-1)
        return torch.cat([ex, ey], dim=-1)


class _ImageEncoder(nn.Module):
    """A small CNN for ``[B, S, S, 3]`` uint8 images -> one token (see ``image_pool``)."""

    def __init__(self, width: int, pool: str = "spatial-softmax") -> None:
        super().__init__()
        layers: list[nn.Module] = [
            nn.Conv2d(3, 32, 5, stride=2, padding=2),
            nn.GELU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1),
            nn.GELU(),
        ]
        if pool == "mean":
            layers += [
                nn.Conv2d(64, 64, 3, stride=2, padding=1),
                nn.GELU(),
                nn.AdaptiveAvgPool2d(1),
                nn.Flatten(),
                nn.Linear(64, width),
            ]
        else:  # keypoints at a quarter of the image side
            layers += [
                nn.Conv2d(64, 64, 3, stride=1, padding=1),
                nn.GELU(),
                nn.Conv2d(64, 32, 1),
                _SpatialSoftmax(),
                nn.Linear(64, width),
            ]
        self.net = nn.Sequential(*layers)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = pixels.permute(0, 3, 1, 2).float() / 255.0
        return self.net(x).unsqueeze(1)


class FlowPolicy(nn.Module):
    """Chunked flow-matching policy with LeRobot-style methods and the detector interface.

    Observations passed to the public methods are raw (the :class:`Normalizer` is applied
    inside); actions returned are raw too. The fixed prior noise ``a0*`` is a buffer drawn from
    ``config.noise_seed``, so it is saved with the weights.

    Example:
        >>> cfg = FlowPolicyConfig(obs_dim=6, action_dim=4, width=32, depth=1, heads=2)
        >>> norm = Normalizer.fit(torch.randn(50, 6), torch.rand(50, 4))
        >>> policy = FlowPolicy(cfg, norm)
        >>> policy.predict_action_chunk(torch.randn(3, 6), noise="fixed").shape
        torch.Size([3, 16, 4])
        >>> policy.last_layer_features(torch.randn(3, 6)).shape
        torch.Size([3, 16, 32])
    """

    def __init__(self, config: FlowPolicyConfig, normalizer: Normalizer) -> None:
        super().__init__()
        self.config = config
        self.normalizer = normalizer
        c = config
        self.obs_encoder = nn.Sequential(
            nn.Linear(c.state_dim, 2 * c.width),
            nn.GELU(),
            nn.Linear(2 * c.width, c.obs_tokens * c.width),
        )
        self.image_encoder = _ImageEncoder(c.width, c.image_pool) if c.image_size else None
        self.object_head = nn.Linear(c.width, 3) if c.object_head else None
        self.action_in = nn.Linear(c.action_dim, c.width)
        self.time_mlp = nn.Sequential(
            nn.Linear(c.width, c.width), nn.GELU(), nn.Linear(c.width, c.width)
        )
        self.tokenizer = None
        self.text_embedding: nn.Embedding | None = None
        if c.vocabulary:
            from vlafail_rl.policies.text import PAD, WordTokenizer

            self.tokenizer = WordTokenizer(c.vocabulary, c.max_words)
            self.text_embedding = nn.Embedding(self.tokenizer.vocab_size, c.width, PAD)
            self.text_pos = nn.Parameter(torch.zeros(c.max_words, c.width))
            nn.init.normal_(self.text_pos, std=0.02)
            self.text_proj = nn.Sequential(
                nn.Linear(c.width, c.width), nn.GELU(), nn.Linear(c.width, c.width)
            )
        n_ctx = c.obs_tokens + (1 if c.image_size else 0) + (1 if c.vocabulary else 0)
        self.pos_emb = nn.Parameter(torch.zeros(n_ctx + c.chunk_length, c.width))
        nn.init.normal_(self.pos_emb, std=0.02)
        layer = nn.TransformerEncoderLayer(
            c.width,
            c.heads,
            dim_feedforward=4 * c.width,
            dropout=c.dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.transformer = nn.TransformerEncoder(layer, c.depth, enable_nested_tensor=False)
        self.final_norm = nn.LayerNorm(c.width)
        self.action_out = nn.Linear(c.width, c.action_dim)  # the final linear layer g
        gen = torch.Generator().manual_seed(c.noise_seed)
        self.register_buffer(
            "fixed_noise", torch.randn(c.chunk_length, c.action_dim, generator=gen)
        )
        self._queue: list[torch.Tensor] = []

    # ------------------------------------------------------------------------- internals
    def _context(
        self,
        obs: torch.Tensor,
        pixels: torch.Tensor | None,
        image_tokens: torch.Tensor | None = None,
        text_ids: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Context tokens of observations; an image policy encodes ``pixels``, unless their
        ``image_tokens`` ``[B, 1, F]`` (the encoder's output) are given; an
        instruction-conditioned one tokenizes the observation's instruction bytes, unless
        their ``text_ids`` ``[B, max_words]`` are given (what training passes)."""
        c = self.config
        state = obs[:, : c.state_dim] if c.vocabulary else obs
        tokens = self.obs_encoder(self.normalizer.normalize_obs(state)).reshape(
            -1, c.obs_tokens, c.width
        )
        if self.image_encoder is not None:
            if image_tokens is None:
                if pixels is None:
                    raise ValueError("this policy was built for RGB observations: pass pixels")
                image_tokens = self.image_encoder(pixels)
            tokens = torch.cat([tokens, image_tokens], dim=1)
        if self.tokenizer is not None:
            if text_ids is None:
                text_ids = self.tokenizer.encode_fields(obs[:, c.state_dim :])
            tokens = torch.cat([tokens, self._text_token(text_ids)], dim=1)
        return tokens

    def _text_token(self, text_ids: torch.Tensor) -> torch.Tensor:
        """One context token ``[B, 1, F]``: the mean of the words' embeddings (with their
        positions) through a small MLP; an empty instruction pools to zeros."""
        assert self.text_embedding is not None
        from vlafail_rl.policies.text import PAD

        words = (text_ids != PAD).unsqueeze(-1).float()  # [B, W, 1]
        emb = (self.text_embedding(text_ids) + self.text_pos) * words
        pooled = emb.sum(1) / words.sum(1).clamp_min(1.0)
        return self.text_proj(pooled).unsqueeze(1)

    def object_loss(self, image_tokens: torch.Tensor, object_pos: torch.Tensor) -> torch.Tensor:
        """Mean squared error (in decimetres) of the object position the ``object_head`` reads
        from ``image_tokens`` ``[B, F]``, against ``object_pos`` ``[B, 3]`` (metres)."""
        if self.object_head is None:
            raise ValueError("this policy has no object head (FlowPolicyConfig.object_head)")
        return (self.object_head(image_tokens) - 10.0 * object_pos).square().mean()

    def _features(self, ctx: torch.Tensor, a_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Last-layer features ``[B, H, F]`` of normalised noisy actions at flow times ``t``."""
        return self._features_at(ctx, a_t, self._time(t))

    def _time(self, t: torch.Tensor) -> torch.Tensor:
        """The flow-time conditioning ``[B, F]`` of flow times ``t`` ``[B]``."""
        return self.time_mlp(_time_embedding(t, self.config.width))

    def _features_at(
        self, ctx: torch.Tensor, a_t: torch.Tensor, time: torch.Tensor
    ) -> torch.Tensor:
        """:meth:`_features` with the flow-time conditioning ``time`` ``[B, F]`` given."""
        act = self.action_in(a_t) + time.unsqueeze(1)
        x = torch.cat([ctx, act], dim=1) + self.pos_emb
        x = self.transformer(x)
        return self.final_norm(x[:, ctx.shape[1] :])

    def velocity(self, ctx: torch.Tensor, a_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.action_out(self._features(ctx, a_t, t))

    def _check_obs(self, obs: torch.Tensor) -> None:
        if obs.ndim != 2 or obs.shape[-1] != self.config.obs_dim:
            raise ValueError(
                f"obs must have shape [B, {self.config.obs_dim}], got {tuple(obs.shape)}"
            )

    def _sample_time(self, n: int, device: torch.device) -> torch.Tensor:
        if self.config.time_sampling == "beta":
            s = torch.distributions.Beta(1.5, 1.0).sample((n,)).to(device)
            return 1.0 - s
        return torch.rand(n, device=device)

    # --------------------------------------------------------------------- LeRobot API
    def reset(self) -> None:
        """Clears the queue of actions :meth:`select_action` executes (call at episode start)."""
        self._queue = []

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss of a batch ``{"obs": [B, O], "action": [B, H, D]}`` (raw units).

        Image policies also read ``batch["pixels"]``, or the encoder's output for them,
        ``batch["image_tokens"]`` ``[B, 1, F]`` (what training with a frozen encoder passes).
        Instruction-conditioned policies read the instruction bytes at the end of ``obs``,
        or their token ids ``batch["text_ids"]`` ``[B, max_words]``.
        The flow-matching loss, plus, with an ``object_head`` and ``batch["object_pos"]``
        ``[B, 3]`` (metres), :meth:`object_loss` of the image token (logged as
        ``object_loss``).
        """
        obs, chunk = batch["obs"], batch["action"]
        self._check_obs(obs)
        a1 = self.normalizer.normalize_action(chunk)
        a0 = torch.randn_like(a1)
        t = self._sample_time(a1.shape[0], a1.device)
        tt = t[:, None, None]
        a_t = (1 - tt) * a0 + tt * a1
        ctx = self._context(
            obs, batch.get("pixels"), batch.get("image_tokens"), batch.get("text_ids")
        )
        v = self.velocity(ctx, a_t, t)
        flow = (v - (a1 - a0)).square().mean()
        logs = {"loss": float(flow.detach())}
        if self.object_head is None or "object_pos" not in batch:
            return flow, logs
        # the image token follows the state tokens
        object_loss = self.object_loss(ctx[:, self.config.obs_tokens], batch["object_pos"])
        logs["object_loss"] = float(object_loss.detach())
        return flow + object_loss, logs

    def flow_loss(
        self,
        obs: torch.Tensor,
        pseudo_label: torch.Tensor,
        t: torch.Tensor,
        noise: torch.Tensor,
        pixels: torch.Tensor | None = None,
        block: int | None = REPLAY_BLOCK,
    ) -> torch.Tensor:
        """Per-sample flow-matching loss against a given chunk (the Diff baseline).

        Args:
            obs: ``[B, O]`` raw observations.
            pseudo_label: ``[B, H, D]`` raw chunks (e.g. the policy's own prediction).
            t: ``[B, n]`` flow times; noise: ``[B, n, H, D]`` prior noises (normalised units).
            pixels: ``[B, S, S, 3]`` images, for a policy with an image encoder.
            block: velocity evaluations per forward pass (whole observations: at least one
                observation's ``n``); None: all ``B * n`` in one pass. The same values, bit
                for bit, for any block (see :data:`REPLAY_BLOCK`).

        Returns:
            ``[B]`` mean squared velocity error over the n samples.
        """
        from vlafail_rl.detectors.baselines import diff_scores

        _check_block(block)
        b, n = t.shape
        ctx = self._context(obs, pixels)  # once per observation, shared by its n samples
        a1 = self.normalizer.normalize_action(pseudo_label)
        per = b if block is None else max(1, block // max(n, 1))  # observations per pass
        if per >= b or pseudo_label.shape[0] != b or tuple(noise.shape[:2]) != (b, n):
            # one pass (where diff_scores names any shape mismatch)
            rep = ctx.repeat_interleave(n, dim=0)

            def velocity_fn(a_t: torch.Tensor, tt: torch.Tensor) -> torch.Tensor:
                flat = a_t.reshape(b * n, *a_t.shape[2:])
                return self.velocity(rep, flat, tt.reshape(-1)).reshape(a_t.shape)

            return diff_scores(velocity_fn, a1, t, noise)
        # the time conditioning of all b * n evaluations at once, as the one pass computes it
        time = self._time(t.reshape(-1))

        def loss(i: int, j: int) -> torch.Tensor:
            part = ctx[i:j].repeat_interleave(n, dim=0)
            cond = time[i * n : j * n]

            def velocity_fn(a_t: torch.Tensor, tt: torch.Tensor) -> torch.Tensor:
                flat = a_t.reshape((j - i) * n, *a_t.shape[2:])
                return self.action_out(self._features_at(part, flat, cond)).reshape(a_t.shape)

            return diff_scores(velocity_fn, a1[i:j], t[i:j], noise[i:j])

        return torch.cat([loss(i, min(i + per, b)) for i in range(0, b, per)])

    @torch.no_grad()
    def predict_action_chunk(
        self,
        obs: torch.Tensor,
        noise: NoiseMode = "random",
        pixels: torch.Tensor | None = None,
        return_features: bool = False,
        generator: torch.Generator | None = None,
        initial_noise: torch.Tensor | None = None,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Samples a chunk ``[B, H, D]`` (raw units) with K Euler steps.

        With ``return_features`` also returns the LLMD features ``[B, H, F]`` (t = 0, ``a0*``):
        free in ``fixed`` mode (the first step computes them), one extra batched half-pass in
        ``parallel`` mode, and a separate pass in ``random`` mode. ``initial_noise``
        ``[B, H, D]`` (normalised units) replaces the random start of the ``random`` and
        ``parallel`` modes.
        """
        if noise not in _NOISE_MODES:
            raise ValueError(f"noise must be one of {_NOISE_MODES}, got {noise!r}")
        self._check_obs(obs)
        c = self.config
        b = obs.shape[0]
        ctx = self._context(obs, pixels)
        fixed = self.fixed_noise.expand(b, -1, -1)
        if noise == "fixed":
            a = fixed.clone()
        elif initial_noise is not None:
            if tuple(initial_noise.shape) != (b, c.chunk_length, c.action_dim):
                raise ValueError(
                    f"initial_noise must have shape {(b, c.chunk_length, c.action_dim)}, got "
                    f"{tuple(initial_noise.shape)}"
                )
            a = initial_noise.to(obs.device, torch.float32).clone()
        else:
            a = torch.randn(b, c.chunk_length, c.action_dim, generator=generator, device=obs.device)
        dt = 1.0 / c.flow_steps
        features = None
        for k in range(c.flow_steps):
            t = torch.full((b,), k * dt, device=obs.device)
            if k == 0 and noise == "parallel" and return_features:
                f = self._features(torch.cat([ctx, ctx]), torch.cat([a, fixed]), torch.cat([t, t]))
                v = self.action_out(f[:b])
                features = f[b:]
            else:
                f = self._features(ctx, a, t)
                v = self.action_out(f)
                if k == 0 and noise == "fixed":
                    features = f
            a = a + dt * v
        chunk = self.normalizer.unnormalize_action(a)
        if not return_features:
            return chunk
        if features is None:
            features = self.last_layer_features(obs, pixels)
        return chunk, features

    @torch.no_grad()
    def select_action(self, obs: torch.Tensor, noise: NoiseMode = "random") -> torch.Tensor:
        """One action ``[B, D]``: re-queries every R steps, executing each chunk's first R."""
        if not self._queue:
            chunk = self.predict_action_chunk(obs, noise=noise)
            self._queue = list(chunk[:, : self.config.executed].unbind(1))
        return self._queue.pop(0)

    # ------------------------------------------------------------------ detector API
    @torch.no_grad()
    def last_layer_features(
        self,
        obs: torch.Tensor,
        pixels: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """LLMD features ``f*(o) = f(o, t=0, a0*)``: ``[B, O]`` -> ``[B, H, F]``.

        ``noise`` (``[H, D]`` or ``[B, H, D]``) replaces ``a0*``, e.g. another seed's.
        """
        self._check_obs(obs)
        b = obs.shape[0]
        t = torch.zeros(b, device=obs.device)
        a0 = self.fixed_noise if noise is None else noise.to(self.fixed_noise)
        return self._features(self._context(obs, pixels), a0.expand(b, -1, -1), t)

    def with_noise_seed(self, noise_seed: int) -> FlowPolicy:
        """A copy of this policy whose fixed prior noise ``a0*`` is drawn from ``noise_seed``.

        The weights are shared in value (copied); only ``a0*`` and ``config.noise_seed``
        change. Used to repeat LLMD over several ``a0*`` on the same rollouts.

        Example:
            >>> from vlafail_rl.policies import Normalizer
            >>> cfg = FlowPolicyConfig(obs_dim=3, action_dim=2, width=16, heads=2,
            ...     chunk_length=4, executed=2)
            >>> p = FlowPolicy(cfg, Normalizer.fit(torch.randn(8, 3), torch.randn(8, 2)))
            >>> q = p.with_noise_seed(5)
            >>> q.config.noise_seed, bool((q.fixed_noise == p.fixed_noise).all())
            (5, False)
        """
        import copy
        from dataclasses import replace

        other = copy.deepcopy(self)
        other.config = replace(self.config, noise_seed=int(noise_seed))
        gen = torch.Generator().manual_seed(int(noise_seed))
        noise = torch.randn(self.config.chunk_length, self.config.action_dim, generator=gen)
        other.fixed_noise.copy_(noise.to(self.fixed_noise))
        return other

    @torch.no_grad()
    def sample_chunks(
        self,
        obs: torch.Tensor,
        n: int,
        pixels: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        block: int | None = REPLAY_BLOCK,
    ) -> torch.Tensor:
        """``n`` random samples per observation, ``[B, n, H, D]`` (for ACE and STAC).

        The ``B * n`` prior noises are drawn from ``generator`` in one call, as one
        :meth:`predict_action_chunk` over the repeated observations would draw them, and each
        Euler step's network pass runs ``block`` samples at a time (None: all in one). The
        chunks are those of that one :meth:`predict_action_chunk`, bit for bit, for any block
        (see :data:`REPLAY_BLOCK`).
        """
        _check_block(block)
        self._check_obs(obs)
        c = self.config
        b = obs.shape[0]
        rows = b * n
        rep = obs.repeat_interleave(n, dim=0)
        pix = None if pixels is None else pixels.repeat_interleave(n, dim=0)
        if block is None or rows <= block:
            chunks = self.predict_action_chunk(rep, noise="random", pixels=pix, generator=generator)
            return chunks.reshape(b, n, *chunks.shape[1:])
        # predict_action_chunk(rep, "random")'s Euler loop, each step's network pass in blocks
        # of rows; the encoder and the time conditioning over all rows, as one pass has them
        ctx = self._context(rep, pix)
        a = torch.randn(rows, c.chunk_length, c.action_dim, generator=generator, device=obs.device)
        dt = 1.0 / c.flow_steps
        for k in range(c.flow_steps):
            time = self._time(torch.full((rows,), k * dt, device=obs.device))
            nxt = torch.empty_like(a)
            for i in range(0, rows, block):
                j = min(i + block, rows)
                v = self.action_out(self._features_at(ctx[i:j], a[i:j], time[i:j]))
                nxt[i:j] = a[i:j] + dt * v
            a = nxt
        chunks = self.normalizer.unnormalize_action(a)
        return chunks.reshape(b, n, *chunks.shape[1:])
