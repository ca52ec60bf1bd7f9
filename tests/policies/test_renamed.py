"""The model and its adapter were renamed (FlowPolicy, FlowPolicyAdapter); the old names keep
working for one release, with a warning that names the new one."""

from __future__ import annotations

import pytest

import vlafail_rl.policies as policies


@pytest.mark.parametrize(
    ("old", "new"),
    [("ChunkedFlowPolicy", "FlowPolicy"), ("FlowChunkedPolicy", "FlowPolicyAdapter")],
)
def test_an_old_name_warns_and_is_the_new_class(old, new):
    with pytest.warns(DeprecationWarning, match=f"renamed {new}.*0.3"):
        cls = getattr(policies, old)
    assert cls is getattr(policies, new)
    with pytest.warns(DeprecationWarning):  # every use warns, not only the first
        getattr(policies, old)
    assert old not in dir(policies) and new in dir(policies)


def test_protocol_model_and_adapter_have_three_names():
    names = {policies.ChunkedPolicy.__name__, policies.FlowPolicy.__name__}
    names.add(policies.FlowPolicyAdapter.__name__)
    assert names == {"ChunkedPolicy", "FlowPolicy", "FlowPolicyAdapter"}
