"""The derived seeds, pinned: each against its definition written out, and apart from the others."""

from __future__ import annotations

import hashlib
import json

import numpy as np

from vlafail_rl import _seeds


def _ss(*parts: int) -> int:
    return int(np.random.SeedSequence(list(parts)).generate_state(1)[0])


def test_each_seed_is_its_definition():
    for base in (0, 1, 7, 2**32 + 5, 123456789):
        low = base & 0xFFFFFFFF
        for i in (0, 1, 5, 999):
            assert _seeds.env_episode_seed(base, 0, i) == _ss(low, 0, i) % 2**31
            assert _seeds.env_episode_seed(base, 3, i) == _ss(low, 3, i) % 2**31
            assert _seeds.collection_episode_seed(base, i) == _ss(low, 7, i) % 2**31
            assert _seeds.baseline_episode_seed(base, i) == _ss(low, 0xBA5E, i)
            assert _seeds.unseeded_episode_seed(i, base % 50) == _ss(i, base % 50)
    for suite in ("id", "heavy", "obs-noise"):
        h = hashlib.sha256(json.dumps(suite).encode()).hexdigest()[:16]
        assert _seeds.suite_seed(2, suite) == 2100 + int(h, 16) % 100_000
    assert _seeds.perturbation_seed(5) == 5 ^ 0x5EED


def test_uses_draw_apart_and_stay_in_range():
    seeds = [_seeds.collection_episode_seed(0, i) for i in range(200)]
    assert len(set(seeds)) == 200 and all(0 <= s < 2**31 for s in seeds)
    env = {_seeds.env_episode_seed(0, 0, i) for i in range(200)}
    assert not env & set(seeds)  # the env's own sequence and a collection's do not overlap
    assert _seeds.suite_seed(0, "id") != _seeds.suite_seed(0, "heavy")
    assert _seeds.suite_seed(1, "id") - _seeds.suite_seed(0, "id") == 1000


def test_the_pipelines_seeds():
    seeds = _seeds.PipelineSeeds(2)
    assert seeds.calibration() == 2001
    assert seeds.suite("heavy") == _seeds.suite_seed(2, "heavy")
    assert seeds.replay(1, 3) == 1_000_006 and seeds.replay(0, 3) == 3
    assert seeds.noise(None, 1) is None and seeds.noise(5, 0) == 5 and seeds.noise(5, 2) == 7
