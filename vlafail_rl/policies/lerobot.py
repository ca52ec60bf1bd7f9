"""LeRobot's flow-matching VLAs (pi0, pi05, SmolVLA) as :class:`ChunkedPolicy` objects.

Tested against lerobot 0.7.1. lerobot is not a dependency of vlafail and cannot share the
simulator's environment (it needs Python >= 3.12 and numpy >= 2, ManiSkill's motion planner
numpy < 2): it lives in a second environment (``make setup`` builds ``.venv-lerobot``), where
``vlafail serve --ckpt <LeRobot folder>`` serves it to collection in the main one. This module
imports lerobot only when a policy is built.

What the adapter relies on (lerobot 0.7.1):

- ``predict_action_chunk(batch, *, noise=None)`` (noise keyword-only) with noise in the
  normalised, padded action space ``(B, chunk_size, max_action_dim)``;
- the expert's last projection ``policy.model.action_out_proj`` (input ``[B, chunk_size,
  width]``) is called ``num_inference_steps`` / ``num_steps`` times per chunk, the first time on
  the given noise at LeRobot's t = 1, the paper's t = 0: LLMD taps that call;
- normalisation and tokenisation live in the processors (``make_pre_post_processors``), which
  take LeRobot frames: ``observation.state``, ``observation.images.<camera>`` (float, channels
  first, in [0, 1]) and ``task`` (the instruction);
- the three policies refuse a batch without any camera image, so the adapter needs one camera
  feature.

A LeRobot checkpoint folder gets a small sidecar, ``vlafail.json``: the instruction, the
executed actions per query (R < H, for ACC), the prior noise's seed and which camera feature
the env's task camera feeds (:func:`write_sidecar`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from vlafail_rl.policies.tap import FeatureTap, find_module

__all__ = [
    "LEROBOT_TESTED",
    "LEROBOT_TYPES",
    "SIDECAR",
    "LeRobotChunkedPolicy",
    "is_lerobot_checkpoint",
    "lerobot_fingerprint",
    "load_lerobot_policy",
    "write_sidecar",
]

LEROBOT_TYPES = ("pi0", "pi05", "smolvla")
"""The LeRobot policy types the adapter serves (``"type"`` in a checkpoint's config.json)."""
LEROBOT_TESTED = "0.7.1"
"""The lerobot release the adapter's tests ran against."""
SIDECAR = "vlafail.json"
_TAP = "model.action_out_proj"
_MEMORY_OPTIONS = ("use_visual_memory", "use_proprioceptive_memory")
_FINGERPRINTED = ("config.json", "model.safetensors", SIDECAR)
_FINGERPRINTED_PREFIXES = ("policy_preprocessor", "policy_postprocessor", "tokenizer/", "vlm/")


class LeRobotChunkedPolicy:
    """A LeRobot pi0 / pi05 / SmolVLA policy through vlafail's ``ChunkedPolicy`` protocol.

    Args:
        policy: the LeRobot policy (``PI0Policy``, ``PI05Policy``, ``SmolVLAPolicy``).
        preprocessor, postprocessor: its processors (``make_pre_post_processors``).
        instruction: the task instruction every query carries (:meth:`set_instruction`).
        executed: actions executed per query, ``1 <= R < chunk_size``.
        camera: the camera feature the env's task camera feeds (default: the first one).
        noise_seed: the seed of ``a0*`` (``torch.Generator().manual_seed``).
        obs_mode: the env observations it was trained on: ``"rgb"`` (the robot's own state)
            or ``"rgb+state"`` (the full state vector, object poses included); collection
            and evaluation build their envs so (:func:`~vlafail_rl.policies.obs_mode_of`).
        source: how errors name the policy (its folder).

    Raises:
        ValueError: naming what was expected, for a policy without a camera feature, without
            ``model.action_out_proj``, with a memory option or ``compile_model`` on, an
            ``executed`` outside ``[1, chunk_size)``, or an instruction its tokenizer cannot
            encode.
    """

    in_keys = ("observation", "pixels")

    def __init__(
        self,
        policy: Any,
        preprocessor: Any,
        postprocessor: Any,
        *,
        instruction: str,
        executed: int,
        camera: str | None = None,
        noise_seed: int = 0,
        obs_mode: str = "rgb",
        source: str = "the LeRobot policy",
    ) -> None:
        from vlafail_rl.envs.obs_modes import has_images

        if not has_images(obs_mode):
            raise ValueError(
                f"obs_mode={obs_mode!r} for {source}: a LeRobot VLA reads camera images, so "
                "'rgb' or 'rgb+state'"
            )
        cfg = policy.config
        kind = getattr(cfg, "type", type(policy).__name__)
        cameras = list(getattr(cfg, "image_features", None) or [])
        if not cameras:
            raise ValueError(
                f"{source} ({kind}) has no camera feature: pi0, pi05 and SmolVLA refuse a batch "
                "without an image, so vlafail feeds the task camera as one "
                "'observation.images.<name>' input feature; add one to input_features"
            )
        camera = camera or cameras[0]
        if camera not in cameras:
            raise ValueError(f"{source} has no camera feature {camera!r}; it has {cameras}")
        if "observation.state" not in (cfg.input_features or {}):
            raise ValueError(f"{source} ({kind}) has no 'observation.state' input feature")
        for option in _MEMORY_OPTIONS:
            if getattr(cfg, option, False):
                raise ValueError(
                    f"{source} ({kind}) has {option}=True: that memory keeps every observation "
                    "it is given, and vlafail queries a policy more than once per observation "
                    "(the chunk, its LLMD features, the baselines' samples); set it to False"
                )
        if getattr(cfg, "compile_model", False):
            raise ValueError(
                f"{source} has compile_model=True: compiled code bypasses the hook that reads "
                "the LLMD features; set it to False"
            )
        try:
            find_module(policy, _TAP)
        except ValueError as err:
            raise ValueError(
                f"{source} ({kind}) has no {_TAP!r}, the expert's output projection whose "
                f"input LLMD reads ({err})"
            ) from None
        h = int(cfg.chunk_size)
        if not 1 <= int(executed) < h:
            raise ValueError(
                f"executed={executed} for {source}: ACC needs 1 <= executed < chunk_size = {h}"
            )
        self.module = policy.eval()
        self.pre, self.post = preprocessor, postprocessor
        self.source, self.kind, self.camera = source, kind, camera
        self.chunk_length = h
        self.executed = int(executed)
        self.action_dim = int(cfg.output_features["action"].shape[0])
        self.noise_shape = (h, int(cfg.max_action_dim))
        self.feature_dim = int(find_module(policy, _TAP).in_features)
        self.obs_dim = int(cfg.input_features["observation.state"].shape[0])
        side = tuple(cfg.input_features[camera].shape[-2:])
        if side[0] == side[1]:
            self.image_size = int(side[0])
        self.noise_seed = int(noise_seed)
        self.obs_mode = obs_mode
        gen = torch.Generator().manual_seed(self.noise_seed)
        self.prior_noise = torch.randn(*self.noise_shape, generator=gen)
        self.device = next(policy.parameters()).device
        self.tap = FeatureTap(policy, _TAP, tokens=h)
        self.instruction = ""
        self.set_instruction(instruction)

    # -- the instruction -------------------------------------------------------------------
    def _tokenizer(self) -> Any:
        for step in getattr(self.pre, "steps", []):
            tok = getattr(step, "input_tokenizer", None)
            if tok is not None:
                return tok
        return None

    def set_instruction(self, instruction: str) -> None:
        """Sets the instruction of every later query, checked against the tokenizer.

        Raises:
            ValueError: for a non-string, or words the tokenizer maps to its unknown token.
        """
        if not isinstance(instruction, str):
            raise ValueError(f"an instruction is a string, got {instruction!r}")
        tok = self._tokenizer()
        unk = getattr(tok, "unk_token_id", None)
        if tok is not None and unk is not None and instruction.strip():
            unknown = [w for w in instruction.split() if unk in tok(w)["input_ids"]]
            if unknown:
                raise ValueError(
                    f"the tokenizer of {self.source} cannot encode {unknown} in instruction "
                    f"{instruction!r} (they map to its unknown token {tok.unk_token!r}); use "
                    "the words it was trained with"
                )
        self.instruction = instruction

    # -- frames ----------------------------------------------------------------------------
    def to_frame(self, batch: TensorDictBase) -> dict[str, Any]:
        """vlafail's batch (``observation`` ``[B, O]``, ``pixels`` ``[B, S, S, 3]`` uint8) as
        the raw LeRobot frame the preprocessor takes: a smaller observation zero-padded to the
        policy's state size, images brought to its camera side by
        :func:`~vlafail_rl.policies.module.resize_pixels` (as demos store them)."""
        obs = batch.get("observation").float()
        if obs.shape[-1] != self.obs_dim:
            if obs.shape[-1] > self.obs_dim:
                raise ValueError(
                    f"observations of size {obs.shape[-1]} for {self.source}, whose "
                    f"observation.state has {self.obs_dim}"
                )
            # a task with a smaller state than the policy's largest: zero-padded at the end,
            # as vlafail_rl.data.lerobot_dataset writes its frames
            obs = torch.nn.functional.pad(obs, (0, self.obs_dim - obs.shape[-1]))
        pixels = batch.get("pixels")
        size = getattr(self, "image_size", None)
        if size and pixels.dtype == torch.uint8 and pixels.shape[-2] != size:
            # the camera's side to the policy's with the resize the demos were stored with, so
            # run-time images are the training images (LeRobot would resize otherwise)
            from vlafail_rl.policies.module import resize_pixels

            pixels = resize_pixels(pixels, size)
        if pixels.dtype == torch.uint8:
            images = pixels.permute(0, 3, 1, 2).float() / 255.0
        else:
            images = pixels.permute(0, 3, 1, 2).float()
        b = obs.shape[0]
        return {"observation.state": obs, self.camera: images, "task": [self.instruction] * b}

    def _noise(self, noise: torch.Tensor | None, b: int) -> torch.Tensor:
        noise = self.prior_noise.expand(b, *self.noise_shape) if noise is None else noise
        if tuple(noise.shape) != (b, *self.noise_shape):
            raise ValueError(
                f"noise of shape {tuple(noise.shape)} for {b} queries of {self.source}; "
                f"expected {(b, *self.noise_shape)}"
            )
        return noise.to(self.device, torch.float32)

    # -- the protocol ----------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(
        self, batch: TensorDictBase, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        b = int(batch.batch_size[0])
        if noise is None:  # drawn here, from torch's generator: the caller's seeds hold
            noise = torch.randn(b, *self.noise_shape)
        frame = self.pre(self.to_frame(batch))
        chunk = self.module.predict_action_chunk(frame, noise=self._noise(noise, b))
        return self.post(chunk).float().cpu()

    @torch.no_grad()
    def llmd_features(
        self, batch: TensorDictBase, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        frame = self.pre(self.to_frame(batch))
        noise = self._noise(noise, int(batch.batch_size[0]))
        # one expert call: the tap ends sampling after the first denoising step
        _, features = self.tap.run(self.module.predict_action_chunk, frame, noise=noise, stop=True)
        return features.cpu()

    @torch.no_grad()
    def predict_with_features(
        self, batch: TensorDictBase, noise: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b = int(batch.batch_size[0])
        noise = self._noise(noise, b)
        if not torch.equal(noise, self._noise(None, b)):
            return self.predict_action_chunk(batch, noise), self.llmd_features(batch)
        chunk, features = self.tap.run(self.predict_action_chunk, batch, noise)  # from a0*
        return chunk, features.cpu()

    def __repr__(self) -> str:
        return f"LeRobotChunkedPolicy({self.kind}, {self.source})"


def is_lerobot_checkpoint(doc: Mapping[str, Any]) -> bool:
    """Whether a checkpoint's config.json is a LeRobot policy the adapter serves."""
    return "format" not in doc and doc.get("type") in LEROBOT_TYPES


def lerobot_fingerprint(path: str | Path) -> str:
    """A digest of what determines a LeRobot checkpoint's outputs: config, weights, processors
    (normalisation, tokenizer), the SmolVLA backbone config and the sidecar; files written
    later beside them (LLMD statistics, thresholds) are not part of it."""
    path = Path(path)
    h = hashlib.sha256(b"lerobot")
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        rel = f.relative_to(path).as_posix()
        if rel in _FINGERPRINTED or rel.startswith(_FINGERPRINTED_PREFIXES):
            h.update(rel.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


def write_sidecar(
    path: str | Path,
    instruction: str,
    executed: int,
    noise_seed: int = 0,
    camera: str | None = None,
    obs_mode: str = "rgb",
) -> Path:
    """Writes ``vlafail.json`` into a LeRobot checkpoint folder (what the protocol needs that
    LeRobot's files do not say: the instruction, R, the seed of ``a0*``, the camera and the
    observation mode of the demos it was trained on)."""
    from vlafail_rl._io import atomic_write_text

    doc: dict[str, Any] = {"instruction": instruction, "executed": int(executed)}
    doc["noise_seed"] = int(noise_seed)
    if camera is not None:
        doc["camera"] = camera
    doc["obs_mode"] = obs_mode
    return atomic_write_text(Path(path) / SIDECAR, json.dumps(doc, indent=2) + "\n")


def load_lerobot_policy(
    path: str | Path, device: str = "cpu"
) -> tuple[LeRobotChunkedPolicy, dict[str, Any]]:
    """Loads a LeRobot pi0 / pi05 / SmolVLA folder (``save_pretrained`` with its processors)
    and its ``vlafail.json`` as a :class:`LeRobotChunkedPolicy`.

    Raises:
        RuntimeError: where lerobot is not installed (it runs in ``.venv-lerobot``), saying
            to serve the folder from there.
        ValueError: naming the file, for a folder that is not one of these policies or has no
            sidecar, and every refusal of :class:`LeRobotChunkedPolicy`.
    """
    from vlafail_rl._io import read_json

    path = Path(path)
    doc = read_json(path / "config.json", "LeRobot policy config")
    if not is_lerobot_checkpoint(doc):
        raise ValueError(
            f"{path / 'config.json'} has type {doc.get('type')!r}; vlafail serves LeRobot "
            f"types {list(LEROBOT_TYPES)}"
        )
    side = read_json(path / SIDECAR, "vlafail sidecar") if (path / SIDECAR).is_file() else None
    if side is None or not isinstance(side.get("instruction"), str):
        raise ValueError(
            f"{path} has no {SIDECAR} with an 'instruction': write one with "
            "vlafail_rl.policies.lerobot.write_sidecar(path, instruction, executed)"
        )
    try:
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    except ImportError as err:  # a RuntimeError: the CLI prints it as one line
        raise RuntimeError(
            f"{path} is a LeRobot {doc['type']} checkpoint, but lerobot is not installed here "
            f"({err}); serve it from the LeRobot environment: .venv-lerobot/bin/vlafail serve "
            f"--ckpt {path}"
        ) from None
    cfg = PreTrainedConfig.from_pretrained(str(path))
    vlm = getattr(cfg, "vlm_model_name", None)
    if isinstance(vlm, str) and not Path(vlm).is_absolute() and (path / vlm).is_dir():
        cfg.vlm_model_name = str(path / vlm)  # a backbone config kept inside the folder
    elif isinstance(vlm, str) and not Path(vlm).is_dir() and (path / "vlm").is_dir():
        cfg.vlm_model_name = str(path / "vlm")  # built elsewhere, then moved with the folder
    cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(str(path), config=cfg)
    pre, post = make_pre_post_processors(
        cfg,
        pretrained_path=str(path),
        preprocessor_overrides={"device_processor": {"device": device}},
    )
    executed = int(side.get("executed", max(1, int(cfg.chunk_size) // 2)))
    chunked = LeRobotChunkedPolicy(
        policy.to(device),
        pre,
        post,
        instruction=side["instruction"],
        executed=executed,
        camera=side.get("camera"),
        noise_seed=int(side.get("noise_seed", 0)),
        obs_mode=str(side.get("obs_mode", "rgb")),
        source=str(path),
    )
    return chunked, {"fingerprint": lerobot_fingerprint(path), "lerobot_type": cfg.type}
