"""ACC, batch and incremental, against a loop-by-loop transcription of the definition."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vlafail_rl.detectors import ACCConfig, ACCState, acc_scores, acc_step, acc_update


def brute_force_acc(chunks, r, o, v_min, alpha, velocity_norm):
    """docs/method.md, 1-based indices translated literally, plain Python floats."""
    t_len, _, d_len = chunks.shape
    raw = [0.0]
    for k in range(1, t_len):
        total = 0.0
        for d in range(d_len):
            head = [chunks[k, i, d] for i in range(o)]
            v = max(max(head) - min(head), v_min) if velocity_norm else 1.0
            err = sum(abs(chunks[k - 1, r + i, d] - chunks[k, i, d]) for i in range(o))
            total += err / v
        raw.append(total / (d_len * o))
    smoothed, s = [], 0.0
    for k, x in enumerate(raw):
        s = 0.0 if k == 0 else alpha * s + (1 - alpha) * x
        smoothed.append(s)
    return np.array(smoothed)


@pytest.mark.parametrize("seed", range(12))
def test_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    h = int(rng.integers(2, 9))
    r = int(rng.integers(1, h))
    o = int(rng.integers(1, h - r + 1))
    t_len = int(rng.integers(1, 7))
    d = int(rng.integers(1, 4))
    chunks = rng.normal(size=(t_len, h, d)) * rng.choice([1e-4, 1.0])
    v_min = float(rng.choice([1e-3, 0.5]))
    alpha = float(rng.choice([0.0, 0.5, 0.9]))
    for velocity_norm in (True, False):
        got = acc_scores(torch.from_numpy(chunks), r, o, v_min, alpha, velocity_norm)
        expected = brute_force_acc(chunks, r, o, v_min, alpha, velocity_norm)
        np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12, atol=1e-15)


def test_batched_leading_dimensions_equal_per_episode():
    chunks = torch.randn(2, 3, 5, 8, 3, dtype=torch.float64)
    batched = acc_scores(chunks, executed=4)
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(batched[i, j], acc_scores(chunks[i, j], executed=4))


def test_overlap_defaults_to_h_minus_r_and_alpha_zero_is_raw():
    chunks = torch.randn(6, 8, 3, dtype=torch.float64)
    torch.testing.assert_close(acc_scores(chunks, 3), acc_scores(chunks, 3, overlap=5))
    raw = acc_scores(chunks, 3, ema=0.0)
    expected = brute_force_acc(chunks.numpy(), 3, 5, 1e-3, 0.0, True)
    np.testing.assert_allclose(raw.numpy(), expected, rtol=1e-12)
    assert raw[0] == 0.0


def consistent_chunks(rng, t_len, h, r, d):
    """Chunks cut from one smooth trajectory, shifted by R each step: perfectly consistent."""
    traj = np.cumsum(rng.normal(size=(t_len * r + h, d)), axis=0)
    return np.stack([traj[k * r : k * r + h] for k in range(t_len)])


@settings(max_examples=60, deadline=None)
@given(
    st.integers(2, 10),
    st.integers(1, 6),
    st.integers(1, 4),
    st.integers(0, 2**31 - 1),
    st.booleans(),
)
def test_zero_for_perfectly_consistent_chunks(h, t_len, d, seed, velocity_norm):
    rng = np.random.default_rng(seed)
    r = int(rng.integers(1, h))
    chunks = torch.from_numpy(consistent_chunks(rng, t_len, h, r, d))
    scores = acc_scores(chunks, r, velocity_norm=velocity_norm)
    assert torch.count_nonzero(scores) == 0


def test_velocity_normalisation_closed_form():
    # One dimension; the current chunk's overlap spans 2.0, the previous one's suffix is
    # offset by 1.0 everywhere: raw = 1.0 / 2.0 (normalised) or 1.0 (ablation).
    prev = torch.tensor([[0.0], [0.0], [1.0], [2.0], [3.0]], dtype=torch.float64)
    cur = torch.tensor([[0.0], [1.0], [2.0], [9.0], [9.0]], dtype=torch.float64)
    chunks = torch.stack([prev + 1.0, cur]).unsqueeze(0)  # prev[2:5] + 1 vs cur[0:3]
    chunks[0, 0, 2:] = cur[:3].squeeze(-1)[:, None] + 1.0
    assert acc_scores(chunks, 2, ema=0.0)[0, 1].item() == pytest.approx(0.5)
    assert acc_scores(chunks, 2, ema=0.0, velocity_norm=False)[0, 1].item() == pytest.approx(1.0)
    # A stationary chunk is clamped at v_min.
    still = torch.zeros(2, 4, 1, dtype=torch.float64)
    still[0, 2:] = 0.01
    assert acc_scores(still, 2, ema=0.0, v_min=0.1)[1].item() == pytest.approx(0.1)


@pytest.mark.parametrize("seed", range(5))
def test_incremental_form_equals_batch_form_with_partial_resets(seed):
    rng = np.random.default_rng(seed)
    n_envs, h, r, d = 4, 6, 2, 3
    cfg = ACCConfig(executed=r, overlap=3, v_min=1e-2, ema=0.8)
    # Each env runs episodes of different lengths back to back; resets are per env.
    lengths = [rng.integers(1, 6, size=4) for _ in range(n_envs)]
    episodes = [[torch.from_numpy(rng.normal(size=(int(n), h, d))) for n in ls] for ls in lengths]
    streams = [torch.cat(eps) for eps in episodes]
    starts = [set(np.cumsum([0, *ls[:-1]]).tolist()) for ls in lengths]
    total = min(s.shape[0] for s in streams)
    state = ACCState.zeros(n_envs, h, d, dtype=torch.float64)
    online = torch.zeros(n_envs, total, dtype=torch.float64)
    for k in range(total):
        reset = torch.tensor([k in starts[e] for e in range(n_envs)])
        state.reset_(reset)
        _, smoothed = acc_step(state, torch.stack([s[k] for s in streams]), cfg)
        online[:, k] = smoothed
    for e in range(n_envs):
        offline = torch.cat([acc_scores(ep, r, 3, 1e-2, 0.8) for ep in episodes[e]])[:total]
        torch.testing.assert_close(online[e], offline, rtol=1e-12, atol=1e-14)


def test_partial_reset_clears_only_masked_envs():
    state = ACCState.zeros(3, 4, 2, dtype=torch.float64)
    cfg = ACCConfig(executed=2)
    acc_step(state, torch.randn(3, 4, 2, dtype=torch.float64), cfg)
    acc_step(state, torch.randn(3, 4, 2, dtype=torch.float64), cfg)
    before = state.smoothed.clone()
    assert bool((before > 0).all())
    state.reset_(torch.tensor([False, True, False]))
    assert state.smoothed[1] == 0 and not state.has_prev[1]
    torch.testing.assert_close(state.smoothed[[0, 2]], before[[0, 2]])
    assert bool(state.has_prev[[0, 2]].all())
    with pytest.raises(ValueError, match="2 entries but the state holds 3"):
        state.reset_(torch.tensor([True, False]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"executed": 8}, r"R=8.*H=8"),
        ({"executed": 9}, r"R=9.*H=8"),
        ({"executed": 3, "overlap": 6}, r"O=6.*8 - 3 = 5"),
        ({"executed": 0}, "must be >= 1"),
        ({"executed": 2, "overlap": 0}, "overlap"),
        ({"executed": 2, "ema": 1.0}, r"\[0, 1\)"),
        ({"executed": 2, "ema": -0.1}, r"\[0, 1\)"),
        ({"executed": 2, "v_min": 0.0}, "v_min"),
    ],
)
def test_bad_configuration_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        acc_scores(torch.randn(3, 8, 3), **kwargs)


@pytest.mark.parametrize(
    ("chunks", "match"),
    [
        (torch.randn(8, 3), r"\[\.\.\., T, H, D\]"),
        (torch.full((2, 8, 3), float("nan")), "non-finite"),
        (torch.ones(2, 8, 3, dtype=torch.int32), "floating point"),
    ],
)
def test_bad_chunks_raise(chunks, match):
    with pytest.raises(ValueError, match=match):
        acc_scores(chunks, executed=2)


def test_step_rejects_shape_mismatch():
    state = ACCState.zeros(2, 4, 3)
    with pytest.raises(ValueError, match=r"\(2, 5, 3\).*\(2, 4, 3\)"):
        acc_step(state, torch.randn(2, 5, 3), ACCConfig(executed=2))


@pytest.mark.parametrize("seed", range(8))
def test_debiased_start_is_the_weighted_mean_of_the_raw_scores(seed):
    """start="debiased": s^k / (1 - alpha^k), i.e. sum_j (1-alpha) alpha^(k-j) raw^j over
    j = 1..k divided by the weights' sum; batch and incremental forms agree."""
    rng = np.random.default_rng(100 + seed)
    h, r, t_len = 8, 4, int(rng.integers(2, 9))
    chunks = rng.normal(size=(t_len, h, 3))
    alpha = float(rng.choice([0.5, 0.9]))
    raw = brute_force_acc(chunks, r, h - r, 1e-3, 0.0, True)  # alpha 0: the raw scores
    want = [0.0]
    for k in range(1, t_len):
        w = [(1 - alpha) * alpha ** (k - j) for j in range(1, k + 1)]
        want.append(sum(wj * raw[j] for wj, j in zip(w, range(1, k + 1), strict=True)) / sum(w))
    got = acc_scores(torch.from_numpy(chunks), r, ema=alpha, start="debiased")
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-15)
    zero = acc_scores(torch.from_numpy(chunks), r, ema=alpha)  # the default stays as written
    np.testing.assert_allclose(zero.numpy(), brute_force_acc(chunks, r, h - r, 1e-3, alpha, True))
    cfg = ACCConfig(executed=r, ema=alpha, start="debiased")
    state = ACCState.zeros(1, h, 3, dtype=torch.float64)
    step = [float(acc_step(state, torch.from_numpy(c)[None], cfg)[1]) for c in chunks]
    np.testing.assert_allclose(step, want, rtol=1e-12, atol=1e-15)
    state.reset_()
    assert float(acc_step(state, torch.from_numpy(chunks[0])[None], cfg)[1]) == 0.0


