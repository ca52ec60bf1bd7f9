"""One instruction-conditioned policy over several tasks: its windows, its LLMD input, and a
tiny real run (motion-planned demos, training, simulator rollouts, the pipeline)."""

from __future__ import annotations

import json
from dataclasses import replace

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


def test_windows_of_different_action_sizes_need_a_layout():
    data = [("PickCube", _data(1, 4, 3, 4, 1)), ("PushCube", _data(1, 4, 3, 7, 2))]
    with pytest.raises(ValueError, match=r"\{'PickCube': 4, 'PushCube': 7\}"):
        MultiTaskWindows(data, 3, TOK)
    from vlafail_rl.envs.layout import ActionLayout

    w = MultiTaskWindows(data, 3, TOK, layouts={"PickCube": ActionLayout(7, (0, 1, 2, 6))})
    assert w.chunks.shape[-1] == 7


def test_task_sampling_draws_every_task_equally_often_or_by_its_windows():
    # PickCube has 40 windows, PushCube 4
    w = MultiTaskWindows(
        [("PickCube", _data(4, 10, 3, 4, 1)), ("PushCube", _data(1, 4, 2, 4, 2))], 3, TOK
    )
    n = 20000
    by_windows = w.sample(n, torch.Generator().manual_seed(0))
    by_tasks = w.sample(n, torch.Generator().manual_seed(0), "tasks")
    for idx in (by_windows, by_tasks):
        assert idx.dtype == torch.int64 and int(idx.min()) >= 0 and int(idx.max()) < len(w)
    # the same draws as the trainer made before the option existed
    assert torch.equal(
        by_windows, torch.randint(len(w), (n,), generator=torch.Generator().manual_seed(0))
    )
    share = lambda idx: float((w.task_index[idx] == 1).double().mean())  # noqa: E731
    assert abs(share(by_windows) - 4 / 44) < 0.01  # PushCube as often as its windows
    assert abs(share(by_tasks) - 0.5) < 0.015  # as often as PickCube
    # within a task, every window equally often (brute force over PushCube's four)
    pushed = torch.bincount(by_tasks[w.task_index[by_tasks] == 1] - 40, minlength=4)
    assert pushed.shape == (4,) and float(pushed.min()) > 0.2 * float(pushed.sum())
    picked = torch.bincount(by_tasks[w.task_index[by_tasks] == 0], minlength=40)
    assert int((picked > 0).sum()) == 40
    with pytest.raises(ValueError, match="by must be 'windows' or 'tasks', got 'task'"):
        w.sample(3, torch.Generator(), "task")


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
    with pytest.raises(ValueError, match="task_sampling must be 'windows' or 'tasks', got 'x'"):
        MultiTaskConfig(tasks=TASKS, task_sampling="x", out=tmp_path / "d")  # type: ignore[arg-type]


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
    _fine_tune_on_one_task(tmp_path, cfg, policy)
    _fit_and_collect_through_the_library(tmp_path, summary)


def _fine_tune_on_one_task(tmp_path, cfg, start):
    """``--init-from`` the two-task policy, on PushCube's demos alone: the policy keeps its
    vocabulary, state size and normaliser and trains on; one without language is refused."""
    from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer, save_policy

    tuned_cfg = replace(
        cfg, tasks=("PushCube",), init_from=tmp_path / "mt" / "checkpoint", out=tmp_path / "ft"
    )
    tuned_cfg.steps = 5
    summary = train_multitask(tuned_cfg, progress=False)
    tuned, meta = load_policy(tmp_path / "ft" / "checkpoint")
    assert meta["init_from"] == str(tmp_path / "mt" / "checkpoint")
    assert meta["tasks"] == ["PushCube"] and set(summary["id_success"]) == {"PushCube"}
    # the two-task vocabulary and PickCube's 42-entry state, not PushCube's own
    assert tuned.tokenizer.vocabulary == TOK.vocabulary and tuned.config == start.config
    assert torch.equal(tuned.normalizer.obs_mean, start.normalizer.obs_mean)
    assert torch.equal(tuned.normalizer.action_std, start.normalizer.action_std)
    moved = [
        not torch.equal(a, b)
        for a, b in zip(tuned.state_dict().values(), start.state_dict().values(), strict=True)
    ]
    assert any(moved)  # it trained from there
    plain = FlowPolicy(
        FlowPolicyConfig(obs_dim=42, action_dim=4, width=32, depth=1, heads=2),
        Normalizer.fit(torch.randn(8, 42), torch.randn(8, 4)),
    )
    save_policy(plain, tmp_path / "plain", {"task": "PushCube"})
    no_language = replace(tuned_cfg, init_from=tmp_path / "plain", out=tmp_path / "ft2")
    with pytest.raises(ValueError, match=r"plain is a policy without language"):
        train_multitask(no_language, progress=False)


