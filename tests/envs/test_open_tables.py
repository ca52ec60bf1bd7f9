"""Users add tasks and OOD suites from their own code (register_task / register_suite)."""

from __future__ import annotations

import pytest
import torch

from vlafail_rl.envs import (
    ChunkConfig,
    get_suite,
    list_suites,
    make_env,
    register_suite,
    register_task,
    unregister_suite,
    unregister_task,
)


@pytest.fixture
def slow_arm():
    spec = register_suite(
        "test-late", "actuation", "actions applied 3 control steps late (test)", action_latency=3
    )
    yield spec
    unregister_suite("test-late")


def test_bad_registrations_name_the_problem():
    with pytest.raises(ValueError, match="registered already"):
        register_suite("layout", "layout", "again")
    with pytest.raises(ValueError, match="family 'id'"):
        register_suite("test-x", "id", "x")
    with pytest.raises(ValueError, match="action_latency must be an int >= 0, got -1"):
        register_suite("test-x", "actuation", "x", action_latency=-1)
    with pytest.raises(ValueError, match="episode_length must be a positive int, got 0"):
        register_task("Nothing", "Nothing-v1", 0, "pd_ee_delta_pos")
    unregister_suite("layout")  # built-in suites cannot be removed
    assert "layout" in list_suites("PickCube")


def test_a_suite_restricted_to_tasks_and_kwargs(slow_arm):
    spec = register_suite(
        "test-pick-heavy", "object", "cube 2x heavier", task_kwargs={"mass_scale": 2.0},
        tasks=("PickCube",),
    )  # fmt: skip
    try:
        assert "test-pick-heavy" in list_suites("PickCube")
        assert "test-pick-heavy" not in list_suites("PushCube")
        assert get_suite("PickCube", "test-pick-heavy") is spec
        assert "test-late" in list_suites("PushCube")
    finally:
        unregister_suite("test-pick-heavy")


@pytest.mark.slow
def test_registered_maniskill_task_runs_with_the_actuation_suites():
    register_task("PokeCube", "PokeCube-v1", 48, "pd_ee_delta_pos")
    try:
        # its class takes none of the physical suites' kwargs: only actuation/sensing apply
        assert list_suites("PokeCube") == ["id", "obs-noise", "action-noise", "latency"]
        env = make_env("PokeCube", "latency", chunk=ChunkConfig(16, 8), seed=0)
        td = env.rollout(6)  # 48 steps = 6 queries: the episode ends at its length
        env.close()
        assert bool(td["next", "truncated"][-1]) and not bool(td["next", "truncated"][:-1].any())
    finally:
        unregister_task("PokeCube")


@pytest.mark.slow
def test_registered_suite_reaches_collection_workers_that_never_saw_it(slow_arm, ckpt, tmp_path):
    from vlafail_rl.data.rollouts import CollectConfig, collect_rollouts, load_rollouts

    path, stats = ckpt
    cfg = CollectConfig(
        ckpt=path, stats=stats, suite="test-late", episodes=2, workers=2, out=tmp_path / "r"
    )
    collect_rollouts(cfg, progress=False)  # two spawned worker processes
    late = load_rollouts(tmp_path / "r")
    assert [e.meta["suite"] for e in late] == ["test-late", "test-late"]
    collect_rollouts(
        CollectConfig(ckpt=path, stats=stats, suite="id", episodes=2, out=tmp_path / "id"),
        progress=False,
    )
    plain = load_rollouts(tmp_path / "id")
    # same seeds, same policy: only the 3-step latency separates them
    assert late[0].seed == plain[0].seed
    torch.testing.assert_close(late[0].steps["observation"][0], plain[0].steps["observation"][0])
    assert not torch.equal(late[0].steps["observation"][1], plain[0].steps["observation"][1])


def test_cli_plugin_registers_a_suite_before_parsing(tmp_path, monkeypatch, capsys):
    from vlafail_rl.cli.main import main

    (tmp_path / "my_late_suite.py").write_text(
        "from vlafail_rl.envs import register_suite\n"
        "register_suite('test-very-late', 'actuation', 'actions 5 steps late', action_latency=5)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        assert main(["--plugin", "my_late_suite", "suites", "--task", "PushCube"]) == 0
        assert "test-very-late" in capsys.readouterr().out
    finally:
        unregister_suite("test-very-late")
    assert main(["--plugin", "no_such_module_here", "suites"]) == 2
    assert "No module named 'no_such_module_here'" in capsys.readouterr().err