def test_unknown_ema_start_names_the_valid_ones():
    with pytest.raises(ValueError, match=r"start must be one of \('zero', 'debiased'\), got 'one'"):
        acc_scores(torch.zeros(2, 8, 3), 4, start="one")


def test_the_config_layer_offers_exactly_the_detector_ema_starts():
    # data.config stays torch-free, so it spells the names itself: they must stay the same
    from vlafail_rl.data.config import ACC_STARTS
    from vlafail_rl.detectors.acc import EMA_STARTS

    assert ACC_STARTS == EMA_STARTS


def _brute_vmin(demos, h, r, quantile, motion):
    """The rule of docs/method.md, window by window in plain Python."""
    o = h - r
    spans = []
    for path in demos:
        for start in range(0, len(path) - o + 1, r):
            window = path[start : start + o]
            span = [max(p[d] for p in window) - min(p[d] for p in window) for d in range(3)]
            if max(span) > motion:
                spans += span
    return float(np.quantile(spans, quantile))


@pytest.mark.parametrize("seed", range(6))
def test_vmin_rule_from_demos_matches_its_definition(seed):
    from vlafail_rl.detectors import vmin_from_demos

    rng = np.random.default_rng(seed)
    demos = []
    for _ in range(4):
        steps = int(rng.integers(20, 60))
        moving = np.cumsum(rng.normal(scale=0.01, size=(steps, 3)), axis=0)
        held = np.repeat(moving[-1:], int(rng.integers(0, 30)), axis=0)  # still at the end
        demos.append(np.concatenate([moving, held]))
    q = float(rng.choice([0.1, 0.5, 0.9]))
    want = _brute_vmin(demos, 16, 8, q, 5e-3)
    got = vmin_from_demos([torch.from_numpy(d) for d in demos], 16, 8, quantile=q)
    assert got == pytest.approx(want, rel=1e-9)
    # padded [N, T, 3] with lengths gives the same as the unpadded demos
    t_max = max(len(d) for d in demos) + 5
    padded = torch.zeros(len(demos), t_max, 3, dtype=torch.float64)
    for i, d in enumerate(demos):
        padded[i, : len(d)] = torch.from_numpy(d)
        padded[i, len(d) :] = torch.from_numpy(d[-1])
    lengths = [len(d) for d in demos]
    assert vmin_from_demos(padded, 16, 8, lengths=lengths, quantile=q) == pytest.approx(want)


