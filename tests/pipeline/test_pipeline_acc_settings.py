"""The pipeline's ``acc`` settings resolve into one ACCConfig, with ACC's defaults."""

from __future__ import annotations

import pytest

from vlafail_rl.detectors import ACCConfig
from vlafail_rl.pipeline.config import ACCSettings


def test_acc_settings_resolve_the_demos_rule_into_one_acc_config():
    s = ACCSettings()
    assert (s.ema, s.start) == (ACCConfig.ema, ACCConfig.start)  # written once, in ACCConfig
    assert s.needs_demos_rule()
    assert s.config(8, 0.011) == ACCConfig(8, v_min=0.011)
    fixed = ACCSettings(v_min=0.02, ema=0.5, start="debiased", ablation_v_min=(1e-3,))
    assert not fixed.needs_demos_rule()
    assert fixed.config(4, None) == ACCConfig(4, v_min=0.02, ema=0.5, start="debiased")
    with pytest.raises(ValueError, match="demonstration rule's value"):
        s.config(8, None)
