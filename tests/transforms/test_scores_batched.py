"""ACC's and the monitor's state in the tensordict: a batched env with partial resets scores
each env as that env alone (real simulator, no mocks)."""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from vlafail_rl.calibration import calibrate
from vlafail_rl.envs import ChunkConfig, ManiSkillEnv
from vlafail_rl.transforms import ACCScore, FailureMonitor

pytestmark = pytest.mark.slow

MAKE = functools.partial(ManiSkillEnv, "PickCube", chunk=ChunkConfig(16, 8))
# 2 and 3 queries per episode: within STEPS queries env 0 resets after queries 1, 3 and 5 and
# env 1 after 2 and 5, so there are resets of env 0 alone, of env 1 alone and of both.
KWARGS = [{"episode_length": 16, "seed": 11}, {"episode_length": 24, "seed": 12}]
STEPS = 7
KEYS = (
    "acc_raw",
    "acc_score",
    "fail_alarm",
    "fail_alarm_latched",
    "fail_first_alarm_step",
    "fail_step",
)


def transforms() -> Compose:
    ts = calibrate({"acc": [[0.05], [0.1], [0.2]]}, alpha=0.5, fail_members=("acc",))
    return Compose(ACCScore(executed=8, v_min=1e-2), FailureMonitor(ts))


class Scripted:
    """Seeded random chunks by query index: env ``i`` of the batch gets ``chunks[k, i]`` at
    query ``k``, and so does env ``i`` run alone (``env_index=i``)."""

    def __init__(self, env_index: int | None = None) -> None:
        gen = torch.Generator().manual_seed(0)
        self.chunks = torch.rand(STEPS, 2, 16, 4, generator=gen) * 2 - 1
        self.env_index = env_index
        self.calls = 0

    def __call__(self, td):
        chunk = self.chunks[self.calls]
        self.calls += 1
        return td.set("action", chunk if self.env_index is None else chunk[self.env_index])


def scored_alone(i: int) -> TransformedEnv:
    return TransformedEnv(MAKE(**KWARGS[i]), transforms())


def make_scored(**kwargs) -> TransformedEnv:
    return TransformedEnv(MAKE(**kwargs), transforms())


@pytest.fixture(scope="module")
def alone():
    out = []
    for i in range(2):
        env = scored_alone(i)
        out.append(env.rollout(STEPS, Scripted(i), break_when_any_done=False)["next"])
        env.close()
    return torch.stack(out)  # [2, T], as a batched rollout


@pytest.mark.parametrize("where", ["outside", "inside"])
def test_batched_env_with_partial_resets_scores_each_env_as_alone(alone, where):
    if where == "outside":  # the transforms on the batch: one state tensor for both envs
        env = TransformedEnv(SerialEnv(2, MAKE, create_env_kwargs=KWARGS), transforms())
    else:  # the transforms in each worker: the state reaches them through the state spec
        env = SerialEnv(2, make_scored, create_env_kwargs=KWARGS)
    td = env.rollout(STEPS, Scripted(None), break_when_any_done=False)
    nxt = td["next"]
    done = nxt["done"].squeeze(-1).T  # [T, 2]
    assert done[1].tolist() == [True, False] and done[2].tolist() == [False, True]
    assert done[5].tolist() == [True, True]
    for key in KEYS:
        assert nxt[key].dtype == alone[key].dtype, key
        assert torch.equal(nxt[key], alone[key]), key
    assert nxt["fail_step"].squeeze(-1).tolist() == [[0, 1, 0, 1, 0, 1, 0], [0, 1, 2, 0, 1, 2, 0]]
    alarm = nxt["fail_alarm"]
    assert alarm.any() and not alarm.all()  # the comparison covers both outcomes
    # the state is declared: in the observation spec (step_mdp carries it) and the state spec
    obs, state = env.observation_spec, env.state_spec
    assert obs["acc_prev_chunk"].shape == (2, 16, 3)
    assert obs["acc_prev_chunk"].dtype == obs["chunk_ee_pos"].dtype
    for key in ("acc_ema", "acc_queries", "fail_alarm_latched", "fail_step_count"):
        assert obs[key].shape == (2, 1) and key in state.keys(), key
    assert obs.is_in(nxt[:, -1].select(*obs.keys(True, True)))
    check_env_specs(env, seed=0)
    env.close()


def test_h_comes_from_the_spec_before_any_step():
    acc = ACCScore(executed=8)
    env = TransformedEnv(MAKE(**KWARGS[0]), acc)
    assert acc.chunk_length is None
    _ = env.observation_spec
    assert acc.settings()["chunk_length"] == 16
    env.close()


def test_a_collector_on_one_env_scores_as_the_env_alone(alone):
    from torchrl.collectors import Collector

    policy = Scripted(0)
    collector = Collector(
        functools.partial(scored_alone, 0), policy, frames_per_batch=STEPS, total_frames=STEPS
    )
    policy.calls = 0  # the collector may have called the policy while it was built
    batch = next(iter(collector))
    collector.shutdown()
    for key in KEYS:
        assert torch.equal(batch["next", key], alone[0][key]), key
