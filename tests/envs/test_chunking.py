"""Chunk -> absolute end-effector positions, and the chunk configuration."""

from __future__ import annotations

import pytest
import torch

from vlafail_rl.envs import ChunkConfig, chunk_to_ee_positions


def test_delta_modes_integrate_from_the_query_pose():
    gen = torch.Generator().manual_seed(0)
    chunk = torch.rand(2, 5, 4, generator=gen) * 3 - 1.5  # beyond [-1, 1]: clipped
    ee = torch.randn(2, 3, generator=gen)
    out = chunk_to_ee_positions(chunk, ee, "pd_ee_delta_pos", delta_scale=0.1)
    expected = torch.empty(2, 5, 3)
    for b in range(2):
        p = ee[b].clone()
        for i in range(5):
            p = p + 0.1 * chunk[b, i, :3].clamp(-1, 1)
            expected[b, i] = p
    torch.testing.assert_close(out, expected)
    pose = chunk_to_ee_positions(torch.cat([chunk, chunk], -1), ee, "pd_ee_delta_pose")
    torch.testing.assert_close(pose, expected)


def test_absolute_mode_is_the_position_part():
    chunk = torch.randn(5, 7)
    torch.testing.assert_close(
        chunk_to_ee_positions(chunk, torch.zeros(3), "pd_ee_pose"), chunk[:, :3]
    )


def test_errors():
    with pytest.raises(ValueError, match="no absolute end-effector position conversion"):
        chunk_to_ee_positions(torch.zeros(4, 8), torch.zeros(3), "pd_joint_pos")
    with pytest.raises(ValueError, match="ee_pos must have shape"):
        chunk_to_ee_positions(torch.zeros(2, 4, 4), torch.zeros(3), "pd_ee_delta_pos")
    with pytest.raises(ValueError, match=r"R=9.*H=8"):
        ChunkConfig(chunk_length=8, executed=9)
    with pytest.raises(ValueError, match=r"R=8\) must be smaller than the chunk length \(H=8"):
        ChunkConfig(chunk_length=8, executed=8)  # R < H: consecutive chunks must overlap
    with pytest.raises(ValueError, match="positive int"):
        ChunkConfig(chunk_length=0, executed=1)
    with pytest.warns(DeprecationWarning, match="use chunk_length"):
        assert ChunkConfig(16, 8).horizon == 16
