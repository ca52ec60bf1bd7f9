"""FAIL fusion and the ACE / STAC / Diff baselines against brute-force references."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
import torch

from vlafail_rl.detectors import (
    ace_cell_size,
    ace_scores,
    diff_scores,
    mmd_rbf_median,
    or_alarm,
    rank_fusion,
    sample_diff_inputs,
    stac_scores,
)
from vlafail_rl.metrics import aucpdt, aucpr


# ----------------------------------------------------------------------------- fusion
def brute_force_rank_fusion(a, b):
    pooled_a = [v for e in a for v in e]
    pooled_b = [v for e in b for v in e]
    rank = lambda pool, v: sum(p <= v for p in pool) / len(pool)  # noqa: E731
    return [
        [max(rank(pooled_a, x), rank(pooled_b, y)) for x, y in zip(ea, eb, strict=True)]
        for ea, eb in zip(a, b, strict=True)
    ]


@pytest.mark.parametrize("seed", range(10))
def test_rank_fusion_matches_brute_force_with_ties(seed):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 6, size=int(rng.integers(1, 8)))
    a = [rng.integers(0, 4, size=n).astype(float) for n in lengths]
    b = [rng.normal(size=n) for n in lengths]
    got = rank_fusion(a, b)
    for g, e in zip(got, brute_force_rank_fusion(a, b), strict=True):
        np.testing.assert_allclose(g, e, rtol=0, atol=1e-15)


def test_rank_fusion_is_invariant_to_monotone_transforms_of_each_detector():
    rng = np.random.default_rng(0)
    a = [rng.normal(size=5) for _ in range(6)]
    b = [rng.normal(size=5) for _ in range(6)]
    failed = [True, False, True, False, False, True]
    fused = rank_fusion(a, b)
    fused_t = rank_fusion([np.exp(x) for x in a], [3 * x + 1 for x in b])
    for x, y in zip(fused, fused_t, strict=True):
        np.testing.assert_array_equal(x, y)
    assert aucpr(fused, failed) == aucpr(fused_t, failed)
    assert aucpdt(fused, failed) == aucpdt(fused_t, failed)


def test_rank_fusion_of_a_detector_with_itself_preserves_its_metrics():
    rng = np.random.default_rng(1)
    a = [rng.normal(size=int(rng.integers(1, 8))) for _ in range(12)]
    failed = [i % 3 == 0 for i in range(12)]
    fused = rank_fusion(a, a)
    assert aucpdt(fused, failed) == pytest.approx(aucpdt(a, failed), abs=1e-12)


def test_rank_fusion_rejects_mismatched_episodes():
    with pytest.raises(ValueError, match="2 episodes but detector 0 has 1"):
        rank_fusion([[1.0]], [[1.0], [2.0]])
    with pytest.raises(ValueError, match="episode 0 has 2 steps for detector 0 but 1"):
        rank_fusion([[1.0, 2.0]], [[1.0]])
    with pytest.raises(ValueError, match="non-finite"):
        rank_fusion([[1.0, math.nan]], [[1.0, 2.0]])


def test_or_alarm_is_strict_or_for_tensors_and_arrays_and_any_number_of_members():
    acc = torch.tensor([0.5, 0.6, 0.1, 0.1])
    llmd = torch.tensor([1.0, 1.0, 2.0, 1.5])
    assert or_alarm([acc, llmd], [0.5, 1.5]).tolist() == [False, True, True, False]
    assert or_alarm([acc.numpy(), llmd.numpy()], [0.5, 1.5]).tolist() == [False, True, True, False]
    third = torch.tensor([9.0, 0.0, 0.0, 0.0])
    assert or_alarm([acc, llmd, third], [0.5, 1.5, 8.0]).tolist() == [True, True, True, False]
    with pytest.raises(ValueError, match="differ"):
        or_alarm([acc, llmd[:2]], [0.5, 1.5])
    with pytest.raises(ValueError, match="one threshold per member"):
        or_alarm([acc, llmd], [0.5])


def test_fail_alarm_is_one_definition_in_the_transform_the_metrics_and_the_readings():
    """The live monitor, the thresholded metrics and the report read FAIL's alarm from
    or_alarm: its per-episode indicator equals the brute-force OR on random scores."""
    from vlafail_rl.metrics.summary import fail_alarm_indicator

    rng = np.random.default_rng(0)
    acc = [rng.random(n) for n in (3, 7, 5)]
    llmd = [rng.random(n) * 10 for n in (3, 7, 5)]
    got = fail_alarm_indicator([acc, llmd], [0.7, 6.0])
    for a, b, g in zip(acc, llmd, got, strict=True):
        brute = [float(x > 0.7 or y > 6.0) for x, y in zip(a, b, strict=True)]
        assert g.tolist() == brute


# -------------------------------------------------------------------------------- ACE
def brute_force_ace(samples, cell):
    n, h, d = samples.shape
    total = 0.0
    for i in range(h):
        counts = Counter(
            tuple(math.floor(samples[j, i, k] / cell[k]) for k in range(d)) for j in range(n)
        )
        total += -sum(c / n * math.log(c / n) for c in counts.values())
    return total / h


@pytest.mark.parametrize("seed", range(8))
def test_ace_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    samples = rng.normal(size=(2, 16, 5, 3))
    calib = rng.normal(size=(100, 3))
    cell = ace_cell_size(torch.from_numpy(calib), alpha=float(rng.choice([0.05, 0.3, 1.0])))
    got = ace_scores(torch.from_numpy(samples), cell)
    for b in range(2):
        assert got[b].item() == pytest.approx(brute_force_ace(samples[b], cell.numpy()), abs=1e-12)


def test_ace_closed_forms():
    # N samples in N distinct cells: log N; all in one cell: 0.
    spread = torch.arange(8.0).reshape(8, 1, 1).expand(8, 3, 2).clone()
    assert ace_scores(spread, torch.ones(2)).item() == pytest.approx(math.log(8))
    assert ace_scores(torch.zeros(8, 3, 2), torch.ones(2)).item() == 0.0
    cell = ace_cell_size(torch.tensor([[0.0, 5.0], [2.0, 5.0]]), 0.1)
    torch.testing.assert_close(cell, torch.tensor([0.2, 0.1]))
    with pytest.raises(ValueError, match="cell_size"):
        ace_scores(spread, torch.ones(3))
    with pytest.raises(ValueError, match="alpha"):
        ace_cell_size(torch.zeros(3, 2), 0.0)


# ------------------------------------------------------------------------------- STAC
def brute_force_mmd(x, y):
    z = np.concatenate([x, y])
    m = len(z)
    dists = [np.linalg.norm(z[i] - z[j]) for i in range(m) for j in range(i + 1, m)]
    sigma2 = max(np.median(dists) ** 2, 1e-12)
    k = lambda a, b: math.exp(-np.sum((a - b) ** 2) / (2 * sigma2))  # noqa: E731
    kxx = np.mean([k(a, b) for a in x for b in x])
    kyy = np.mean([k(a, b) for a in y for b in y])
    kxy = np.mean([k(a, b) for a in x for b in y])
    return kxx + kyy - 2 * kxy


@pytest.mark.parametrize("seed", range(6))
def test_stac_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    t_len, n, h, d, r = 4, 8, 6, 2, 2
    samples = rng.normal(size=(t_len, n, h, d))
    samples[2] += 3.0  # a distribution jump
    got = stac_scores(torch.from_numpy(samples), executed=r, overlap=3)
    expected = [0.0] + [
        brute_force_mmd(
            samples[k - 1, :, r : r + 3].reshape(n, -1), samples[k, :, :3].reshape(n, -1)
        )
        for k in range(1, t_len)
    ]
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-9, atol=1e-12)
    cum = stac_scores(torch.from_numpy(samples), executed=r, overlap=3, cumulative=True)
    np.testing.assert_allclose(cum.numpy(), np.cumsum(expected), rtol=1e-9, atol=1e-12)
    assert got[2] > 3 * got[1]  # the jump between steps 1 and 2 is seen


def test_mmd_zero_for_identical_sets_and_stac_validates():
    x = torch.randn(10, 4, dtype=torch.float64)
    assert abs(mmd_rbf_median(x, x).item()) < 1e-12
    with pytest.raises(ValueError, match="R=6"):
        stac_scores(torch.randn(3, 4, 6, 2), executed=6)


# ------------------------------------------------------------------------------- Diff
def test_diff_matches_direct_flow_matching_loss():
    gen = torch.Generator().manual_seed(0)
    b, n, h, d = 3, 5, 4, 2
    weight = torch.randn(d, d, generator=gen, dtype=torch.float64)
    a1 = torch.randn(b, h, d, generator=gen, dtype=torch.float64)

    def velocity(a_t, t):
        return a_t @ weight + t[..., None, None]

    t, eps = sample_diff_inputs(b, n, h, d, generator=gen, dtype=torch.float64)
    got = diff_scores(velocity, a1, t, eps)
    for i in range(b):
        losses = []
        for j in range(n):
            a_t = (1 - t[i, j]) * eps[i, j] + t[i, j] * a1[i]
            losses.append(((a_t @ weight + t[i, j] - (a1[i] - eps[i, j])) ** 2).mean())
        assert got[i].item() == pytest.approx(torch.stack(losses).mean().item(), rel=1e-12)
    shared = diff_scores(velocity, a1, t[0], eps)
    assert shared.shape == (b,)


def test_diff_validates_shapes():
    a1 = torch.randn(2, 4, 3)
    t, eps = sample_diff_inputs(2, 6, 4, 3)
    with pytest.raises(ValueError, match="velocity_fn returned"):
        diff_scores(lambda a, s: a[:, :1], a1, t, eps)
    with pytest.raises(ValueError, match="noises must be"):
        diff_scores(lambda a, s: a, a1, t, eps[:, :, :2])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        diff_scores(lambda a, s: a, a1, t + 2, eps)
