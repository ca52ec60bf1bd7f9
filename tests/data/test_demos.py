"""Demonstrations: generate, convert, pad, store, load, replay to success; resume after a kill."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from vlafail_rl.data.demos import DemoConfig, generate_demos, load_dataset
from vlafail_rl.envs import TASKS, ManiSkillEnv

pytestmark = pytest.mark.slow


def replay_succeeds(task: str, data, doc, i: int) -> bool:
    env = ManiSkillEnv(task, control_mode=doc["control_mode"], episode_length=doc["horizon"])
    td = env.reset_with_seed(int(data["seed"][i]))
    torch.testing.assert_close(td["observation"], data["obs"][i, 0])  # same initial state
    for t in range(doc["horizon"]):
        td["action"] = data["action"][i, t]
        td = env.step(td)["next"].clone()
    env.close()
    return bool(td["success"])


@pytest.mark.parametrize("task", list(TASKS))
def test_demos_generate_load_and_replay_to_success(task, tmp_path):
    path = generate_demos(
        DemoConfig(task=task, num=2, out_dir=tmp_path / task, max_seeds=16), progress=False
    )
    data, doc = load_dataset(path)
    spec = TASKS[task]
    assert doc["task"] == task and doc["control_mode"] == spec.control_mode
    assert data.batch_size == torch.Size([2])
    assert data["obs"].shape[:2] == (2, spec.horizon) and data["action"].shape[:2] == (
        2,
        spec.horizon,
    )
    assert bool(data["success"][:, -1].all())  # successful at the horizon
    for i in range(2):
        n = int(data["demo_length"][i])
        held = data["action"][i, n:, :-1]
        assert torch.count_nonzero(held) == 0  # padded with stationary actions
    assert replay_succeeds(task, data, doc, 0)


def test_bad_task_and_mixed_directories(tmp_path):
    with pytest.raises(ValueError, match="valid tasks"):
        DemoConfig(task="Juggle")
    generate_demos(DemoConfig(task="PushCube", num=1, out_dir=tmp_path), progress=False)
    with pytest.raises(ValueError, match="already holds demos with task='PushCube'"):
        generate_demos(DemoConfig(task="PullCube", num=1, out_dir=tmp_path), progress=False)
    with pytest.raises(FileNotFoundError, match="no demo dataset"):
        load_dataset(tmp_path / "nothing")


def test_demos_in_a_suite_are_recorded_in_its_scene(tmp_path):
    with pytest.raises(ValueError, match=r"unknown suite 'nope'.*valid suites: id, layout"):
        DemoConfig(task="PushCube", suite="nope")
    with pytest.raises(ValueError, match="obs_mode='rgb'"):
        DemoConfig(task="PushCube", suite="recolor")  # image-only, with state demos
    path = generate_demos(
        DemoConfig(task="PushCube", num=1, out_dir=tmp_path, suite="layout", max_seeds=8),
        progress=False,
    )
    data, doc = load_dataset(path)
    assert doc["suite"] == "layout"
    seed = int(data["seed"][0])
    # the first observation is the layout suite's reset of that seed, not the ID one
    layout = ManiSkillEnv("PushCube", suite="layout")
    ident = ManiSkillEnv("PushCube")
    want, other = layout.reset_with_seed(seed), ident.reset_with_seed(seed)
    layout.close()
    ident.close()
    torch.testing.assert_close(data["obs"][0, 0], want["observation"])
    assert not torch.allclose(data["obs"][0, 0], other["observation"])
    with pytest.raises(ValueError, match="already holds demos with suite='layout', not 'id'"):
        generate_demos(DemoConfig(task="PushCube", num=2, out_dir=tmp_path), progress=False)


def test_interrupted_generation_resumes_without_loss_or_duplicates(tmp_path):
    out = tmp_path / "pick"
    cmd = [
        sys.executable,
        "-m",
        "vlafail_rl.cli.main",
        "demos",
        "--task",
        "PickCube",
        "--num",
        "6",
        "--workers",
        "2",
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    episodes = out / "episodes"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(episodes.glob("*.safetensors"))) < 2:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # a hard kill of the run and its workers
    proc.wait()
    first = {p.name: p.stat().st_mtime_ns for p in episodes.glob("*.safetensors")}
    assert 2 <= len(first) < 6 + 2
    assert not (out / "dataset.json").exists() or len(first) >= 6
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    after = {p.name: p.stat().st_mtime_ns for p in episodes.glob("*.safetensors")}
    for name, mtime in first.items():  # nothing finished before the kill was redone or lost
        assert after[name] == mtime
    _, doc = load_dataset(out)
    assert doc["num_episodes"] == 6 and len(set(doc["seeds"])) == 6
    assert not list(episodes.glob("*.tmp"))


def test_demo_workers_exit_when_their_parent_is_killed(tmp_path):
    """SIGKILL of the parent alone (no process group kill) leaves no planning orphans."""
    import psutil

    cmd = [sys.executable, "-m", "vlafail_rl.cli.main", "demos", "--task", "PickCube"]
    cmd += ["--num", "50", "--workers", "2", "--out", str(tmp_path / "pick")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parent = psutil.Process(proc.pid)
    episodes = tmp_path / "pick" / "episodes"
    deadline = time.time() + 120
    while time.time() < deadline and not list(episodes.glob("*.safetensors")):
        time.sleep(0.2)  # the workers are up and planning
    workers = [c for c in parent.children(recursive=True) if "python" in c.name().lower()]
    assert workers, "no worker processes found"
    proc.kill()
    proc.wait()
    _, alive = psutil.wait_procs(workers, timeout=20)
    for p in alive:  # do not leave them behind if the test fails
        p.kill()
    assert not alive, [p.pid for p in alive]


def test_demo_after_a_grasping_demo_starts_from_a_fresh_reset_observation():
    """A worker's second demo must not carry the first demo's contacts into its first
    observation (PickCube's is-grasped entry read 1.0 there before the fix)."""
    from vlafail_rl.data.demos import _DemoMaker

    maker = _DemoMaker("PickCube", None, None, "id", "state", 0)
    demos = [d for d in (maker.make(seed) for seed in range(4)) if d["ok"]][:2]
    assert len(demos) == 2
    first, second = demos
    assert first["tensors"]["obs"][-1, 18] == 1.0  # the first demo ends grasping the cube
    env = ManiSkillEnv("PickCube")
    fresh = env.reset_with_seed(second["seed"])["observation"]
    env.close()
    assert torch.equal(second["tensors"]["obs"][0], fresh)


def test_a_demo_does_not_depend_on_the_demos_its_worker_made_before():
    """Seeds go to whichever worker is free, so a dataset is only reproducible (and a resumed
    generation equal to an uninterrupted one) if each demo is a function of its seed alone:
    before the plan env started every plan from a fresh scene, seed 1 made after seed 0
    differed from seed 1 made first."""
    from vlafail_rl.data.demos import _DemoMaker

    def made(order: tuple[int, ...]) -> dict[int, dict]:
        maker = _DemoMaker("PickCube", None, None, "id", "state", 0)
        out = {seed: maker.make(seed) for seed in order}
        maker.env.close()
        return out

    after, first = made((0, 1, 2)), made((2, 1))
    for seed in (1, 2):
        assert after[seed]["ok"] and first[seed]["ok"]
        a, b = after[seed]["tensors"], first[seed]["tensors"]
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a), seed