def _fit_and_collect_through_the_library(tmp_path, summary):
    """The LLMD stage's input over both tasks, then a scored language-suite collection."""
    from vlafail_rl.data.config import CollectConfig
    from vlafail_rl.data.rollouts import collect_rollouts, load_rollouts
    from vlafail_rl.pipeline.config import LLMDSettings, PipelineConfig
    from vlafail_rl.pipeline.stages.llmd import _fit_obs, _fit_tasks
    from vlafail_rl.pipeline.stages.results import Demos, Trained
    from vlafail_rl.policies import load_chunked_policy
    from vlafail_rl.policies.text import decode_bytes
    from vlafail_rl.training import fit_llmd

    view = tmp_path / "mt" / "PushCube" / "checkpoint"
    trained = Trained.from_record({"key": "t", "checkpoint": str(view)})
    demos = Demos.from_record({"key": "d", "path": str(tmp_path / "demos" / "PushCube")})
    policy, meta = load_chunked_policy(view)
    cfg = PipelineConfig(demo_root=tmp_path / "demos", run_dir=tmp_path / "run")
    assert _fit_tasks(cfg, demos, trained) == list(TASKS)
    obs, pixels = _fit_obs(cfg, demos, policy, list(TASKS))
    frames = sum(_frames(tmp_path / "demos" / t) for t in TASKS)
    assert obs.shape == (frames, 42 + INSTRUCTION_BYTES) and pixels is None
    said = {decode_bytes(row[42:]) for row in obs}
    assert said == {t for k in TASKS for t in TASK_INSTRUCTIONS[k]}  # the fine-tuning set
    own = PipelineConfig(demo_root=tmp_path / "demos", llmd=LLMDSettings(scope="task"))
    assert _fit_tasks(own, demos, trained) == ["PushCube"]
    stats = fit_llmd(policy, obs, meta["fingerprint"])
    stats.save(tmp_path / "stats.safetensors")
    out = collect_rollouts(
        CollectConfig(
            ckpt=view,
            stats=tmp_path / "stats.safetensors",
            task="PushCube",
            suite="lang-other-task",
            episodes=1,
            out=tmp_path / "rollouts",
        ),
        progress=False,
    )
    (episode,) = load_rollouts(out)
    told = {
        decode_bytes(row[42:]) for row in episode.steps["observation"].reshape(-1, obs.shape[1])
    }
    assert told == {TASK_INSTRUCTIONS["PullCube"][0]}  # PushCube told PullCube's instruction
    assert episode.steps["llmd"].numel() > 0


def _frames(path):
    from vlafail_rl.data.demos import load_dataset

    _, doc = load_dataset(path)
    return doc["num_episodes"] * doc["horizon"]


# ---------------------------------------------------------------------- images
def _rgb_data(n, t, o, d, side, first):
    pix = torch.arange(first, first + n * t, dtype=torch.uint8).reshape(n, t, 1, 1, 1)
    return TensorDict(
        {
            "obs": torch.zeros(n, t, o),
            "action": torch.randn(n, t, d),
            "pixels": pix.expand(n, t, side, side, 3).clone(),
            "object_pos": torch.randn(n, t, 3),
        },
        [n],
    )


