"""FeatureTap: the input of a named submodule, from the right call, with clear errors."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from vlafail_rl.policies.tap import FeatureTap, FeatureTapError, find_module

B, H, D, W = 3, 5, 2, 8


class Expert(nn.Module):
    """A toy action expert: per-token trunk over (noisy action, time), then action_out_proj."""

    def __init__(self) -> None:
        super().__init__()
        self.action_in_proj = nn.Linear(D + 1, W)
        self.trunk = nn.Sequential(nn.GELU(), nn.LayerNorm(W))
        self.action_out_proj = nn.Linear(W, D)

    def features(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        tt = t[:, None, None].expand(-1, x.shape[1], 1)
        return self.trunk(self.action_in_proj(torch.cat([x, tt], dim=-1)))

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.action_out_proj(self.features(x, t))


class Policy(nn.Module):
    """LeRobot's layout: the policy holds ``model``, whose last layer is ``action_out_proj``;
    sampling runs ``steps`` Euler steps with flow time from 1 (noise) to 0."""

    def __init__(self, steps: int = 10) -> None:
        super().__init__()
        self.model = Expert()
        self.steps = steps

    def sample_actions(self, noise: torch.Tensor) -> torch.Tensor:
        dt = -1.0 / self.steps
        x = noise
        for k in range(self.steps):
            x = x + dt * self.model(x, torch.full((x.shape[0],), 1.0 + k * dt))
        return x

    def trajectory(self, noise: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The (x, t) of every denoising call, for checking which call the tap kept."""
        dt = -1.0 / self.steps
        x, out = noise, []
        for k in range(self.steps):
            t = torch.full((x.shape[0],), 1.0 + k * dt)
            out.append((x, t))
            x = x + dt * self.model(x, t)
        return out


@pytest.fixture
def policy() -> Policy:
    torch.manual_seed(0)
    return Policy().eval()


def _hooks(module: nn.Module) -> int:
    return len(module._forward_pre_hooks)


def test_captured_features_equal_a_direct_computation(policy):
    x, t = torch.randn(B, H, D), torch.rand(B)
    tap = FeatureTap(policy, "model.action_out_proj")
    with tap:
        out = policy.model(x, t)
    torch.testing.assert_close(tap.features, policy.model.features(x, t), rtol=0, atol=0)
    assert tap.features.shape == (B, H, W) and tap.features.dtype == torch.float32
    assert tap.calls == 1
    torch.testing.assert_close(out, policy.model(x, t), rtol=0, atol=0)  # output unchanged


def test_first_call_of_a_ten_step_sampler_is_the_prior_noise_call(policy):
    noise = torch.randn(B, H, D)
    calls = policy.trajectory(noise)
    direct = [policy.model.features(x, t) for x, t in calls]
    tap = FeatureTap(policy, "model.action_out_proj")  # call=0: the first since armed
    with torch.no_grad(), tap:
        chunk = policy.sample_actions(noise)
    assert tap.calls == 10
    torch.testing.assert_close(tap.features, direct[0], rtol=0, atol=0)
    # ... which is the call at t = 1 (LeRobot's noise end, the paper's t = 0) on the noise
    assert torch.equal(calls[0][0], noise) and bool((calls[0][1] == 1.0).all())
    assert not torch.allclose(direct[0], direct[1])
    torch.testing.assert_close(chunk, policy.sample_actions(noise), rtol=0, atol=0)
    for call, want in ((3, direct[3]), (-1, direct[-1]), (-2, direct[-2])):
        other = FeatureTap(policy, "model.action_out_proj", call=call)
        with torch.no_grad(), other:
            policy.sample_actions(noise)
        torch.testing.assert_close(other.features, want, rtol=0, atol=0)


def test_run_with_stop_makes_one_call_and_gives_the_same_features(policy):
    noise = torch.randn(B, H, D)
    tap = FeatureTap(policy, "model.action_out_proj")
    chunk, full = tap.run(policy.sample_actions, noise)
    assert tap.calls == 10 and chunk.shape == (B, H, D)
    result, first = tap.run(policy.sample_actions, noise, stop=True)
    assert result is None and tap.calls == 1
    torch.testing.assert_close(first, full, rtol=0, atol=0)
    assert _hooks(policy.model.action_out_proj) == 0
    with pytest.raises(ValueError, match="stop=True needs call >= 0"):
        FeatureTap(policy, "model.action_out_proj", call=-1).run(
            policy.sample_actions, noise, stop=True
        )


def test_rearming_forgets_the_previous_query(policy):
    tap = FeatureTap(policy, "model.action_out_proj")
    a, b = torch.randn(B, H, D), torch.randn(B, H, D)
    _, fa = tap.run(policy.sample_actions, a)
    _, fb = tap.run(policy.sample_actions, b)
    torch.testing.assert_close(fb, policy.model.features(b, torch.ones(B)), rtol=0, atol=0)
    assert not torch.allclose(fa, fb) and tap.calls == 10


