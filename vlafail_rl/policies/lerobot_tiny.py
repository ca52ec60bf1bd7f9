"""Tiny, randomly initialised LeRobot SmolVLA checkpoints, built offline.

The model hub is out of reach on many machines (ours included), so neither pretrained weights
nor SmolVLM's config, processor or tokenizer can be downloaded. :func:`build_tiny_smolvla`
builds everything from lerobot's and transformers' own classes instead: a word-level
tokenizer over the given instructions (with an unknown-word token), a shrunken SmolVLM config
and processor kept in the checkpoint's ``vlm/`` folder, a ``SmolVLAPolicy`` on it, its
processors with the given normalisation statistics, and vlafail's sidecar. The folder loads
with ``SmolVLAPolicy.from_pretrained`` and ``make_pre_post_processors`` like any LeRobot
checkpoint (through :func:`vlafail_rl.policies.lerobot.load_lerobot_policy`), and is the
starting point of a CPU fine-tune. Needs lerobot (``.venv-lerobot``).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from vlafail_rl.policies.lerobot import write_sidecar

__all__ = ["build_tiny_smolvla", "instruction_vocabulary"]

_SPECIALS = (
    "<pad>",
    "<unk>",
    "<fake_token_around_image>",
    "<global-img>",
    "<image>",
    "<end_of_utterance>",
)


def instruction_vocabulary(instructions: Sequence[str]) -> list[str]:
    """The words of ``instructions`` as a word-level tokenizer splits them (sorted)."""
    words: set[str] = set()
    for text in instructions:
        words.update(re.findall(r"\w+|[^\w\s]", text))
    return sorted(words)


def build_tiny_smolvla(
    folder: str | Path,
    *,
    state_dim: int,
    action_dim: int,
    instructions: Sequence[str],
    instruction: str | None = None,
    image_size: int = 64,
    chunk_size: int = 16,
    executed: int = 8,
    width: int = 64,
    layers: int = 2,
    patch_size: int = 16,
    stats: Mapping[str, Mapping[str, torch.Tensor]] | None = None,
    camera: str = "observation.images.base",
    noise_seed: int = 0,
    seed: int = 0,
) -> Path:
    """Writes a tiny SmolVLA checkpoint to ``folder`` and returns it.

    Args:
        state_dim, action_dim: the env's observation and action sizes.
        instructions: every instruction the policy will see (the vocabulary).
        instruction: the sidecar's instruction (default: the first).
        image_size: the camera side the policy takes (square, a multiple of 2 x
            ``patch_size``: SmolVLM's pixel shuffle merges 2 x 2 patches into one token).
        patch_size: the vision tower's patch side; the policy sees
            ``(image_size / patch_size) ** 2 / 4`` image tokens.
        stats: normalisation statistics (``{"observation.state": {"mean", "std"}, "action":
            {...}}``); default zero mean, unit std.
        seed: the weights' seed.
    """
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast
    from transformers.models.smolvlm import (
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
    )
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    if patch_size < 1 or image_size % (2 * patch_size):
        raise ValueError(
            f"image_size must be a multiple of 2 x patch_size (SmolVLM merges 2 x 2 patches), "
            f"got image_size={image_size}, patch_size={patch_size}"
        )
    if not instructions:
        raise ValueError("a tiny SmolVLA needs at least one instruction for its vocabulary")
    folder = Path(folder)
    vlm = folder / "vlm"
    vlm.mkdir(parents=True, exist_ok=True)
    vocab = {w: i for i, w in enumerate([*_SPECIALS, *instruction_vocabulary(instructions)])}
    words = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    words.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=words,
        unk_token="<unk>",
        pad_token="<pad>",
        extra_special_tokens={
            "fake_image_token": "<fake_token_around_image>",
            "global_image_token": "<global-img>",
            "image_token": "<image>",
            "end_of_utterance_token": "<end_of_utterance>",
        },
    )
    heads = max(1, width // 16)
    SmolVLMConfig(
        text_config={
            "model_type": "llama",
            "hidden_size": width,
            "intermediate_size": 2 * width,
            "num_hidden_layers": layers,
            "num_attention_heads": heads,
            "num_key_value_heads": max(1, heads // 2),
            "head_dim": 16,
            "vocab_size": len(vocab),
            "max_position_embeddings": 512,
            "pad_token_id": 0,
        },
        vision_config={
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 1,
            "num_attention_heads": 2,
            "image_size": image_size,
            "patch_size": patch_size,
        },
        scale_factor=2,
        image_token_id=vocab["<image>"],
        vocab_size=len(vocab),
    ).save_pretrained(vlm)
    seq = (image_size // patch_size) ** 2 // 4
    SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=seq,
    ).save_pretrained(vlm)
    config = SmolVLAConfig(
        vlm_model_name=str(vlm),
        load_vlm_weights=False,
        chunk_size=chunk_size,
        n_action_steps=executed,
        num_vlm_layers=layers,
        # SmolVLA zero-pads the state to max_state_dim (32 by default) before projecting it:
        # a larger state (PickCube's full state vector has 42 entries) needs a larger one
        max_state_dim=max(32, int(state_dim)),
        resize_imgs_with_padding=(image_size, image_size),
        device="cpu",
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (state_dim,)),
            camera: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
    )
    torch.manual_seed(seed)
    policy = SmolVLAPolicy(config)
    if stats is None:
        stats = {
            "observation.state": {"mean": torch.zeros(state_dim), "std": torch.ones(state_dim)},
            "action": {"mean": torch.zeros(action_dim), "std": torch.ones(action_dim)},
        }
    pre, post = make_pre_post_processors(
        config, dataset_stats={k: dict(v) for k, v in stats.items()}
    )
    policy.config.vlm_model_name = "vlm"  # inside the folder: the checkpoint moves as one
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    write_sidecar(folder, instruction or instructions[0], executed, noise_seed, camera)
    return folder