def test_image_windows_carry_every_tasks_pixels_and_first_frames():
    a, b = _rgb_data(2, 5, 3, 4, 8, 0), _rgb_data(1, 4, 2, 4, 8, 100)
    w = MultiTaskWindows([("PickCube", a), ("PushCube", b)], 3, TOK)
    assert w.image_size == 8
    # brute force: the first frames are each demo's step 0, task after task
    assert w.first_frames().tolist() == [0, 5, 10]
    batch = w.batch(torch.tensor([0, 6, 12]), torch.Generator().manual_seed(0))
    assert batch["pixels"][:, 0, 0, 0].tolist() == [0, 6, 102]  # sample i is its step's image
    assert torch.equal(batch["object_pos"][2], b["object_pos"][0, 2])
    w.cache_image_tokens(lambda p: p.float().mean((1, 2, 3)).reshape(-1, 1, 1), block=4)
    cached = w.batch(torch.tensor([12]), torch.Generator().manual_seed(0))
    assert "pixels" not in cached and cached["image_tokens"].reshape(-1).tolist() == [102.0]
    with pytest.raises(ValueError, match=r"different sides .*'PickCube': 8, 'PushCube': 0"):
        MultiTaskWindows([("PickCube", a), ("PushCube", _data(1, 4, 2, 4, 2))], 3, TOK)


@pytest.mark.slow
def test_a_tiny_rgb_multitask_run_trains_one_image_policy_and_fits_llmd_on_its_images(tmp_path):
    """Real RGB demos of both tasks (rendered on the CPU), the two training stages, the
    LLMD stage's input with every task's images, and one scored image rollout."""
    from vlafail_rl.data.config import CollectConfig
    from vlafail_rl.data.demos import load_dataset
    from vlafail_rl.data.rollouts import collect_rollouts, load_rollouts
    from vlafail_rl.pipeline.config import PipelineConfig
    from vlafail_rl.pipeline.stages.llmd import _fit_obs
    from vlafail_rl.pipeline.stages.results import Demos
    from vlafail_rl.policies import load_chunked_policy
    from vlafail_rl.training import fit_llmd

    for task in TASKS:
        generate_demos(
            DemoConfig(task=task, num=1, out_dir=tmp_path / "demos" / task, obs_mode="rgb"),
            False,
        )
    cfg = MultiTaskConfig(
        tasks=TASKS,
        demo_root=tmp_path / "demos",
        out=tmp_path / "mt",
        steps=10,
        encoder_steps=5,
        batch_size=8,
        eval_episodes=1,
        wandb=False,
        arch=PolicyArch(width=32, depth=1, heads=2),
    )
    summary = train_multitask(cfg, progress=False)
    assert summary["obs_mode"] == "rgb" and summary["image_size"] == 64
    assert summary["encoder_steps"] == 5 and summary["encoder_first_frame_error_cm"] >= 0
    policy, meta = load_policy(tmp_path / "mt" / "checkpoint")
    assert policy.config.image_size == 64 and policy.object_head is not None
    assert policy.tokenizer.vocabulary == TOK.vocabulary
    # PickCube's image-mode state (29 values: no object poses) is the larger
    assert policy.config.state_dim == 29
    # one task's demos with images and the other's without: refused, naming both modes
    mixed = tmp_path / "mixed"
    generate_demos(DemoConfig(task="PushCube", num=1, out_dir=mixed / "PushCube"), False)
    (mixed / "PickCube").symlink_to(tmp_path / "demos" / "PickCube")
    bad = replace(cfg, demo_root=mixed, out=tmp_path / "bad")
    with pytest.raises(ValueError, match=r"'PickCube': 'rgb', 'PushCube': 'state'"):
        train_multitask(bad, progress=False)

    view = tmp_path / "mt" / "PushCube" / "checkpoint"
    chunked, meta = load_chunked_policy(view)
    demos = Demos.from_record({"key": "d", "path": str(tmp_path / "demos" / "PushCube")})
    run = PipelineConfig(demo_root=tmp_path / "demos", run_dir=tmp_path / "run", obs_mode="rgb")
    obs, pixels = _fit_obs(run, demos, chunked, list(TASKS))
    parts = [load_dataset(tmp_path / "demos" / t)[0]["pixels"] for t in TASKS]
    expected = torch.cat([torch.as_tensor(p).reshape(-1, 64, 64, 3) for p in parts])
    assert obs.shape[0] == pixels.shape[0] and torch.equal(pixels, expected)
    fit_llmd(chunked, obs, meta["fingerprint"], pixels=pixels).save(tmp_path / "s.safetensors")
    out = collect_rollouts(
        CollectConfig(
            ckpt=view,
            stats=tmp_path / "s.safetensors",
            task="PushCube",
            suite="lang-paraphrase",
            episodes=1,
            out=tmp_path / "rollouts",
            obs_mode="rgb",
        ),
        progress=False,
    )
    (episode,) = load_rollouts(out)
    assert episode.meta["obs_mode"] == "rgb" and episode.steps["pixels"].shape[-1] == 3
    assert bool(torch.isfinite(episode.steps["llmd"]).all())


