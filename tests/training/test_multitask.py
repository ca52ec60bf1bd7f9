"""One instruction-conditioned policy over several tasks: its windows, its LLMD input, and a
tiny real run (motion-planned demos, training, simulator rollouts, the pipeline)."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from vlafail_rl.data.demos import DemoConfig, generate_demos
from vlafail_rl.envs.instructions import TASK_INSTRUCTIONS
from vlafail_rl.policies import load_policy
from vlafail_rl.policies.text import INSTRUCTION_BYTES, PAD, UNK, Conditioning, WordTokenizer
from vlafail_rl.training import PolicyArch
from vlafail_rl.training.multitask import (
    MultiTaskConfig,
    MultiTaskWindows,
    conditioned_demo_obs,
    train_multitask,
)

TASKS = ("PickCube", "PushCube")
TOK = WordTokenizer.build([t for k in TASKS for t in TASK_INSTRUCTIONS[k]], 16)


def _data(n, t, o, d, value):
    return TensorDict(
        {"obs": torch.full((n, t, o), float(value)), "action": torch.randn(n, t, d)}, [n]
    )


def test_windows_pad_states_and_draw_each_tasks_paraphrases():
    w = MultiTaskWindows(
        [("PickCube", _data(2, 5, 3, 4, 1)), ("PushCube", _data(1, 4, 2, 4, 2))], 3, TOK
    )
    assert len(w) == 2 * 5 + 4 and w.state_dim == 3
    assert w.per_task() == {"PickCube": 10, "PushCube": 4}
    gen = torch.Generator().manual_seed(0)
    b = w.batch(torch.arange(len(w)), gen)
    assert b["obs"].shape == (14, 3 + INSTRUCTION_BYTES)
    assert b["obs"][10:, :3].tolist() == [[2.0, 2.0, 0.0]] * 4  # zero-padded
    assert not bool(b["obs"][:, 3:].any())  # the ids travel as text_ids
    # brute force: every row's ids are one of its task's paraphrases
    for i in range(len(w)):
        task = "PickCube" if i < 10 else "PushCube"
        choices = [TOK.encode(t) for t in TASK_INSTRUCTIONS[task]]
        assert b["text_ids"][i].tolist() in choices
    # the same generator state draws the same batch
    again = w.batch(torch.arange(len(w)), torch.Generator().manual_seed(0))
    assert torch.equal(again["text_ids"], b["text_ids"])


def test_word_dropout_replaces_words_only():
    w = MultiTaskWindows([("PickCube", _data(4, 50, 3, 4, 0))], 3, TOK, word_dropout=0.5)
    b = w.batch(torch.arange(len(w)), torch.Generator().manual_seed(1))
    ids = b["text_ids"]
    clean = MultiTaskWindows([("PickCube", _data(4, 50, 3, 4, 0))], 3, TOK).ids[0]
    pads = ids == PAD
    assert bool(pads.any()) and bool((ids == UNK).any())
    # padding stays padding, and every unknown token sits where a word was
    for row in ids:
        match = [c for c in clean if bool(((c == PAD) == (row == PAD)).all())]
        assert match
    frac = float(((ids == UNK) & ~pads).sum() / (~pads).sum())
    assert 0.4 < frac < 0.6


def test_conditioned_demo_obs_cycles_the_paraphrases():
    obs = torch.randn(7, 5)
    cond = Conditioning(6)
    out = conditioned_demo_obs("PushCube", obs, cond)
    texts = TASK_INSTRUCTIONS["PushCube"]
    for i in range(7):  # brute force, frame by frame
        assert torch.equal(out[i], cond.observation(obs[i], texts[i % len(texts)]))


def test_bad_multitask_configs_are_refused(tmp_path):
    with pytest.raises(KeyError, match="no instructions for task 'Nope'"):
        MultiTaskConfig(tasks=("Nope",), out=tmp_path / "a")
    with pytest.raises(ValueError, match=r"word_dropout must lie in \[0, 1\), got 1.5"):
        MultiTaskConfig(tasks=TASKS, word_dropout=1.5, out=tmp_path / "b")
    with pytest.raises(ValueError, match="distinct tasks"):
        MultiTaskConfig(tasks=("PickCube", "PickCube"), out=tmp_path / "c")


@pytest.mark.slow
def test_a_tiny_multitask_run_trains_evaluates_and_writes_one_policy_per_task(tmp_path):
    for task in TASKS:
        generate_demos(DemoConfig(task=task, num=2, out_dir=tmp_path / "demos" / task), False)
    cfg = MultiTaskConfig(
        tasks=TASKS,
        demo_root=tmp_path / "demos",
        out=tmp_path / "mt",
        steps=30,
        batch_size=16,
        eval_episodes=1,
        wandb=False,
        arch=PolicyArch(width=32, depth=1, heads=2),
    )
    summary = train_multitask(cfg, progress=False)
    assert set(summary["id_success"]) == set(TASKS)
    policy, meta = load_policy(tmp_path / "mt" / "checkpoint")
    assert meta["tasks"] == list(TASKS)
    assert policy.config.state_dim == 42  # PickCube's state, the larger
    assert policy.tokenizer.vocabulary == TOK.vocabulary
    for task in TASKS:
        _, view = load_policy(tmp_path / "mt" / task / "checkpoint")
        assert view["fingerprint"] == summary["fingerprint"]
        doc = json.loads((tmp_path / "mt" / task / "summary.json").read_text())
        assert doc["id_success"] == summary["id_success"][task]