def test_the_hook_is_removed_on_exit_also_after_an_error(policy):
    proj = policy.model.action_out_proj
    tap = FeatureTap(policy, "model.action_out_proj")
    with tap:
        assert tap.armed and _hooks(proj) == 1
    assert not tap.armed and _hooks(proj) == 0
    with pytest.raises(RuntimeError, match="boom"), tap:
        policy.model(torch.randn(B, H, D), torch.rand(B))
        raise RuntimeError("boom")
    assert _hooks(proj) == 0

    def failing(noise):
        policy.sample_actions(noise)
        raise RuntimeError("query failed")

    with pytest.raises(RuntimeError, match="query failed"):
        tap.run(failing, torch.randn(B, H, D))
    assert _hooks(proj) == 0
    # after removal, calls are not recorded
    policy.sample_actions(torch.randn(B, H, D))
    assert tap.calls == 10


def test_unknown_module_names_close_ones(policy):
    with pytest.raises(ValueError, match=r"no submodule 'model\.action_out_prj'") as err:
        FeatureTap(policy, "model.action_out_prj")
    assert "model.action_out_proj" in str(err.value)
    with pytest.raises(ValueError, match=r"close names: .*model\.action_out_proj"):
        FeatureTap(policy, "action_out_proj")  # LeRobot's name, missing the "model." prefix
    with pytest.raises(ValueError, match=r"last linear layers: model\.action_in_proj, "):
        FeatureTap(policy, "zzz")
    with pytest.raises(ValueError, match="non-empty string"):
        find_module(policy, "")


def test_a_hook_that_never_fired_is_an_error(policy):
    tap = FeatureTap(policy, "model.action_out_proj")
    with pytest.raises(FeatureTapError, match="never fired since it was armed"):
        _ = tap.features  # never armed
    with tap:
        policy.model.features(torch.randn(B, H, D), torch.rand(B))  # skips action_out_proj
    with pytest.raises(FeatureTapError, match=r"'model\.action_out_proj' \(Linear\) never fired"):
        _ = tap.features
    with pytest.raises(FeatureTapError, match="never fired"):
        tap.run(lambda: None)
    late = FeatureTap(policy, "model.action_out_proj", call=12)
    with pytest.raises(FeatureTapError, match="keeps call 12 but the module was called 10 time"):
        late.run(policy.sample_actions, torch.randn(B, H, D))
    few = FeatureTap(policy, "model.action_out_proj", call=-11)
    with pytest.raises(FeatureTapError, match="called 10 time"):
        few.run(policy.sample_actions, torch.randn(B, H, D))


def test_shapes_flat_inputs_tokens_and_dtype():
    lin = nn.Linear(W, D)
    net = nn.ModuleDict({"out": lin})
    flat = torch.randn(B * H, W)
    tap = FeatureTap(net, "out", tokens=H)
    tap.run(lin, flat)
    torch.testing.assert_close(tap.features, flat.reshape(B, H, W), rtol=0, atol=0)
    with pytest.raises(FeatureTapError, match=r"token features \[B, H, width\] were expected"):
        FeatureTap(net, "out").run(lin, flat)
    with pytest.raises(FeatureTapError, match=r"has 5 token positions .* not tokens=4"):
        FeatureTap(net, "out", tokens=4).run(lin, torch.randn(B, H, W))
    half = nn.ModuleDict({"out": nn.Linear(W, D).to(torch.bfloat16)})
    x = torch.randn(B, H, W, dtype=torch.bfloat16)
    assert FeatureTap(half, "out").run(half["out"], x)[1].dtype == torch.float32
    assert FeatureTap(half, "out", dtype=None).run(half["out"], x)[1].dtype == torch.bfloat16
    # a module called with its input as a keyword argument
    kw = FeatureTap(net, "out")
    kw.run(lambda: lin(input=torch.ones(B, H, W)))
    assert torch.equal(kw.features, torch.ones(B, H, W))
    with pytest.raises(ValueError, match="call must be an int"):
        FeatureTap(net, "out", call=1.0)
    with pytest.raises(ValueError, match="tokens must be a positive int"):
        FeatureTap(net, "out", tokens=0)


def test_the_kept_features_are_a_copy(policy):
    """In-place changes of the module's input after the call do not reach the features."""
    x = torch.randn(B, H, W)
    tap = FeatureTap(policy, "model.action_out_proj")
    tap.run(policy.model.action_out_proj, x)
    kept = tap.features.clone()
    x.add_(1.0)
    assert torch.equal(tap.features, kept)
