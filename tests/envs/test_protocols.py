"""The episode protocols on the real simulator: end-on-success episodes end at their first
success (``terminated``), failures at the horizon (``truncated``), in single and parallel envs
with partial resets; a fixed-horizon episode cut after its first success is the end-on-success
episode, bit for bit. Success comes from replaying a motion-planned demonstration in chunks."""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.envs import ParallelEnv

from vlafail_rl.data.demos import DemoConfig, generate_demos, load_dataset
from vlafail_rl.data.protocols import check_protocol, first_success
from vlafail_rl.envs import ChunkConfig, ManiSkillEnv

pytestmark = pytest.mark.slow

CHUNK = ChunkConfig(chunk_length=16, executed=8)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One PickCube demonstration: its seed and its actions padded to the horizon."""
    path = generate_demos(
        DemoConfig(task="PickCube", num=1, out_dir=tmp_path_factory.mktemp("demo"), max_seeds=8),
        progress=False,
    )
    data, doc = load_dataset(path)
    return int(data["seed"][0]), data["action"][0].float(), doc["horizon"]


def demo_chunk(actions: torch.Tensor, k: int) -> torch.Tensor:
    """Query ``k``'s chunk: the demo's actions from step 8k (the last one repeated past T)."""
    idx = torch.arange(8 * k, 8 * k + 16).clamp(max=actions.shape[0] - 1)
    return actions[idx]


class DemoPolicy:
    """Replays the demo's chunks (query index counted per episode); ``hold`` gives a
    stationary chunk instead, which never succeeds."""

    def __init__(self, actions: torch.Tensor, hold: bool = False) -> None:
        self.actions, self.hold, self.k = actions, hold, 0

    def __call__(self, td):
        chunk = torch.zeros(16, 4) if self.hold else demo_chunk(self.actions, self.k)
        self.k += 1
        return td.set("action", chunk)


def run(demo, end_on_success: bool, hold: bool = False):
    seed, actions, horizon = demo
    env = ManiSkillEnv("PickCube", chunk=CHUNK, seed_schedule=[seed], end_on_success=end_on_success)
    td = env.rollout(horizon // 8, DemoPolicy(actions, hold), break_when_any_done=True)
    env.close()
    return td


def test_end_on_success_stops_at_the_first_success_and_equals_the_cut_fixed_horizon(demo):
    fixed = run(demo, end_on_success=False)
    ends = run(demo, end_on_success=True)
    queries = demo[2] // 8
    # fixed horizon: never terminated, truncated only at the last query
    assert fixed.shape[0] == queries
    assert not bool(fixed["next", "terminated"].any())
    assert bool(fixed["next", "truncated"][-1]) and not bool(fixed["next", "truncated"][:-1].any())
    k = first_success(fixed["next", "success"])
    assert k is not None and k < queries - 1  # the demo succeeds before the horizon
    # end on success: terminated at exactly that query, not truncated, done there only
    assert ends.shape[0] == k + 1
    assert bool(ends["next", "terminated"][-1]) and not bool(ends["next", "terminated"][:-1].any())
    assert not bool(ends["next", "truncated"].any())
    assert bool(ends["next", "done"][-1]) and not bool(ends["next", "done"][:-1].any())
    # the end-on-success episode is the fixed-horizon one cut after its first success
    cut = fixed[: k + 1]
    for key in cut.keys(True, True):
        if key[-1] in ("terminated", "truncated", "done"):
            continue
        assert torch.equal(cut[key], ends[key]), key


def test_a_failure_runs_to_the_horizon_truncated(demo):
    td = run(demo, end_on_success=True, hold=True)
    assert td.shape[0] == demo[2] // 8
    assert not bool(td["next", "terminated"].any()) and not bool(td["next", "success"].any())
    assert bool(td["next", "truncated"][-1]) and not bool(td["next", "truncated"][:-1].any())


class TwoEnvPolicy:
    """Env 0 replays the demo (a new episode restarts at query 0), env 1 holds still."""

    def __init__(self, actions: torch.Tensor) -> None:
        self.actions = actions
        self.k = 0
        self.seed: int | None = None

    def __call__(self, td):
        seed = int(td["episode_seed"][0])
        if seed != self.seed:  # env 0 started an episode
            self.seed, self.k = seed, 0
        chunk = torch.zeros(2, 16, 4)
        chunk[0] = demo_chunk(self.actions, self.k)
        self.k += 1
        return td.set("action", chunk)


def test_parallel_env_partial_reset_of_the_env_that_succeeded(demo):
    seed, actions, horizon = demo
    queries = horizon // 8
    make = functools.partial(ManiSkillEnv, "PickCube", chunk=CHUNK, end_on_success=True)
    env = ParallelEnv(
        2,
        [
            functools.partial(make, seed_schedule=[seed, 123, 456]),
            functools.partial(make, seed_schedule=[77]),
        ],
    )
    td = env.rollout(queries, TwoEnvPolicy(actions), break_when_any_done=False)
    env.close()
    k = first_success(run(demo, end_on_success=False)["next", "success"])
    # env 0 terminated at its first success and was reset alone to its next scheduled seed
    assert bool(td["next", "terminated"][0, k]) and not bool(td["next", "terminated"][0, :k].any())
    assert int(td["episode_seed"][0, k + 1]) == 123
    single = ManiSkillEnv("PickCube", chunk=CHUNK, seed_schedule=[123])
    fresh = single.reset()
    single.close()
    assert torch.equal(td["observation"][0, k + 1], fresh["observation"])
    # env 1 ran its one episode to the horizon, untouched by env 0's reset
    assert not bool(td["next", "terminated"][1].any())
    assert bool(td["next", "truncated"][1, -1]) and not bool(td["next", "truncated"][1, :-1].any())
    alone = run((77, actions, horizon), end_on_success=True, hold=True)
    assert torch.equal(td["next", "observation"][1], alone["next", "observation"])


def test_unknown_protocol_names_the_valid_ones():
    with pytest.raises(ValueError, match="fixed-horizon, end-on-success; got 'until-done'"):
        check_protocol("until-done")
    with pytest.raises(ValueError, match="end_on_success must be True or False, got 'yes'"):
        ManiSkillEnv("PickCube", end_on_success="yes")