@pytest.mark.slow
def test_tasks_of_two_control_modes_share_one_policy_and_each_acts_in_its_own(tmp_path):
    """PickCube's demos in pd_ee_delta_pos (4 entries), LiftPegUpright's in pd_ee_delta_pose
    (7): one policy of 7 entries; PickCube's demo actions sit in its entries 0, 1, 2, 6, the
    checkpoint records each task's mode and layout, and a scored PickCube collection runs its
    env in pd_ee_delta_pos through the layout."""
    from vlafail_rl.data.config import CollectConfig
    from vlafail_rl.data.demos import load_dataset
    from vlafail_rl.data.rollouts import collect_rollouts, load_rollouts
    from vlafail_rl.envs.layout import ActionLayout
    from vlafail_rl.policies import load_chunked_policy
    from vlafail_rl.policies.checkpoint import trained_action_layout, trained_control_mode
    from vlafail_rl.policies.interface import conditioning_of
    from vlafail_rl.training import fit_llmd

    tasks = ("PickCube", "LiftPegUpright")
    for task in tasks:
        generate_demos(DemoConfig(task=task, num=1, out_dir=tmp_path / "demos" / task), False)
    cfg = MultiTaskConfig(
        tasks=tasks,
        demo_root=tmp_path / "demos",
        out=tmp_path / "mt",
        steps=3,
        batch_size=8,
        eval_episodes=1,
        wandb=False,
        arch=PolicyArch(width=32, depth=1, heads=2),
    )
    train_multitask(cfg, progress=False)
    policy, meta = load_policy(tmp_path / "mt" / "checkpoint")
    assert policy.config.action_dim == 7
    assert trained_control_mode(meta, "PickCube") == "pd_ee_delta_pos"
    assert trained_control_mode(meta, "LiftPegUpright") == "pd_ee_delta_pose"
    layout = trained_action_layout(meta, "PickCube")
    assert layout == ActionLayout(7, (0, 1, 2, 6))
    assert trained_action_layout(meta, "LiftPegUpright") is None
    # the windows hold PickCube's demo actions in those entries, zeros in the rotation ones
    data = [(t, load_dataset(tmp_path / "demos" / t)[0]) for t in tasks]
    windows = MultiTaskWindows(data, 16, policy.tokenizer, layouts={"PickCube": layout})
    pick = windows.chunks[windows.task_index == 0]
    own = MultiTaskWindows(data[:1], 16, policy.tokenizer).chunks
    assert torch.equal(pick[..., [0, 1, 2, 6]], own) and not bool(pick[..., 3:6].any())

    view = tmp_path / "mt" / "PickCube" / "checkpoint"
    chunked, meta = load_chunked_policy(view)
    states = torch.as_tensor(data[0][1]["obs"])
    obs = conditioned_demo_obs(
        "PickCube", states.reshape(-1, states.shape[-1]), conditioning_of(chunked)
    )
    fit_llmd(chunked, obs, meta["fingerprint"]).save(tmp_path / "stats.safetensors")
    out = collect_rollouts(
        CollectConfig(
            ckpt=view, stats=tmp_path / "stats.safetensors", episodes=1, out=tmp_path / "r"
        ),
        progress=False,
    )
    (episode,) = load_rollouts(out)
    assert episode.steps["chunk"].shape[-1] == 7  # the policy's actions are stored
    assert bool(torch.isfinite(episode.steps["acc"]).all())
    # fine-tuned on PickCube alone (one mode): it keeps acting in the policy's 7 entries
    start = tmp_path / "mt" / "checkpoint"
    tuned = replace(cfg, tasks=("PickCube",), init_from=start, out=tmp_path / "ft")
    train_multitask(tuned, progress=False)
    _, tuned_meta = load_policy(tmp_path / "ft" / "checkpoint")
    assert trained_action_layout(tuned_meta, "PickCube") == layout
    assert trained_control_mode(tuned_meta, "PickCube") == "pd_ee_delta_pos"
