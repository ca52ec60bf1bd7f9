"""The instruction tokenizer and the instruction field of the observation."""

from __future__ import annotations

import pytest
import torch

from vlafail_rl.envs.instructions import TASK_INSTRUCTIONS
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer
from vlafail_rl.policies.text import (
    INSTRUCTION_BYTES,
    PAD,
    UNK,
    Conditioning,
    WordTokenizer,
    decode_bytes,
    encode_bytes,
    split_words,
)

TRAIN = [t for texts in TASK_INSTRUCTIONS.values() for t in texts]


def test_tokenizer_is_deterministic_in_its_input_set():
    a = WordTokenizer.build(TRAIN, 16)
    b = WordTokenizer.build(list(reversed(TRAIN)) + TRAIN[:3], 16)
    assert a == b
    assert a.vocabulary == tuple(sorted({w for t in TRAIN for w in t.split()}))
    for text in TRAIN:
        assert a.encode(text) == b.encode(text)


def test_known_words_get_their_ids_and_unknown_words_the_unknown_token():
    tok = WordTokenizer(("cube", "pick", "the", "up"), max_words=6)
    # ids from 2 in vocabulary order; 0 pads, 1 is unknown
    assert tok.encode("pick up the blue cube") == [3, 5, 4, UNK, 2, PAD]
    assert tok.unknown_words("pick up the blue cube") == ["blue"]
    assert tok.encode("") == [PAD] * 6
    assert tok.vocab_size == 6
    # brute force: each word looked up in the vocabulary list by position
    words = split_words("The CUBE, pick it")
    want = [tok.vocabulary.index(w) + 2 if w in tok.vocabulary else UNK for w in words]
    assert tok.encode("The CUBE, pick it")[: len(words)] == want


def test_an_instruction_longer_than_the_encoder_is_refused_naming_it():
    tok = WordTokenizer.build(TRAIN, 4)
    with pytest.raises(
        ValueError, match=r"'pick up the red cube' has 5 words, more than .*max_words=4"
    ):
        tok.encode("pick up the red cube")


def test_bad_vocabularies_are_refused():
    with pytest.raises(ValueError, match="twice"):
        WordTokenizer(("a", "a"), 4)
    with pytest.raises(ValueError, match="single lower-case words"):
        WordTokenizer(("Red cube",), 4)
    with pytest.raises(ValueError, match="max_words must be a positive int, got 0"):
        WordTokenizer(("a",), 0)


def test_bytes_round_trip_and_refusals():
    for text in ["", "pick up the cube", "über den würfel"]:
        field = encode_bytes(text)
        assert field.shape == (INSTRUCTION_BYTES,) and field.dtype == torch.float32
        assert decode_bytes(field) == text
    with pytest.raises(ValueError, match="more than the observation's instruction field"):
        encode_bytes("x" * (INSTRUCTION_BYTES + 1))
    with pytest.raises(ValueError, match="not bytes"):
        decode_bytes(torch.full((INSTRUCTION_BYTES,), 0.5))


def test_encode_fields_equals_encoding_each_row():
    tok = WordTokenizer.build(TRAIN, 16)
    texts = ["push the cube to the goal region", "", "push the cube to the goal region", "zz"]
    fields = torch.stack([encode_bytes(t) for t in texts])
    assert torch.equal(tok.encode_fields(fields), tok.encode_batch(texts))


def test_conditioning_pads_the_state_and_appends_the_instruction():
    c = Conditioning(5)
    out = c.observation(torch.arange(6.0).reshape(2, 3), "go")
    assert out.shape == (2, 5 + INSTRUCTION_BYTES)
    assert out[:, :5].tolist() == [[0, 1, 2, 0, 0], [3, 4, 5, 0, 0]]
    assert decode_bytes(out[1, 5:]) == "go"
    with pytest.raises(ValueError, match=r"state of 6 dimensions is larger than .* state_dim"):
        c.observation(torch.zeros(6), "go")


def _policy(vocabulary=("cube", "pick", "push", "the")):
    cfg = FlowPolicyConfig(
        obs_dim=4 + INSTRUCTION_BYTES,
        action_dim=2,
        width=16,
        depth=1,
        heads=2,
        chunk_length=4,
        executed=2,
        vocabulary=vocabulary,
        max_words=5,
    )
    torch.manual_seed(0)
    return FlowPolicy(cfg, Normalizer.fit(torch.randn(20, 4), torch.randn(20, 2)))


def test_the_policy_reads_the_instruction_from_the_observation():
    policy = _policy().eval()
    state = torch.randn(3, 4)
    c = Conditioning(4)
    pick = c.observation(state, "pick the cube")
    push = c.observation(state, "push the cube")
    f_pick, f_push = policy.last_layer_features(pick), policy.last_layer_features(push)
    assert not torch.allclose(f_pick, f_push)
    # the bytes decode to the same ids training passes as text_ids
    ids = policy.tokenizer.encode_batch(["pick the cube"] * 3)
    a0 = policy.fixed_noise.expand(3, -1, -1)
    with torch.no_grad():  # as last_layer_features runs (the transformer's inference path)
        direct = policy._features(policy._context(pick, None, text_ids=ids), a0, torch.zeros(3))
    assert torch.equal(direct, f_pick)
    # LLMD features are the same under fixed and parallel sampling for the same observation
    _, fixed = policy.predict_action_chunk(pick, noise="fixed", return_features=True)
    _, par = policy.predict_action_chunk(pick, noise="parallel", return_features=True)
    assert torch.allclose(fixed, par, atol=1e-6)


def test_language_free_checkpoint_configs_stay_as_they_were():
    cfg = FlowPolicyConfig(obs_dim=6, action_dim=4)
    assert "vocabulary" not in cfg.to_dict() and cfg.state_dim == 6
    lang = _policy().config
    assert lang.to_dict()["vocabulary"] == ["cube", "pick", "push", "the"]
    assert FlowPolicyConfig(**lang.to_dict()) == lang
    with pytest.raises(ValueError, match="obs_dim counts the state and the 96"):
        FlowPolicyConfig(obs_dim=10, action_dim=2, vocabulary=("a",))
