"""flush_denormals: denormals become zero inside the block only."""

import os
import subprocess
import sys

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


def test_a_thread_that_already_flushed_keeps_flushing_after_the_block():
    with flush_denormals() as supported:
        if not supported:
            pytest.skip("this CPU cannot flush denormals")
        with flush_denormals():
            pass
        assert float(torch.tensor([1e-40]) * 1.0) == 0  # the inner block kept the outer's
    torch.set_flush_denormal(True)  # as flush_denormals_in_process does
    try:
        with flush_denormals():
            pass
        assert float(torch.tensor([1e-40]) * 1.0) == 0
    finally:
        torch.set_flush_denormal(False)
    assert float(torch.tensor([1e-40]) * 1.0) > 0


_POOL_CHECK = """
import numpy as np
import torch
from vlafail_rl._numerics import flush_denormals_in_process
big = torch.from_numpy(np.full(4_000_000, 1e-40, dtype=np.float32))  # denormals; no torch op
torch.set_num_threads(2)
if {pool_first}:
    torch.ones(4_000_000) * 1.0  # a parallel op: starts torch's thread pool before flushing
flush_denormals_in_process()
scaled = big * 1.0  # one parallel op: each thread scales its part
print(int(torch.count_nonzero(scaled.view(torch.int32))))  # bits, which flushing cannot touch
"""


@pytest.mark.parametrize("pool_first", [False, True])
def test_threads_started_after_flushing_in_process_flush_too(pool_first):
    if "OpenMP" not in torch.__config__.parallel_info():
        pytest.skip("torch without an OpenMP pool")
    out = subprocess.run(
        [sys.executable, "-c", _POOL_CHECK.format(pool_first=pool_first)],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "OMP_NUM_THREADS": "2"},
    )
    nonzero = int(out.stdout.strip())
    if not pool_first:
        assert nonzero == 0  # every thread, started after the call, flushed
    else:  # the pool's thread, started before, still computes denormals: why the CLI calls it
        assert 0 < nonzero < 4_000_000
