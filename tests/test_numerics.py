"""flush_denormals: denormals become zero inside the block only."""

import pytest
import torch

from vlafail_rl._numerics import flush_denormals


def test_denormals_flush_inside_the_block_and_survive_after():
    tiny = torch.tensor([1e-40, 1.0])
    with flush_denormals() as supported:
        inside = tiny * 1.0
    if not supported:
        pytest.skip("this CPU cannot flush denormals (not x86 with SSE3)")
    assert inside.tolist() == [0.0, 1.0]
    after = tiny * 1.0
    assert after[0] > 0 and after[0] == pytest.approx(1e-40, rel=1e-3)


def test_flushing_is_turned_off_when_the_block_raises():
    with pytest.raises(RuntimeError, match="boom"), flush_denormals():
        raise RuntimeError("boom")
    assert float(torch.tensor([1e-40]) * 1.0) > 0
