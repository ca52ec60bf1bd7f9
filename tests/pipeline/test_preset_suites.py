"""Which test suites the pipeline's presets run, and ``collect.families`` (no simulator)."""

from __future__ import annotations

import pytest

from vlafail_rl.envs.registry import SUITES, list_suites
from vlafail_rl.pipeline.config import PRESETS, STATE_PRESET_FAMILIES, CollectSettings, preset
from vlafail_rl.pipeline.stages.collect import _suites

# the suites quick, default and full ran before the robot-state family was registered
PICKCUBE_STATE_SUITES = [
    "id",
    "layout",
    "heavy",
    "slippery",
    "large",
    "distractors",
    "obs-noise",
    "action-noise",
    "latency",
]


@pytest.mark.parametrize("name", ["quick", "default", "full"])
def test_state_presets_keep_their_suites(name):
    cfg = PRESETS[name]
    assert _suites(cfg, "PickCube") == PICKCUBE_STATE_SUITES
    for task in cfg.tasks:
        suites = _suites(cfg, task)
        assert {SUITES[s].family for s in suites} <= {"id", *STATE_PRESET_FAMILIES}
        assert "robot-init" not in suites and "robot-init" in list_suites(task)


def test_rgb_preset_runs_every_suite_and_rgb_quick_its_list():
    for task in PRESETS["rgb"].tasks:
        assert _suites(PRESETS["rgb"], task) == list_suites(task, "rgb")
        assert {"robot-init", "light-side", "jpeg"} <= set(_suites(PRESETS["rgb"], task))
    assert _suites(PRESETS["rgb-quick"], "PickCube") == list(PRESETS["rgb-quick"].collect.suites)


def test_families_select_among_every_suite():
    cfg = preset("quick", collect=CollectSettings(families=("robot-state", "actuation")))
    assert _suites(cfg, "PickCube") == [
        "id",
        "action-noise",
        "latency",
        "robot-init-mild",
        "robot-init",
    ]
    # named suites win over a preset's families (``vlafail pipeline quick --suites ...``)
    named = preset("quick", collect=CollectSettings(suites=("id", "robot-init"), families=("x",)))
    assert _suites(named, "PickCube") == ["id", "robot-init"]
    with pytest.raises(ValueError, match=r"collect.families must be family names, got \(''"):
        CollectSettings(families=("",))


def test_multitask_rgb_runs_every_image_suite_and_the_language_suites():
    cfg = PRESETS["multitask-rgb"]
    assert cfg.obs_mode == "rgb" and cfg.tasks == ("PickCube", "PushCube")
    for task in cfg.tasks:
        suites = _suites(cfg, task, True)  # an instruction-conditioned policy
        assert suites == list_suites(task, "rgb", language=True)
        language = [s for s in suites if SUITES[s].family == "language"]
        assert len(language) == 5 and {"jpeg", "camera-orbit", "robot-init"} <= set(suites)
        assert set(suites) - set(language) == set(list_suites(task, "rgb"))


def test_multitask6_runs_the_six_tasks_with_the_state_and_language_suites():
    cfg = PRESETS["multitask6"]
    assert set(cfg.tasks) == set(PRESETS["full"].tasks) and cfg.obs_mode == "state"
    for task in cfg.tasks:
        suites = _suites(cfg, task, True)
        language = [s for s in suites if SUITES[s].family == "language"]
        assert len(language) == 5
        assert {SUITES[s].family for s in suites} == {"id", "language", *STATE_PRESET_FAMILIES}
