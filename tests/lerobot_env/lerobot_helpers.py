"""Tiny LeRobot policies and batches for the tests of this folder (LeRobot environment)."""

from __future__ import annotations

import importlib

import torch

STATE, ACTION, SIDE = 9, 4, 64
INSTRUCTIONS = ["pick up the red cube", "push the cube to the goal"]


def tiny_smolvla(folder, **overrides):
    """A tiny SmolVLA checkpoint folder of this folder's sizes, built offline by the package's
    own builder (``overrides``: its other settings, e.g. ``patch_size``)."""
    from vlafail_rl.policies.lerobot_tiny import build_tiny_smolvla

    settings = dict(image_size=SIDE, chunk_size=8, executed=4) | overrides
    return build_tiny_smolvla(
        folder, state_dim=STATE, action_dim=ACTION, instructions=INSTRUCTIONS, **settings
    )


def tiny_pi(kind: str, monkeypatch, **config):
    """A tiny, randomly initialised pi0 or pi05 built in this process from lerobot's classes.

    lerobot 0.7.1 builds PaliGemma from two named Gemma variants (2B and 300M) and a full
    SigLIP: both are swapped for tiny ones through ``monkeypatch`` (its Gemma lookup and the
    vision config), and the image projector is resized to the tiny width. Only this process
    sees the patch, so these policies are tested in-process, not through a checkpoint.
    """
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast
    from transformers.models.auto import CONFIG_MAPPING

    modeling = importlib.import_module(f"lerobot.policies.{kind}.modeling_{kind}")
    configuration = importlib.import_module(f"lerobot.policies.{kind}.configuration_{kind}")
    tiny = modeling.GemmaConfig(
        width=64, depth=2, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=32
    )
    monkeypatch.setattr(modeling, "get_gemma_config", lambda variant: tiny)
    paligemma = CONFIG_MAPPING["paligemma"]

    def small_paligemma(*args, **kwargs):
        cfg = paligemma(*args, **kwargs)
        v = cfg.vision_config
        v.hidden_size, v.num_hidden_layers, v.num_attention_heads, v.patch_size = 32, 1, 2, 16
        return cfg

    monkeypatch.setattr(
        modeling, "CONFIG_MAPPING", {"gemma": CONFIG_MAPPING["gemma"], "paligemma": small_paligemma}
    )
    words = ["<pad>", "<unk>", *sorted({w for s in INSTRUCTIONS for w in s.split()})]
    tk = Tokenizer(models.WordLevel(vocab={w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    tk.pre_tokenizer = pre_tokenizers.Whitespace()
    tok_dir = config.pop("tok_dir")
    PreTrainedTokenizerFast(
        tokenizer_object=tk, unk_token="<unk>", pad_token="<pad>"
    ).save_pretrained(tok_dir)
    cls = next(
        getattr(configuration, n)
        for n in dir(configuration)
        if n.endswith("Config") and n.lower() == f"{kind}config"
    )
    features = config.pop(
        "input_features",
        {
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
            "observation.images.base": PolicyFeature(FeatureType.VISUAL, (3, SIDE, SIDE)),
        },
    )
    cfg = cls(
        chunk_size=8,
        n_action_steps=4,
        image_resolution=(SIDE, SIDE),
        text_tokenizer_name=str(tok_dir),
        device="cpu",
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION,))},
        **config,
    )
    torch.manual_seed(0)
    policy = get_policy_class(kind)(cfg)
    name = next(n for n, _ in policy.named_modules() if n.endswith("multi_modal_projector.linear"))
    owner = policy.get_submodule(name.rsplit(".", 1)[0])
    owner.linear = torch.nn.Linear(owner.linear.in_features, tiny.width)
    stats = {
        key: {
            "mean": torch.zeros(n),
            "std": torch.ones(n),
            "q01": -torch.ones(n),
            "q99": torch.ones(n),
        }
        for key, n in (("observation.state", STATE), ("action", ACTION))
    }
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    return policy.eval(), pre, post


def batch(b: int = 2, seed: int = 0):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(b, STATE, generator=g),
            "pixels": torch.randint(0, 256, (b, SIDE, SIDE, 3), generator=g, dtype=torch.uint8),
        },
        [b],
    )
