"""Several collections through one collector (collect_suites, EnvSequence): the episodes are
the ones each collection gives alone, bit for bit; workers start once per group; a partly
collected suite is completed; collections that differ in more than their suite are refused."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

import vlafail_rl.data.collecting as collecting
from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts, collect_suites, load_rollouts
from vlafail_rl.envs import ChunkConfig, make_env
from vlafail_rl.envs.sequence import EnvSequence

pytestmark = pytest.mark.slow

# (suite, episodes, base seed): latency keeps actions in its state, so it runs apart
SUITES = [("id", 2, 5), ("heavy", 3, 6), ("latency", 1, 7)]


def _configs(ckpt, root, **kw):
    path, stats = ckpt
    return [
        CollectConfig(
            ckpt=path, stats=stats, suite=s, episodes=n, seed=seed, out=root / s, workers=2, **kw
        )
        for s, n, seed in SUITES
    ]


def _same(a, b):
    assert [e.index for e in a] == [e.index for e in b] and a
    for x, y in zip(a, b, strict=True):
        assert x.seed == y.seed and x.meta == y.meta and x.steps.keys() == y.steps.keys()
        for key in x.steps:
            assert torch.equal(x.steps[key], y.steps[key]), (x.meta["suite"], x.index, key)


def test_suites_collected_together_are_the_ones_collected_alone(ckpt, tmp_path, monkeypatch):
    # alone: spawned workers; together: workers forked from the fork server (the default)
    alone = _configs(ckpt, tmp_path / "alone", start_method="spawn")
    for cfg in alone:
        collect_rollouts(cfg, progress=False)
    together = _configs(ckpt, tmp_path / "together")
    # one episode of id already there (an interrupted run): only the missing ones are collected
    collect_rollouts(replace(together[0], episodes=1), progress=False)
    first = (tmp_path / "together" / "id" / "episodes" / "ep_000000.safetensors").read_bytes()
    started = []
    original = collecting._make_collector

    def counting(cfg, makers, *args):  # a spy: the real collector is built
        started.append(len(makers))
        return original(cfg, makers, *args)

    monkeypatch.setattr(collecting, "_make_collector", counting)
    outs = collect_suites(together, progress=False)
    assert outs == [c.out for c in together]
    # id's last episode and heavy's three in one collector of 2 workers, latency in another
    assert started == [2, 1]
    assert (outs[0] / "episodes" / "ep_000000.safetensors").read_bytes() == first
    for a, b in zip(alone, together, strict=True):
        _same(load_rollouts(a.out), load_rollouts(b.out))
    # everything stored: a second call starts no worker
    collect_suites(together, progress=False)
    assert started == [2, 1]


def test_collections_that_differ_in_more_than_their_suite_are_refused(ckpt, tmp_path):
    cfgs = _configs(ckpt, tmp_path)
    with pytest.raises(ValueError, match="also differ in noise"):
        collect_suites([cfgs[0], replace(cfgs[1], noise="parallel")], progress=False)
    with pytest.raises(ValueError, match="two collections write one folder"):
        collect_suites([cfgs[0], replace(cfgs[1], out=cfgs[0].out)], progress=False)
    assert not any(tmp_path.iterdir())  # refused before anything was written


def test_env_sequence_runs_each_block_and_refuses_another_spec():
    chunk = ChunkConfig(16, 8)

    def block(suite, seeds):
        return (
            lambda: make_env("PickCube", suite, chunk=chunk, seed_schedule=list(seeds)),
            len(seeds),
        )

    env = EnvSequence([block("id", [11, 12]), block("heavy", [21])])
    seen = []
    try:
        td = env.reset()
        env.reset()  # a second reset without a step is the same episode
        for _ in range(3):
            seen.append((env.block, int(td["episode_seed"].reshape(-1)[0])))
            td = env.rand_step(td)  # one step, then the next episode
            td = env.reset()
        assert seen == [(0, 11), (0, 12), (1, 21)]
        assert env.env.suite_spec.name == "heavy"
    finally:
        env.close()
    env = EnvSequence([block("id", [11]), block("latency", [21])])
    try:
        td = env.rand_step(env.reset())
        with pytest.raises(ValueError, match="block 1's env has another full_observation_spec"):
            env.reset()
    finally:
        env.close()
