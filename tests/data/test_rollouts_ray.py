"""The Ray backend (TorchRL's RayCollector on a local Ray instance) collects the same episodes."""

from __future__ import annotations

import pytest
import torch

from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts, episode_seed, load_rollouts

pytestmark = pytest.mark.slow


def test_bad_backend_is_a_clear_error(ckpt):
    path, stats = ckpt
    with pytest.raises(ValueError, match="backend must be 'process' or 'ray', got 'dask'"):
        CollectConfig(ckpt=path, stats=stats, backend="dask")
    with pytest.raises(ValueError, match="ray_address='auto' needs backend='ray'"):
        CollectConfig(ckpt=path, stats=stats, ray_address="auto")


def test_ray_backend_collects_the_same_episodes_as_processes(ckpt, tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is not installed: pip install -e '.[distributed]'")
    path, stats = ckpt
    common = {"ckpt": path, "stats": stats, "episodes": 4, "workers": 2}
    proc_out, ray_out = tmp_path / "process", tmp_path / "ray"
    collect_rollouts(CollectConfig(**common, out=proc_out, backend="process"), progress=False)
    try:
        collect_rollouts(CollectConfig(**common, out=ray_out, backend="ray"), progress=False)
        # the collector started the local Ray instance, so it also shut it down
        assert not ray.is_initialized()
    finally:
        ray.shutdown()
    a, b = load_rollouts(proc_out), load_rollouts(ray_out)
    assert [e.index for e in a] == [e.index for e in b] == [0, 1, 2, 3]
    for x, y in zip(a, b, strict=True):
        assert x.seed == y.seed == episode_seed(0, x.index)
        assert x.success == y.success
        assert x.steps.keys() == y.steps.keys()
        assert x.steps["llmd"].shape == (12, 1)
        # same seeds, same observations: the simulator is deterministic across backends
        torch.testing.assert_close(x.steps["observation"], y.steps["observation"], rtol=0, atol=0)
        torch.testing.assert_close(x.steps["chunk"], y.steps["chunk"], rtol=0, atol=0)
        torch.testing.assert_close(x.steps["llmd"], y.steps["llmd"], rtol=0, atol=0)
        torch.testing.assert_close(x.steps["acc"], y.steps["acc"], rtol=0, atol=0)
        torch.testing.assert_close(x.steps["acc_raw"], y.steps["acc_raw"], rtol=0, atol=0)
        assert x.meta["seed"] == y.meta["seed"]
    # the Ray collection is resumable like any other: nothing is left to do, nothing rewritten
    before = {p.name: p.stat().st_mtime_ns for p in (ray_out / "episodes").iterdir()}
    collect_rollouts(CollectConfig(**common, out=ray_out, backend="ray"), progress=False)
    after = {p.name: p.stat().st_mtime_ns for p in (ray_out / "episodes").iterdir()}
    assert after == before


def test_missing_ray_is_a_clear_error(ckpt, tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a)
    )
    path, stats = ckpt
    cfg = CollectConfig(ckpt=path, stats=stats, episodes=1, out=tmp_path / "r", backend="ray")
    with pytest.raises(ImportError, match=r"pip install -e '\.\[distributed\]'"):
        collect_rollouts(cfg, progress=False)
    assert not list((tmp_path / "r" / "episodes").iterdir())
