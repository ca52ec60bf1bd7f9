"""ACC's settings as one ACCConfig from the collection config to the env's transform:
resolve_acc's precedence, and the object the pipeline passes reaching ACCScore unchanged."""

from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch

from vlafail_rl.calibration import calibrate
from vlafail_rl.data.config import CollectConfig
from vlafail_rl.data.rollouts import collect_rollouts, load_rollouts, resolve_acc
from vlafail_rl.detectors import ACCConfig

POLICY = SimpleNamespace(chunk_length=16, executed=8)


def _cfg(tmp_path, **kw) -> CollectConfig:
    return CollectConfig(ckpt=tmp_path / "ckpt", stats=tmp_path / "stats", **kw)


def test_resolve_acc_takes_each_setting_from_the_first_that_has_it(tmp_path, caplog):
    # nothing given: ACC's defaults (v_min with a warning), at the policy's R
    with caplog.at_level("WARNING"):
        assert resolve_acc(_cfg(tmp_path), POLICY) == ACCConfig(8)
    assert "bare default" in caplog.text
    # given values, at another R
    given = _cfg(tmp_path, v_min=2, acc_ema=0.5, acc_start="debiased", executed=4)
    got = resolve_acc(given, POLICY)
    assert got == ACCConfig(4, v_min=2.0, ema=0.5, start="debiased")
    assert isinstance(got.v_min, float)
    # the thresholds' settings fill what is not given
    bound = {"chunk_length": 16, "executed": 8, "v_min": 0.011, "ema": 0.8, "start": "debiased"}
    scores = {d: [torch.rand(5) for _ in range(30)] for d in ("acc", "llmd")}
    ts = replace(calibrate(scores, 0.1, fail_members=("acc", "llmd")), bound_to={"acc": bound})
    path = ts.save(tmp_path / "t.json")
    assert resolve_acc(_cfg(tmp_path, thresholds=path), POLICY) == ACCConfig(
        8, v_min=0.011, ema=0.8, start="debiased"
    )
    assert resolve_acc(_cfg(tmp_path, thresholds=path, acc_ema=0.3), POLICY) == ACCConfig(
        8, v_min=0.011, ema=0.3, start="debiased"
    )
    # one ACCConfig passed whole is used as it is, and only at the collection's R
    want = ACCConfig(8, v_min=0.02, ema=0.7, start="debiased")
    assert resolve_acc(_cfg(tmp_path, acc=want, thresholds=path), POLICY) is want
    with pytest.raises(ValueError, match="R is 8"):
        resolve_acc(_cfg(tmp_path, acc=ACCConfig(4)), POLICY)
    with pytest.raises(ValueError, match="not both"):
        _cfg(tmp_path, acc=want, v_min=0.02)
    with pytest.raises(ValueError, match="differs from executed=4"):
        _cfg(tmp_path, acc=want, executed=4)


def test_the_collection_acc_config_is_the_env_transform_config(ckpt, tmp_path, monkeypatch):
    """An ACCConfig given to the collection (as the pipeline does) and the same settings as
    the command line's fields build the same ACCScore and record the same metadata."""
    import vlafail_rl.transforms.live as live

    built = []
    make = live.acc_transform

    def recording(ctx):
        t = make(ctx)
        built.append(t.config)
        return t

    monkeypatch.setattr(live, "acc_transform", recording)
    path, stats = ckpt
    want = ACCConfig(8, v_min=0.02, ema=0.7, start="debiased")
    common = dict(ckpt=path, stats=stats, episodes=1)
    one = collect_rollouts(CollectConfig(**common, out=tmp_path / "a", acc=want), progress=False)
    two = collect_rollouts(
        CollectConfig(**common, out=tmp_path / "b", v_min=0.02, acc_ema=0.7, acc_start="debiased"),
        progress=False,
    )
    assert built == [want, want]
    metas = [load_rollouts(p)[0].meta["acc"] for p in (one, two)]
    assert metas[0] == metas[1]
    assert json.loads(metas[0]) == {
        "chunk_length": 16, "executed": 8, "v_min": 0.02, "ema": 0.7, "start": "debiased"
    }  # fmt: skip
