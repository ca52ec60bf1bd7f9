"""close_collector: a script with a MultiSyncCollector over real ManiSkill workers exits."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.slow

EXIT_TIMEOUT_S = 120  # the whole script: two workers start, one batch, close, exit

SCRIPT = textwrap.dedent(
    """
    import functools
    import sys

    import torch
    from tensordict.nn import TensorDictModule
    from torchrl.collectors import MultiSyncCollector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    from vlafail_rl.data.collectors import close_collector
    from vlafail_rl.envs import ChunkConfig, ManiSkillEnv

    if __name__ == "__main__":
        make = functools.partial(
            ManiSkillEnv, "PickCube", chunk=ChunkConfig(16, 8), episode_length=16, seed=0
        )
        net = torch.nn.Sequential(
            torch.nn.Linear(42, 64), torch.nn.Unflatten(-1, (16, 4)), torch.nn.Tanh()
        )
        policy = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
        kwargs = {}
        if sys.argv[1] == "atomic":  # as vlafail_rl.data.rollouts builds it
            kwargs["weight_sync_schemes"] = {"policy": SharedMemWeightSyncScheme(atomic=True)}
        collector = MultiSyncCollector(
            [make, make], policy, frames_per_batch=4, total_frames=4, **kwargs
        )
        for batch in collector:
            print("batch", tuple(batch.shape), flush=True)
        close_collector(collector)
        close_collector(collector)  # a second call is harmless
        print("end of script", flush=True)
    """
)


@pytest.mark.parametrize("scheme", ["atomic", "default"])
def test_multisync_collector_script_exits_after_close_collector(scheme):
    try:
        done = subprocess.run(
            [sys.executable, "-c", SCRIPT, scheme],
            capture_output=True,
            text=True,
            timeout=EXIT_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired as err:
        out = (err.stdout or b"").decode() if isinstance(err.stdout, bytes) else err.stdout
        pytest.fail(f"the script did not exit within {EXIT_TIMEOUT_S} s; stdout: {out}")
    assert done.returncode == 0, done.stderr[-4000:]
    assert "batch (2, 2)" in done.stdout and "end of script" in done.stdout
