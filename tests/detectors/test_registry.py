"""The detector registry: a detector registered in a test alone reaches collection,
calibration, evaluation and the report, without any package file naming it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from vlafail_rl.detectors import (
    Detector,
    detector_names,
    detectors,
    fail_members,
    get_detector,
    register_detector,
    unregister_detector,
)


class ChunkSpan(Transform):
    """Toy live detector: the x-extent of the chunk's predicted end-effector positions."""

    def __init__(self) -> None:
        super().__init__(in_keys=["chunk_ee_pos"], out_keys=["span_score"])

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        pos = next_tensordict.get("chunk_ee_pos")
        span = pos[..., 0].amax(-1) - pos[..., 0].amin(-1)
        next_tensordict.set("span_score", span.unsqueeze(-1))
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        tensordict_reset.set("span_score", torch.zeros(*tensordict_reset.batch_size, 1))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec["span_score"] = Unbounded((*observation_spec.shape, 1))
        return observation_spec


@pytest.fixture
def toy():
    det = register_detector(
        Detector("span", "Span", "live", order=45, live_key="span_score",
                 make_live=lambda ctx: ChunkSpan())
    )  # fmt: skip
    yield det
    unregister_detector("span")


def test_builtin_entries_and_clear_errors():
    assert detector_names() == ["ace", "diff", "stac", "acc", "llmd", "fail"]
    assert fail_members() == ("acc", "llmd")
    assert [d.name for d in detectors("replay")] == ["ace", "diff", "stac"]
    assert get_detector("diff").needs == ("flow_loss",)
    with pytest.raises(ValueError, match="unknown detector 'nope'; registered: ace, diff"):
        get_detector("nope")
    with pytest.raises(ValueError, match="registered already"):
        register_detector(get_detector("llmd"))
    with pytest.raises(ValueError, match="needs live_key and make_live"):
        Detector("x", "X", "live")
    with pytest.raises(ValueError, match="kind must be one of"):
        Detector("x", "X", "sometimes")


def test_registered_detector_is_ordered_and_removed(toy):
    assert detector_names("live") == ["acc", "span", "llmd"]
    unregister_detector("span")
    assert "span" not in detector_names()


@pytest.mark.slow
def test_toy_detector_reaches_collection_calibration_evaluation_and_report(toy, ckpt, tmp_path):
    from vlafail_rl.data.rollouts import (
        CollectConfig,
        calibrate_rollouts,
        collect_rollouts,
        load_rollouts,
    )
    from vlafail_rl.pipeline.evaluation import aggregate_seeds, evaluate_scores
    from vlafail_rl.report.tables import main_tables, threshold_tables

    path, stats = ckpt
    out = tmp_path / "r"
    collect_rollouts(CollectConfig(ckpt=path, stats=stats, episodes=4, out=out), False)
    episodes = load_rollouts(out)
    for e in episodes:  # stored under its name, equal to its definition on the stored chunks
        pos = e.steps["chunk_ee_pos"]
        expected = pos[..., 0].amax(-1) - pos[..., 0].amin(-1)
        torch.testing.assert_close(e.steps["span"].reshape(-1), expected)
    # Calibration: the untrained policy may not succeed, so pretend every episode did.
    for e in episodes:
        e.success = True
    ts = calibrate_rollouts(episodes, alpha=0.5)
    assert set(ts.detectors) == {"acc", "span", "llmd"}
    assert ts.fail_members == ("acc", "llmd")
    scores = {d: [e.steps[d].reshape(-1).double().numpy() for e in episodes]
              for d in ("acc", "span", "llmd")}  # fmt: skip
    failed = np.array([True, False, True, False])
    res = evaluate_scores(scores, scores, failed, 0.5, (2,))
    assert {"acc", "span", "llmd", "fail"} <= set(res["rows"])
    assert res["thresholds"]["2"]["span"] == pytest.approx(
        sorted(float(s.max()) for s in scores["span"])[1]
    )
    doc = {
        "task": "PickCube",
        "num_seeds": 1,
        "summary": aggregate_seeds([res["rows"]]),
        "by_size": {"2": aggregate_seeds([res["by_size"]["2"]])},
        "num_calibration": res["num_calibration"],
        "thresholds": res["thresholds"],
    }
    header = main_tables([doc])[0].header
    assert header == ["Task", "ACC", "Span", "LLMD", "FAIL"]
    rows = threshold_tables([doc], 0.5)[0].rows
    assert [r[0] for r in rows] == ["ACC", "Span", "LLMD", "FAIL"]


