"""Replay in blocks of samples gives the scores of the one-pass definition, bit for bit.

The reference below is the replay as defined (and as it ran before blocks): all ``T * n``
samples of an episode in one :meth:`FlowPolicy.predict_action_chunk` from one draw of
the episode's generator, then Diff's flow times and noises from the same generator, one
velocity pass over all ``T * n`` evaluations. ``benchmarks/bench_replay.py`` measures the
speed; these tests pin that the faster path changes no value, at 1 and 2 threads.
"""

from __future__ import annotations

import contextlib
import os

import pytest
import torch

from vlafail_rl.data.replay import replay_scores
from vlafail_rl.data.rollouts import Episode
from vlafail_rl.detectors import ace_cell_size, ace_scores, stac_scores
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer
from vlafail_rl.policies.flow import REPLAY_BLOCK

THREADS = [1, 2] if (os.cpu_count() or 1) >= 2 else [1]
SMALL = dict(width=32, depth=1, heads=2)


@contextlib.contextmanager
def torch_threads(n: int):
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def make_policy(**arch) -> FlowPolicy:
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=42, action_dim=4, **arch)
    return FlowPolicy(cfg, Normalizer.fit(torch.randn(64, 42), torch.randn(64, 4))).eval()


def make_episode(policy: FlowPolicy, steps: int) -> Episode:
    gen = torch.Generator().manual_seed(7)
    obs = torch.randn(steps, 42, generator=gen)
    chunks = policy.predict_action_chunk(obs, generator=gen)
    return Episode(3, 0, False, {"observation": obs, "chunk": chunks}, {})


def reference_scores(
    policy: FlowPolicy, episode: Episode, n: int, cell: torch.Tensor, seed: int
) -> dict[str, torch.Tensor]:
    """ACE, STAC and Diff from their definitions, every policy call in one pass."""
    obs, executed = episode.steps["observation"], episode.steps["chunk"]
    steps, h, d = executed.shape
    gen = torch.Generator().manual_seed(seed)
    # the shared samples first: n random prior noises per step, K Euler steps
    with torch.no_grad():
        flat = policy.predict_action_chunk(obs.repeat_interleave(n, dim=0), generator=gen)
    sampled = flat.reshape(steps, n, h, d)
    # Diff (registry order ace, diff, stac): flow times and noises, then the velocity error
    t = torch.rand(steps, n, generator=gen)
    eps = torch.randn(steps, n, h, d, generator=gen)
    with torch.no_grad():
        a1 = policy.normalizer.normalize_action(executed).unsqueeze(1)
        tt = t[..., None, None]
        a_t = (1.0 - tt) * eps + tt * a1
        ctx = policy._context(obs, None).repeat_interleave(n, dim=0)
        v = policy.velocity(ctx, a_t.reshape(steps * n, h, d), t.reshape(-1)).reshape(a_t.shape)
        diff = (v - (a1 - eps)).square().mean(dim=(1, 2, 3))
    return {
        "ace": ace_scores(sampled, cell).reshape(-1, 1),
        "diff": diff.reshape(-1, 1),
        "stac": stac_scores(sampled, executed=policy.config.executed).reshape(-1, 1),
    }


@pytest.mark.parametrize(
    "n_threads, arch, steps",
    [
        (1, SMALL, 5),  # 160 samples: passes of 64, 64, 32
        (1, {}, 3),  # the default architecture (the benchmark's): 96 samples, passes 64 and 32
        (THREADS[-1], {}, 3),  # how replay runs here: the default threads (2 cores)
    ],
    ids=["1thread-small", "1thread-default", f"{THREADS[-1]}thread-default"],
)
def test_replay_scores_equal_the_one_pass_definition(n_threads, arch, steps):
    policy = make_policy(**arch)
    episode = make_episode(policy, steps)
    n = 32
    assert steps * n > REPLAY_BLOCK  # the replay does split the episode
    cell = ace_cell_size(episode.steps["chunk"], 0.1)
    with torch_threads(n_threads):
        got = replay_scores(policy, episode, ("ace", "stac", "diff"), n, cell, seed=11)
        want = reference_scores(policy, episode, n, cell, seed=11)
    for k in ("ace", "stac", "diff"):
        assert torch.equal(got[k], want[k]), k
    assert bool((want["ace"] > 0).any()) and bool((want["stac"][1:] > 0).all())  # not trivial


# At one thread: the many tiny passes of small blocks crawl at two threads while other jobs
# hold the cores (the replay test above covers two threads).
@pytest.mark.parametrize("block", [1, 5, 7, 20])
@pytest.mark.parametrize("arch", [SMALL, {}], ids=["small", "default"])
def test_any_block_gives_the_one_pass_samples_and_losses(arch, block):
    policy = make_policy(**arch)
    obs = torch.randn(3, 42, generator=torch.Generator().manual_seed(2))
    n = 8

    def draw(b):
        return policy.sample_chunks(obs, n, generator=torch.Generator().manual_seed(4), block=b)

    chunks = policy.predict_action_chunk(obs)
    t = torch.rand(3, n, generator=torch.Generator().manual_seed(5))
    eps = torch.randn(3, n, 16, 4, generator=torch.Generator().manual_seed(6))
    with torch_threads(1), torch.no_grad():
        assert torch.equal(draw(block), draw(None))
        one_pass = policy.flow_loss(obs, chunks, t, eps, block=None)
        assert torch.equal(policy.flow_loss(obs, chunks, t, eps, block=block), one_pass)


def test_blocks_with_images_give_the_one_pass_samples():
    policy = make_policy(**SMALL, image_size=8)
    gen = torch.Generator().manual_seed(3)
    obs = torch.randn(3, 42, generator=gen)
    pixels = torch.randint(0, 256, (3, 8, 8, 3), dtype=torch.uint8, generator=gen)
    n = 8
    with torch_threads(1), torch.no_grad():
        got = policy.sample_chunks(obs, n, pixels, torch.Generator().manual_seed(1), block=5)
        want = policy.predict_action_chunk(
            obs.repeat_interleave(n, dim=0),
            pixels=pixels.repeat_interleave(n, dim=0),
            generator=torch.Generator().manual_seed(1),
        )
    assert torch.equal(got, want.reshape(3, n, 16, 4))  # blocks of 5 rows across observations
    chunks = policy.predict_action_chunk(obs, pixels=pixels)
    t, eps = torch.rand(3, n), torch.randn(3, n, 16, 4)
    with torch_threads(1), torch.no_grad():
        assert torch.equal(
            policy.flow_loss(obs, chunks, t, eps, pixels, block=n),
            policy.flow_loss(obs, chunks, t, eps, pixels, block=None),
        )


@pytest.mark.parametrize("block", [0, -3, 2.5, True])
def test_a_bad_block_is_refused(block):
    policy = make_policy(**SMALL)
    obs = torch.randn(2, 42)
    with pytest.raises(ValueError, match="block"):
        policy.sample_chunks(obs, 4, block=block)
    with pytest.raises(ValueError, match="block"):
        policy.flow_loss(
            obs, torch.zeros(2, 16, 4), torch.rand(2, 4), torch.randn(2, 4, 16, 4), block=block
        )