def test_vmin_rule_without_motion_says_so():
    from vlafail_rl.detectors import vmin_from_demos

    still = [torch.zeros(50, 3), torch.full((30, 3), 0.2)]
    with pytest.raises(ValueError, match="found no motion in the demonstrations"):
        vmin_from_demos(still, 16, 8)
    with pytest.raises(ValueError, match="quantile must lie in"):
        vmin_from_demos(still, 16, 8, quantile=2.0)


def test_acc_scores_takes_ema_and_keeps_alpha_as_a_deprecated_alias():
    """The public API names ACC's smoothing factor ``ema``; ``alpha=`` (the old name, which
    now names the conformal level only) still works for one release, with a warning."""
    t = torch.arange(40.0).reshape(40, 1).expand(40, 3) ** 1.5 * 1e-3
    chunks = torch.stack([t[k : k + 8] for k in range(0, 32, 4)]).double()
    ema = acc_scores(chunks, 4, None, 1e-3, 0.7)  # positional, as the API lists it
    assert torch.equal(ema, acc_scores(chunks, 4, ema=0.7))
    with pytest.warns(DeprecationWarning, match="use ema="):
        old = acc_scores(chunks, 4, alpha=0.7)
    assert torch.equal(old, ema)
    with pytest.warns(DeprecationWarning, match="ACCConfig.ema"):
        assert ACCConfig(executed=4, ema=0.7).alpha == 0.7


@pytest.mark.parametrize("start", ["zero", "debiased"])
def test_acc_update_carried_by_hand_equals_the_batch_scores_and_mutates_nothing(start):
    gen = torch.Generator().manual_seed(3)
    chunks = torch.randn(2, 9, 6, 3, generator=gen).cumsum(dim=2)  # [B, T, H, D]
    cfg = ACCConfig(executed=2, v_min=0.05, ema=0.7, start=start)
    prev, ema, k = torch.zeros(2, 6, 3), torch.zeros(2), torch.zeros(2, dtype=torch.int64)
    got = []
    for t in range(chunks.shape[1]):
        before = (prev.clone(), ema.clone(), k.clone())
        _, new_ema, score = acc_update(prev, ema, k, chunks[:, t], cfg)
        assert all(torch.equal(x, y) for x, y in zip(before, (prev, ema, k), strict=True))
        assert score.data_ptr() != new_ema.data_ptr()
        got.append(score)
        prev, ema, k = chunks[:, t], new_ema, k + 1
    want = torch.stack(
        [acc_scores(chunks[b], 2, v_min=0.05, ema=0.7, start=start) for b in range(2)]
    )
    torch.testing.assert_close(torch.stack(got, dim=1), want, rtol=0, atol=1e-6)
