"""LLMD statistics and scores against a brute-force implementation of the definition."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vlafail_rl.detectors import LLMDAccumulator, LLMDStatistics


def brute_force_llmd(train: np.ndarray, test: np.ndarray, lam: float, token_wise: bool):
    """Definition from docs/method.md with numpy, explicit inverses, float64."""
    n, h, f = train.shape
    scores = np.zeros(test.shape[0])
    for b in range(test.shape[0]):
        best = -np.inf
        for s in range(h):
            data = train[:, s, :] if token_wise else train.reshape(n * h, f)
            mu = data.mean(axis=0)
            sigma = (data - mu).T @ (data - mu) / data.shape[0] + lam * np.eye(f)
            d = test[b, s] - mu
            best = max(best, float(d @ np.linalg.inv(sigma) @ d))
        scores[b] = best
    return scores


def correlated(rng, n, h, f, scale=1.0):
    mix = rng.normal(size=(h, f, f))
    base = rng.normal(size=(n, h, f))
    return np.einsum("nhf,hgf->nhg", base, mix) * scale + rng.normal(size=(h, f)) * 3


@pytest.mark.parametrize("token_wise", [True, False])
@pytest.mark.parametrize("batch_sizes", [[50], [7, 13, 30], [1] * 20 + [30]])
def test_streaming_fit_and_score_match_brute_force(token_wise, batch_sizes):
    rng = np.random.default_rng(0)
    h, f = 3, 5
    train = correlated(rng, sum(batch_sizes), h, f)
    test = correlated(rng, 6, h, f, scale=2.0)
    splits = np.cumsum(batch_sizes)[:-1]
    batches = (torch.from_numpy(b).float() for b in np.split(train, splits))
    stats = LLMDStatistics.fit(batches, lam=1e-3, token_wise=token_wise)
    train32 = torch.from_numpy(train).float().double().numpy()  # what the fit saw
    expected = brute_force_llmd(train32, test, 1e-3, token_wise)
    got = stats.score(torch.from_numpy(test))
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-9)
    np.testing.assert_allclose(
        stats.score(torch.from_numpy(test), method="solve").numpy(), expected, rtol=1e-9
    )
    assert stats.num_samples == sum(batch_sizes)
    assert got.dtype == torch.float64


def test_statistics_are_biased_covariance_in_float64():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 2, 3)) + 1e4  # a large offset: naive sums would lose precision
    stats = LLMDStatistics.fit([torch.from_numpy(x[:25]), torch.from_numpy(x[25:])])
    for s in range(2):
        np.testing.assert_allclose(stats.mean[s].numpy(), x[:, s].mean(0), rtol=1e-14)
        np.testing.assert_allclose(
            stats.covariance[s].numpy(), np.cov(x[:, s].T, bias=True), rtol=1e-10, atol=1e-12
        )


def test_identity_covariance_gives_squared_euclidean_distance():
    # Statistics with mu = 0 and Sigma = I (lambda = 0) score ||f||^2 max over tokens.
    h, f = 4, 6
    stats = LLMDStatistics(
        mean=torch.zeros(h, f),
        covariance=torch.eye(f).expand(h, f, f).clone(),
        lam=0.0,
        num_tokens=h,
    )
    x = torch.randn(10, h, f, dtype=torch.float64)
    expected = x.square().sum(-1).amax(-1)
    torch.testing.assert_close(stats.score(x), expected, rtol=1e-12, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 6), st.integers(0, 2**31 - 1))
def test_whitened_data_has_identity_statistics(h, f, seed):
    # Fitting on data that is exactly white (zero mean, identity biased covariance per token)
    # makes LLMD equal the squared Euclidean norm.
    rng = np.random.default_rng(seed)
    n = 4 * f + 8
    x = rng.normal(size=(n, h, f))
    for s in range(h):
        xs = x[:, s] - x[:, s].mean(0)
        chol = np.linalg.cholesky(xs.T @ xs / n)
        x[:, s] = xs @ np.linalg.inv(chol).T
    stats = LLMDStatistics.fit([torch.from_numpy(x)], lam=0.0)
    probe = torch.from_numpy(rng.normal(size=(5, h, f)))
    torch.testing.assert_close(
        stats.score(probe), probe.square().sum(-1).amax(-1), rtol=1e-8, atol=1e-8
    )


def test_whitening_is_as_accurate_as_cholesky_solves_on_ill_conditioned_covariance():
    rng = np.random.default_rng(2)
    f = 32
    q, _ = np.linalg.qr(rng.normal(size=(f, f)))
    eig = np.logspace(0, -8, f)  # condition number 1e8
    cov = (q * eig) @ q.T
    stats = LLMDStatistics(torch.zeros(1, f), torch.from_numpy(cov)[None], lam=0.0, num_tokens=1)
    x = torch.from_numpy(rng.normal(size=(64, 1, f)))
    whiten = stats.score(x, method="whiten")
    solve = stats.score(x, method="solve")
    exact = torch.from_numpy(
        np.einsum("bi,ij,bj->b", x[:, 0].numpy(), np.linalg.solve(cov, np.eye(f)), x[:, 0].numpy())
    )
    torch.testing.assert_close(whiten, solve, rtol=1e-9, atol=0)
    torch.testing.assert_close(whiten, exact, rtol=1e-6, atol=0)


def test_memory_does_not_grow_with_dataset_size():
    acc = LLMDAccumulator()
    for _ in range(50):
        acc.update(torch.randn(64, 4, 8))
    assert acc._m2.shape == (4, 8, 8) and acc._mean.shape == (4, 8)
    assert acc.count == 3200


def test_save_load_round_trip_and_metadata(tmp_path):
    feats = [torch.randn(100, 4, 8)]
    stats = LLMDStatistics.fit(
        feats, lam=1e-4, token_wise=False, noise_seed=7, checkpoint_fingerprint="abc123"
    )
    path = stats.save(tmp_path / "stats.safetensors")
    loaded = LLMDStatistics.load(
        path, expected_fingerprint="abc123", expected_shape=(4, 8), expected_noise_seed=7
    )
    assert (loaded.lam, loaded.token_wise, loaded.noise_seed, loaded.checkpoint_fingerprint) == (
        1e-4,
        False,
        7,
        "abc123",
    )
    assert loaded.num_samples == 100 and loaded.num_tokens == 4
    probe = torch.randn(3, 4, 8)
    torch.testing.assert_close(loaded.score(probe), stats.score(probe), rtol=0, atol=0)
    assert not (tmp_path / "stats.safetensors.tmp").exists()


def test_load_rejects_mismatches_and_corrupt_files(tmp_path):
    stats = LLMDStatistics.fit(
        [torch.randn(50, 2, 3)], checkpoint_fingerprint="ckpt-A", noise_seed=1
    )
    path = stats.save(tmp_path / "s.safetensors")
    with pytest.raises(ValueError, match="fitted for checkpoint 'ckpt-A', not 'ckpt-B'"):
        LLMDStatistics.load(path, expected_fingerprint="ckpt-B")
    with pytest.raises(ValueError, match=r"\(H, F\) = \(2, 3\).*\(2, 4\)"):
        LLMDStatistics.load(path, expected_shape=(2, 4))
    with pytest.raises(ValueError, match="prior-noise seed 1, not 2"):
        LLMDStatistics.load(path, expected_noise_seed=2)
    truncated = tmp_path / "trunc.safetensors"
    truncated.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        LLMDStatistics.load(truncated)
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="safetensors"):
        LLMDStatistics.load(garbage)
    with pytest.raises(FileNotFoundError):
        LLMDStatistics.load(tmp_path / "missing.safetensors")


@pytest.mark.parametrize(
    ("features", "match"),
    [
        (torch.randn(4, 8), r"\[B, H, F\]"),
        (torch.full((2, 2, 3), float("nan")), "non-finite"),
        (torch.tensor([[[1.0, float("inf"), 0.0]] * 2] * 2), "non-finite"),
        (torch.ones(2, 2, 3, dtype=torch.int64), "floating point"),
        (torch.randn(2, 3, 3), r"\[B, 3, 3\].*\[B, 2, 3\]"),
        (torch.randn(2, 2, 4), r"\[B, 2, 4\].*\[B, 2, 3\]"),
    ],
)
def test_score_rejects_bad_features(features, match):
    stats = LLMDStatistics.fit([torch.randn(50, 2, 3)])
    with pytest.raises(ValueError, match=match):
        stats.score(features)


def test_fit_rejects_empty_data_inconsistent_shapes_and_singular_covariance():
    with pytest.raises(ValueError, match="empty"):
        LLMDStatistics.fit([])
    with pytest.raises(ValueError, match="earlier batches"):
        LLMDStatistics.fit([torch.randn(5, 2, 3), torch.randn(5, 2, 4)])
    with pytest.raises(ValueError, match="not positive definite"):
        LLMDStatistics.fit([torch.ones(10, 2, 3)], lam=0.0)
    with pytest.raises(ValueError, match="lam must be"):
        LLMDStatistics.fit([torch.randn(10, 2, 3)], lam=-1.0)
    # lambda regularisation makes constant features scorable.
    stats = LLMDStatistics.fit([torch.ones(10, 2, 3)], lam=1e-6)
    assert float(stats.score(torch.ones(1, 2, 3))) == 0.0