def test_the_registry_names_live_transforms_by_import_path_and_refuses_bad_ones():
    """The pure registry imports no TorchRL: the built-in live detectors name their transform
    factories by import path, resolved when a collection env is built."""
    from vlafail_rl.detectors import ACCConfig, LiveContext, get_detector
    from vlafail_rl.detectors.registry import Detector
    from vlafail_rl.transforms import ACCScore

    acc = get_detector("acc")
    assert acc.make_live == "vlafail_rl.transforms.live:acc_transform"
    want = ACCConfig(8, overlap=4, v_min=0.02, ema=0.8, start="debiased")
    t = acc.live_transform(LiveContext(8, 16, None, acc=want))
    assert isinstance(t, ACCScore) and t.config == want
    assert acc.live_transform(LiveContext(8, 16)).config == ACCConfig(8)  # ACC's defaults
    with pytest.raises(ValueError, match=r"'package\.module:function'"):
        Detector("bad", "Bad", "live", live_key="bad_score", make_live="no_colon")
    missing = Detector("gone", "Gone", "live", live_key="g", make_live="vlafail_rl.transforms:nope")
    with pytest.raises(ValueError, match="names no function"):
        missing.live_transform(LiveContext(8, 16))


def test_live_context_still_reads_acc_settings_as_a_dict_with_a_deprecation_warning():
    from vlafail_rl.detectors import ACCConfig, LiveContext

    with pytest.warns(DeprecationWarning, match="acc=ACCConfig"):
        ctx = LiveContext(8, 16, None, {"v_min": 0.02, "ema": 0.8})
    assert ctx.acc == ACCConfig(8, v_min=0.02, ema=0.8)
    with pytest.warns(DeprecationWarning, match="LiveContext.acc "):
        assert ctx.acc_settings == {"v_min": 0.02, "ema": 0.8, "start": "zero"}
    with pytest.raises(ValueError, match="executed=8"):
        LiveContext(8, 16, acc=ACCConfig(4))


def test_ace_calibration_hook_gives_ace_cell_size_of_the_successful_episodes():
    """Replay and the pipeline ask the registry, not ACE by name, for a replay detector's
    calibration; ACE's is its grid cell size, the same as ace_cell_size directly."""
    from types import SimpleNamespace

    import torch

    from vlafail_rl.detectors import ace_cell_size, calibrate_replay, get_detector

    g = torch.Generator().manual_seed(0)
    eps = [
        SimpleNamespace(success=ok, steps={"chunk": torch.randn(t, 16, 4, generator=g) * (1 + t)})
        for t, ok in ((3, True), (5, False), (4, True))
    ]
    got = calibrate_replay(("stac", "ace", "diff"), eps, {"ace_alpha": 0.3})
    assert set(got) == {"ace"} and get_detector("ace").fit_from_calibration is not None
    chunks = torch.cat([e.steps["chunk"].reshape(-1, 4) for e in eps if e.success])
    assert torch.equal(got["ace"], ace_cell_size(chunks, 0.3))
    assert calibrate_replay(("stac", "diff"), eps, {"ace_alpha": 0.3}) == {}
    with pytest.raises(ValueError, match="successful calibration episodes; none found"):
        calibrate_replay(("ace",), eps[1:2], {"ace_alpha": 0.3})
