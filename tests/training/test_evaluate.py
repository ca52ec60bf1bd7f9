"""evaluate_success: successes over real ManiSkill rollouts, and which of the task's own
success conditions the failed episodes met at the horizon."""

from __future__ import annotations

import torch

from vlafail_rl.envs import ChunkConfig, ManiSkillEnv, make_env
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer
from vlafail_rl.policies.module import FlowPolicyActor, as_chunked_policy
from vlafail_rl.training import SuccessRate, evaluate_success

PICKCUBE_CONDITIONS = {"is_obj_placed", "is_robot_static", "is_grasped"}


def test_task_conditions_are_maniskills_own_boolean_entries_at_a_reset():
    env = ManiSkillEnv("PickCube", chunk=ChunkConfig(16, 8), seed=0)
    try:
        env.reset()
        conditions = env.task_conditions()
        assert set(conditions) == PICKCUBE_CONDITIONS  # success (and fail) left out
        assert all(v.shape == (1,) and v.dtype == torch.bool for v in conditions.values())
        # at the start the cube rests on the table, away from the goal, not in the gripper
        assert not conditions["is_grasped"][0] and not conditions["is_obj_placed"][0]
    finally:
        env.close()


def test_failures_are_counted_by_the_conditions_maniskill_reports_for_them():
    # untrained, its actions normalised to about zero: the arm stays where it is, so every
    # episode fails with the robot static and the cube neither grasped nor placed
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=42, action_dim=4, width=32, depth=1, heads=2)
    policy = FlowPolicy(cfg, Normalizer.fit(torch.randn(64, 42), torch.randn(64, 4) * 1e-4))
    rate = evaluate_success(policy, "PickCube", episodes=2, seed=10_000)
    assert rate.successes == 0 and rate.failures == 2
    assert rate.failures_meeting["is_robot_static"] == 2  # not a count that is always zero
    # brute force: the same rollouts by hand, each episode's end read from the raw ManiSkill env
    c = as_chunked_policy(policy)
    env = make_env("PickCube", "id", chunk=ChunkConfig(c.chunk_length, c.executed), seed=10_000)
    actor = FlowPolicyActor(c, noise="fixed", features=False)
    raw = (env if isinstance(env, ManiSkillEnv) else env.base_env)._env.unwrapped  # ManiSkill's
    want = dict.fromkeys(sorted(PICKCUBE_CONDITIONS), 0)
    try:
        for _ in range(2):
            td = env.reset()
            for _ in range(env.episode_length // c.executed):
                td = env.step(actor(td))["next"]
            info = raw.evaluate()
            assert not bool(info["success"][0])
            for name in want:
                want[name] += int(bool(info[name][0]))
    finally:
        env.close()
    assert rate.failures_meeting == want


def test_describe_failures_names_each_condition_with_its_count():
    rate = SuccessRate("PickCube", "id", 40, 16, {"is_grasped": 24, "is_obj_placed": 0})
    assert rate.describe_failures() == (
        "24 of 40 failed; at the horizon, of them: is_grasped 24, is_obj_placed 0"
    )
    assert SuccessRate("PickCube", "id", 5, 5).describe_failures() == "0 of 5 failed"
