"""The language suites: only the instruction changes (real simulator)."""

from __future__ import annotations

import pytest
import torch

from vlafail_rl.envs import ChunkConfig, ManiSkillEnv, get_suite, list_suites, make_env
from vlafail_rl.envs.instructions import (
    HELDOUT_PARAPHRASES,
    LANGUAGE_RULES,
    SYNONYMS,
    TASK_INSTRUCTIONS,
    garble,
    suite_instruction,
)
from vlafail_rl.envs.registry import register_suite, register_task, unregister_task
from vlafail_rl.policies.text import Conditioning, WordTokenizer, decode_bytes

LANG = ["lang-paraphrase", "lang-synonyms", "lang-other-task", "lang-empty", "lang-garbled"]
COND = Conditioning(48)


def test_language_suites_are_offered_only_for_instruction_policies():
    plain = list_suites("PickCube")
    assert not set(LANG) & set(plain)
    assert list_suites("PickCube", language=True) == plain + LANG


def test_each_rule_gives_what_its_definition_says():
    task = "PushCube"
    base = TASK_INSTRUCTIONS[task][0]
    assert suite_instruction(task, None) == base
    assert suite_instruction(task, "paraphrase") == HELDOUT_PARAPHRASES[task]
    assert suite_instruction(task, "synonyms") == " ".join(SYNONYMS.get(w, w) for w in base.split())
    assert suite_instruction(task, "other-task") == TASK_INSTRUCTIONS["PullCube"][0]
    assert suite_instruction(task, "empty") == ""
    assert garble("a bc def") == "fed cb a"
    train = [t for texts in TASK_INSTRUCTIONS.values() for t in texts]
    for t in TASK_INSTRUCTIONS:
        assert HELDOUT_PARAPHRASES[t] not in train  # never trained on
        assert suite_instruction(t, "synonyms") != TASK_INSTRUCTIONS[t][0]
    # the synonyms are outside the training vocabulary: the tokenizer maps them to unknown
    tok = WordTokenizer.build(train)
    assert set(tok.unknown_words(suite_instruction("PickCube", "synonyms"))) == {
        "grab",
        "crimson",
        "block",
        "hoist",
        "destination",
    }
    with pytest.raises(ValueError, match="language rule must be one of"):
        suite_instruction(task, "shouting")
    assert len(LANGUAGE_RULES) == 5


@pytest.mark.parametrize("suite", LANG)
def test_a_language_suite_changes_only_the_instruction(suite):
    kw = dict(chunk=ChunkConfig(16, 8), seed_schedule=[7], conditioning=COND)
    ref, other = make_env("PickCube", "id", **kw), make_env("PickCube", suite, **kw)
    try:
        a, b = ref.reset(), other.reset()
        assert int(a["episode_seed"]) == int(b["episode_seed"]) == 7
        d = 42  # PickCube's state
        # the same initial state, bit for bit, and the same padding
        assert torch.equal(a["observation"][:48], b["observation"][:48])
        assert not bool(a["observation"][d:48].any())
        assert decode_bytes(a["observation"][48:]) == TASK_INSTRUCTIONS["PickCube"][0]
        assert decode_bytes(b["observation"][48:]) == suite_instruction(
            "PickCube", get_suite("PickCube", suite).language
        )
        action = torch.full(ref.action_spec.shape, 0.3)
        sa = ref.step(a.set("action", action))["next"]
        sb = other.step(b.set("action", action))["next"]
        assert torch.equal(sa["observation"][:48], sb["observation"][:48])
        assert torch.equal(sb["observation"][48:], b["observation"][48:])
        assert other.observation_spec["observation"].shape == (48 + 96,)
    finally:
        ref.close()
        other.close()


def test_a_language_suite_needs_an_instruction_policy():
    with pytest.raises(ValueError, match=r"changes the instruction .* conditioning="):
        make_env("PickCube", "lang-empty", chunk=ChunkConfig(16, 8))
    with pytest.raises(ValueError, match="perturbs observations, actions or the instruction"):
        ManiSkillEnv("PickCube", "lang-empty")
    with pytest.raises(
        ValueError, match="PickCube's state has 42 dimensions, more than the policy's state_dim"
    ):
        make_env("PickCube", "id", conditioning=Conditioning(16))


def test_a_language_suite_for_a_task_without_instructions_is_refused():
    register_task("NoWordsCube", "PickCube-v1", 50, "pd_ee_delta_pos")
    try:
        assert "lang-empty" not in list_suites("NoWordsCube", language=True)
        with pytest.raises(ValueError, match="needs a task with instructions, and 'NoWordsCube'"):
            get_suite("NoWordsCube", "lang-empty")
    finally:
        unregister_task("NoWordsCube")
    with pytest.raises(ValueError, match="language must be one of"):
        register_suite("lang-loud", "language", "shouted", language="loud")