def test_skipping_the_planning_envs_success_checks_changes_no_demo(monkeypatch):
    """The plan and conversion envs report success False without evaluating the task (a
    contact-force grasp test per step); the demos are the ones made with every check run,
    and the planning env evaluates again after the block."""
    import contextlib

    from vlafail_rl.data import demos

    def made() -> dict[int, dict]:
        maker = demos._DemoMaker("PickCube", None, None, "id", "state", 0)
        out = {seed: maker.make(seed) for seed in (0, 1)}
        success = maker.plan_env.unwrapped.evaluate()["success"]  # the task's own check again
        assert "evaluate" not in vars(maker.plan_env.unwrapped) and success.dtype == torch.bool
        maker.env.close()
        return out

    skipped = made()
    monkeypatch.setattr(demos, "_success_unchecked", lambda env: contextlib.nullcontext())
    checked = made()
    assert any(r["ok"] for r in skipped.values())
    for seed in (0, 1):
        assert skipped[seed]["ok"] == checked[seed]["ok"], seed
        a, b = skipped[seed].get("tensors", {}), checked[seed].get("tensors", {})
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), seed


def test_rgb_plus_state_demos_hold_the_state_demos_vector_and_the_image(tmp_path):
    """rgb+state demos store the very state vector a state demo of the same seed stores (the
    cube's pose and the goal included, which rgb demos lack) beside the camera image."""
    from vlafail_rl.data.demos import make_demo

    state = make_demo("PushCube", 0, obs_mode="state")
    both = make_demo("PushCube", 0, obs_mode="rgb+state", image_size=32)
    assert state["ok"] and both["ok"] and state["length"] == both["length"]
    assert torch.equal(both["tensors"]["obs"], state["tensors"]["obs"])
    assert torch.equal(both["tensors"]["action"], state["tensors"]["action"])
    pixels = both["tensors"]["pixels"]
    assert pixels.dtype == torch.uint8 and pixels.shape[1:] == (32, 32, 3)
    assert "pixels" not in state["tensors"]
    out = generate_demos(
        DemoConfig(task="PushCube", num=1, out_dir=tmp_path / "d", obs_mode="rgb+state")
    )
    data, doc = load_dataset(out)
    assert doc["obs_mode"] == "rgb+state" and doc["obs_dim"] == 35 and "pixels" in data.keys()
