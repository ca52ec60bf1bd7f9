"""One instruction-conditioned policy for several tasks: the paper's fine-tuning regime.

:func:`train_multitask` trains one :class:`~vlafail_rl.policies.FlowPolicy` on the demos of
every task in ``tasks`` (``<demo_root>/<task>``), each sample told its task through one of the
task's paraphrased instructions (:data:`~vlafail_rl.envs.TASK_INSTRUCTIONS`, drawn per sample)
and with a fraction of its words replaced by the unknown token (``word_dropout``), so that the
unknown token's embedding is trained and an unseen word does not throw the policy off more
than a missing one. States are zero-padded to the largest task's; the tasks must share their
observation mode. Tasks whose demos act in different end-effector control modes share the
widest mode's action space (:func:`~vlafail_rl.envs.layout.shared_action_layouts`: the cube
tasks' ``pd_ee_delta_pos`` actions sit inside LiftPegUpright's ``pd_ee_delta_pose`` ones):
each task's demo actions are embedded there, and the checkpoint records each task's mode and
layout, so that evaluation and collection act in the mode its demos were made in.

With RGB demos (one image side for all tasks) the policy gets an image encoder and trains in
the single-task trainer's two stages: the encoder and object head first learn every task's
object position from its images (``encoder_steps``), then they are frozen and the rest trains
on the cached image tokens.

It writes ``<out>/checkpoint`` (one policy) and, for the pipeline's ``--ckpt-root``, one copy
per task under ``<out>/<task>/checkpoint`` with that task's ``summary.json`` (its ID success
with the ID instruction). The copies are byte-identical, so they share one fingerprint.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from vlafail_rl._io import OutputLock, atomic_write_text
from vlafail_rl._numerics import flush_denormals
from vlafail_rl.data.demos import load_dataset
from vlafail_rl.envs.instructions import instructions_of
from vlafail_rl.envs.layout import MODE_ENTRIES, ActionLayout, shared_action_layouts
from vlafail_rl.policies import (
    FlowPolicy,
    FlowPolicyConfig,
    Normalizer,
    load_policy,
    save_policy,
)
from vlafail_rl.policies.text import INSTRUCTION_BYTES, PAD, UNK, Conditioning, WordTokenizer
from vlafail_rl.training.config import MULTITASK_TASKS, MultiTaskConfig
from vlafail_rl.training.data import ChunkWindows, encode_images, image_samples
from vlafail_rl.training.evaluate import evaluate_success
from vlafail_rl.training.trainer import _make_loggers, _train_encoder, finish_training, optimise

__all__ = [
    "MULTITASK_TASKS",
    "MultiTaskConfig",
    "MultiTaskWindows",
    "conditioned_demo_obs",
    "train_multitask",
]

logger = logging.getLogger(__name__)


class MultiTaskWindows:
    """The training windows of several tasks' demos, with their instructions as token ids.

    Args:
        datasets: ``(task, data)`` pairs (demo datasets of one control mode).
        chunk_length: H.
        tokenizer: the policy's tokenizer.
        paraphrases: per sample, one of the task's instructions (False: the first only).
        word_dropout: the probability that a word becomes the unknown token.
        layouts: per task, where its actions sit in the policy's
            (:class:`~vlafail_rl.envs.layout.ActionLayout`; None or missing: they are the
            policy's own).
        state_dim: the policy's state size, at least every task's (None: the largest
            task's); states are zero-padded to it.
    """

    def __init__(
        self,
        datasets: list[tuple[str, Any]],
        chunk_length: int,
        tokenizer: WordTokenizer,
        paraphrases: bool = True,
        word_dropout: float = 0.0,
        layouts: dict[str, ActionLayout | None] | None = None,
        state_dim: int | None = None,
    ) -> None:
        windows = [ChunkWindows(data, chunk_length) for _, data in datasets]
        layouts = layouts or {}
        largest = max(w.obs.shape[-1] for w in windows)
        if state_dim is not None and state_dim < largest:
            sizes = {t: w.obs.shape[-1] for (t, _), w in zip(datasets, windows, strict=True)}
            raise ValueError(
                f"the policy's states have {state_dim} entries, fewer than the tasks' {sizes}"
            )
        self.state_dim = largest if state_dim is None else state_dim
        self.obs = torch.cat(
            [torch.nn.functional.pad(w.obs, (0, self.state_dim - w.obs.shape[-1])) for w in windows]
        )
        chunks = []
        for (task, _), w in zip(datasets, windows, strict=True):
            layout = layouts.get(task)
            chunks.append(w.chunks if layout is None else layout.embed(w.chunks))
        widths = {t: c.shape[-1] for (t, _), c in zip(datasets, chunks, strict=True)}
        if len(set(widths.values())) > 1:
            raise ValueError(f"the tasks' actions have different sizes in the policy: {widths}")
        self.chunks = torch.cat(chunks)
        self.task_index = torch.cat(
            [torch.full((len(w),), i, dtype=torch.int64) for i, w in enumerate(windows)]
        )
        sides = {t: w.image_size for (t, _), w in zip(datasets, windows, strict=True)}
        if len(set(sides.values())) > 1:
            raise ValueError(
                "the tasks' demos hold images of different sides (0: none), so one policy "
                f"cannot read them all: {sides}"
            )
        self.image_size = windows[0].image_size
        self.pixels: torch.Tensor | None = None
        self.object_pos: torch.Tensor | None = None
        if self.image_size:
            self.pixels = torch.cat([w.pixels for w in windows])  # type: ignore[misc]
            if all(w.object_pos is not None for w in windows):
                self.object_pos = torch.cat([w.object_pos for w in windows])  # type: ignore[misc]
        self.image_tokens: torch.Tensor | None = None
        starts = torch.tensor([0, *[len(w) for w in windows]]).cumsum(0)[:-1]
        self._first = torch.cat(
            [int(s) + w.first_frames() for s, w in zip(starts, windows, strict=True)]
        )
        texts = [instructions_of(t) if paraphrases else instructions_of(t)[:1] for t, _ in datasets]
        width = max(len(t) for t in texts)
        # [tasks, paraphrases, words]; a task with fewer paraphrases repeats its first
        self.ids = torch.stack(
            [tokenizer.encode_batch([*t, *[t[0]] * (width - len(t))]) for t in texts]
        )
        self.counts = torch.tensor([len(t) for t in texts])
        self.word_dropout = float(word_dropout)
        self.tasks = [t for t, _ in datasets]

    def __len__(self) -> int:
        return self.obs.shape[0]

    def first_frames(self) -> torch.Tensor:
        """The sample index of every demo's first frame, over all tasks."""
        return self._first

    def cache_image_tokens(self, encode: Any, block: int = 512) -> None:
        """Encodes every sample's image once (see
        :meth:`~vlafail_rl.training.data.ChunkWindows.cache_image_tokens`); from then on
        :meth:`batch` yields ``image_tokens`` in place of ``pixels``."""
        if self.pixels is None:
            raise ValueError("these windows hold no images to encode")
        self.image_tokens = encode_images(encode, self.pixels, block)

    def sample(self, size: int, gen: torch.Generator, by: str = "windows") -> torch.Tensor:
        """``size`` window indices drawn from ``gen``: uniformly over every window
        (``by="windows"``), or each index's task uniformly first, then one of that task's
        windows (``by="tasks"``: every task equally often, whatever its demos' count and
        length)."""
        if by == "windows":
            return torch.randint(len(self), (size,), generator=gen)
        if by != "tasks":
            raise ValueError(f"by must be 'windows' or 'tasks', got {by!r}")
        counts = torch.bincount(self.task_index, minlength=len(self.tasks))
        starts = counts.cumsum(0) - counts  # task_index is sorted: each task's windows in a row
        task = torch.randint(len(self.tasks), (size,), generator=gen)
        within = (torch.rand(size, generator=gen, dtype=torch.float64) * counts[task]).long()
        return starts[task] + within

    def per_task(self) -> dict[str, int]:
        """Training windows per task."""
        counts = torch.bincount(self.task_index, minlength=len(self.tasks))
        return {t: int(c) for t, c in zip(self.tasks, counts, strict=True)}

    def batch(self, index: torch.Tensor, gen: torch.Generator) -> dict[str, torch.Tensor]:
        """Samples ``index`` with an instruction each (paraphrase and dropped words drawn
        from ``gen``); ``obs`` ends with an empty instruction field, ``text_ids`` holds the
        tokens; with images, also ``pixels`` (or, once cached, ``image_tokens``) and
        ``object_pos``."""
        task = self.task_index[index]
        para = (torch.rand(index.shape[0], generator=gen) * self.counts[task]).long()
        ids = self.ids[task, para]
        if self.word_dropout:
            drop = torch.rand(ids.shape, generator=gen) < self.word_dropout
            ids = torch.where(drop & (ids != PAD), torch.full_like(ids, UNK), ids)
        state = self.obs[index]
        field = state.new_zeros(state.shape[0], INSTRUCTION_BYTES)
        out = {"obs": torch.cat([state, field], 1), "action": self.chunks[index], "text_ids": ids}
        return {**out, **image_samples(self, index)}


def _datasets(
    cfg: MultiTaskConfig, start_from: tuple[str, int] | None = None
) -> tuple[list[tuple[str, Any]], str, dict[str, str], dict[str, ActionLayout | None]]:
    """The tasks' demo datasets, their one observation mode, each task's control mode and
    where its actions sit in the policy's (with ``start_from``, the ``(control mode, action
    size)`` of the policy fine-tuned: its action space is the one shared)."""
    out, modes, obs_modes = [], {}, {}
    for task in cfg.tasks:
        data, doc = load_dataset(Path(cfg.demo_root) / task)
        if doc["task"] != task:
            raise ValueError(f"{cfg.demo_root / task} holds {doc['task']} demos, not {task}")
        modes[task] = (doc["control_mode"], doc["action_dim"])
        obs_modes[task] = doc.get("obs_mode", "state")
        out.append((task, data))
    # refuses modes that cannot share one action
    if start_from is None:
        layouts = shared_action_layouts(modes)
    else:
        layouts = shared_action_layouts({**modes, "the --init-from policy": start_from})
        del layouts["the --init-from policy"]
    if len(set(obs_modes.values())) > 1:
        raise ValueError(
            "the tasks' demos have different observation modes, so one policy cannot read "
            f"them all (make every task's demos with the same --obs-mode): {obs_modes}"
        )
    return out, obs_modes[cfg.tasks[0]], {t: m for t, (m, _) in modes.items()}, layouts


def train_multitask(cfg: MultiTaskConfig, progress: bool = True) -> dict[str, Any]:
    """Trains one instruction-conditioned policy on ``cfg.tasks``, evaluates each task's ID
    success and saves (see the module docstring); returns the summary."""
    with OutputLock(cfg.out, "vlafail train multitask"), flush_denormals():
        return _train_multitask(cfg, progress)


def _train_multitask(cfg: MultiTaskConfig, progress: bool) -> dict[str, Any]:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    every = [text for t in cfg.tasks for text in instructions_of(t)]
    start_from, start_mode = _start_from(cfg, every)
    datasets, obs_mode, control_modes, layouts = _datasets(cfg, start_mode)
    tokenizer = (
        WordTokenizer.build(every, cfg.max_words) if start_from is None else start_from.tokenizer
    )
    chunk_length = cfg.arch.chunk_length if start_from is None else start_from.config.chunk_length
    windows = MultiTaskWindows(
        datasets,
        chunk_length,
        tokenizer,
        cfg.paraphrases,
        cfg.word_dropout,
        layouts,
        None if start_from is None else start_from.config.state_dim,
    )
    if start_from is not None:
        policy = _check_fits(start_from, windows, cfg.init_from)
    else:
        arch = asdict(cfg.arch)
        if windows.image_size:  # the object head needs the demos' object positions
            arch["object_head"] = bool(arch["object_head"] and windows.object_pos is not None)
        else:  # image settings mean nothing to a state policy (and its checkpoint keeps none)
            del arch["image_pool"], arch["object_head"]
        config = FlowPolicyConfig(
            obs_dim=windows.state_dim + INSTRUCTION_BYTES,
            action_dim=windows.chunks.shape[-1],
            image_size=windows.image_size,
            vocabulary=tokenizer.vocabulary,
            max_words=cfg.max_words,
            **arch,
        )
        policy = FlowPolicy(config, Normalizer.fit(windows.obs, windows.chunks))
    logger.info(
        "multi-task training on %s (%s): %d windows %s, vocabulary of %d words",
        ", ".join(cfg.tasks),
        obs_mode if not windows.image_size else f"{obs_mode}, {windows.image_size} px",
        len(windows),
        windows.per_task(),
        len(tokenizer.vocabulary),
    )
    gen = torch.Generator().manual_seed(cfg.seed)
    cfg.out.mkdir(parents=True, exist_ok=True)
    loggers = _make_loggers(cfg)
    start = time.perf_counter()
    # as for one task: the encoder first learns where each task's object is, then is frozen
    encoder: dict[str, float] = {}
    # a fine-tuned policy's encoder was trained with it (as in the single-task trainer)
    fresh = start_from is None
    encoder_stage = bool(cfg.encoder_steps and fresh and policy.object_head is not None)
    if encoder_stage:
        encoder = _train_encoder(policy, windows, cfg, gen, loggers, progress)
    offset = cfg.encoder_steps if encoder_stage else 0

    def batches() -> dict[str, torch.Tensor]:
        return windows.batch(windows.sample(cfg.batch_size, gen, cfg.task_sampling), gen)

    def success(model: FlowPolicy, task: str, show: bool = False) -> Any:
        return evaluate_success(
            model,
            task,
            episodes=cfg.eval_episodes,
            progress=show,
            control_mode=control_modes[task],
            action_layout=layouts[task],
        )

    def evaluate(model: FlowPolicy) -> float:
        return sum(success(model, t).rate for t in cfg.tasks) / len(cfg.tasks)

    ema, history = optimise(
        policy, batches, cfg, loggers, progress, evaluate, offset, label="multitask"
    )
    train_seconds = time.perf_counter() - start
    rates = {t: success(ema, t, progress) for t in cfg.tasks}
    meta = {
        "task": "multitask",
        "tasks": list(cfg.tasks),
        "data": str(cfg.demo_root),
        "train_steps": cfg.steps,
        "train_seconds": train_seconds,
        "windows": windows.per_task(),
        "id_success": {t: r.rate for t, r in rates.items()},
        "eval_episodes": cfg.eval_episodes,
        "control_mode": dict(control_modes),  # each task's demos'
        # where each task's actions sit in the policy's (only when the tasks' modes differ)
        **_layouts_meta(layouts),
        "obs_mode": obs_mode,
        "image_size": windows.image_size,
        "encoder_steps": offset,
        **encoder,
        "paraphrases": cfg.paraphrases,
        "word_dropout": cfg.word_dropout,
        "task_sampling": cfg.task_sampling,
        "init_from": None if cfg.init_from is None else str(cfg.init_from),
    }
    ckpt = cfg.out / "checkpoint"
    fingerprint = save_policy(ema, ckpt, meta)
    for task, rate in rates.items():
        view = cfg.out / task
        if (view / "checkpoint").exists():
            shutil.rmtree(view / "checkpoint")
        view.mkdir(parents=True, exist_ok=True)
        shutil.copytree(ckpt, view / "checkpoint")
        task_summary = {
            "task": task,
            "checkpoint": str(view / "checkpoint"),
            "fingerprint": fingerprint,
            "id_success": rate.rate,
            "eval_episodes": rate.episodes,
            "id_failures_meeting": rate.failures_meeting,
            "train_seconds": train_seconds,
            "multitask": str(ckpt),
        }
        logger.info("%s ID evaluation: %s", task, rate.describe_failures())
        atomic_write_text(view / "summary.json", json.dumps(task_summary, indent=2) + "\n")
    return finish_training(cfg, meta, ckpt, fingerprint, history, loggers)


def _start_from(
    cfg: MultiTaskConfig, instructions: list[str]
) -> tuple[FlowPolicy | None, tuple[str, int] | None]:
    """The ``--init-from`` policy (None without one), refused unless it reads instructions,
    and the ``(control mode, action size)`` of its actions (None where its metadata names no
    mode); the training instructions' words it does not know are named (they train as UNK).
    """
    if cfg.init_from is None:
        return None, None
    policy, meta = load_policy(cfg.init_from)
    if policy.tokenizer is None:
        raise ValueError(
            f"--init-from {cfg.init_from} is a policy without language (its vocabulary is "
            "empty); multi-task training fine-tunes an instruction-conditioned policy"
        )
    unknown = sorted({w for text in instructions for w in policy.tokenizer.unknown_words(text)})
    if unknown:
        logger.warning(
            "%d words of the training instructions are outside the vocabulary of %s and "
            "train as the unknown token: %s",
            len(unknown),
            cfg.init_from,
            ", ".join(unknown),
        )
    if policy.config.max_words != cfg.max_words:
        logger.info(
            "--init-from %s keeps its text encoder's %d token slots (--max-words %d ignored)",
            cfg.init_from,
            policy.config.max_words,
            cfg.max_words,
        )
    return policy, _action_space(meta, policy.config.action_dim)


def _action_space(meta: dict[str, Any], width: int) -> tuple[str, int] | None:
    """The control mode whose actions a checkpoint's policy writes, with their size: its
    one mode, or among its tasks' modes the one of ``width`` entries."""
    mode = meta.get("control_mode")
    if isinstance(mode, str):
        return mode, width
    if isinstance(mode, dict):
        own = sorted({m for m in mode.values() if len(MODE_ENTRIES.get(m, ())) == width})
        if own:
            return str(own[0]), width
    return None


def _check_fits(policy: FlowPolicy, windows: MultiTaskWindows, path: Path | None) -> FlowPolicy:
    """``policy`` (in training mode) if it reads and writes what ``windows`` hold."""
    c = policy.config
    sizes = (c.action_dim, c.image_size)
    data = (int(windows.chunks.shape[-1]), windows.image_size)
    if sizes != data:
        raise ValueError(
            f"--init-from {path} has action/image sizes {sizes}, the tasks' demos {data} "
            "(0: no images): fine-tune it on demos of its action space and observation mode"
        )
    return policy.train()


def _layouts_meta(layouts: dict[str, ActionLayout | None]) -> dict[str, Any]:
    """The checkpoint's ``action_layout`` entry: nothing when every task acts in the
    policy's own actions (the metadata of one-mode policies is as it was)."""
    wide = {t: layout.to_json() for t, layout in layouts.items() if layout is not None}
    return {"action_layout": wide} if wide else {}


def conditioned_demo_obs(task: str, obs: torch.Tensor, conditioning: Conditioning) -> torch.Tensor:
    """A task's demo observations ``[N, O]`` as an instruction-conditioned policy was trained
    on them: padded to its ``state_dim``, frame ``i`` told the task's paraphrase
    ``i mod P`` (every paraphrase equally often, deterministically); the LLMD fit's input.
    """
    texts = instructions_of(task)
    rows = [conditioning.observation(obs[p :: len(texts)], text) for p, text in enumerate(texts)]
    out = torch.empty(obs.shape[0], conditioning.obs_dim, dtype=obs.dtype)
    for p, part in enumerate(rows):
        out[p :: len(texts)] = part
    return out
