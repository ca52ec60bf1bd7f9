"""Action layouts: tasks of several control modes in one policy action space. The math
against the definition, the env against the control mode's own env (real simulator)."""

from __future__ import annotations

import pickle

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from vlafail_rl.envs import ChunkConfig, ManiSkillEnv, make_env
from vlafail_rl.envs.layout import MODE_ENTRIES, ActionLayout, shared_action_layouts

POS_IN_POSE = ActionLayout(7, (0, 1, 2, 6))


def test_select_and_embed_follow_the_index_brute_force():
    layout = ActionLayout(5, (3, 0, 4))
    x = torch.randn(2, 6, 3)
    wide = layout.embed(x)
    assert wide.shape == (2, 6, 5)
    for k, i in enumerate(layout.index):  # entry k of the task's action is entry i of the wide
        assert torch.equal(wide[..., i], x[..., k])
    assert not bool(wide[..., 1].any() or wide[..., 2].any())  # the others are zero
    assert torch.equal(layout.select(wide), x)
    assert layout.dim == 3
    assert ActionLayout.from_json(layout.to_json()) == layout
    # as collection ships it to its workers: pickled before and after first use
    for sent in (ActionLayout(5, (3, 0, 4)), layout):
        back = pickle.loads(pickle.dumps(sent))
        assert back == layout and torch.equal(back.select(wide), x)


@pytest.mark.parametrize(
    ("width", "index", "match"),
    [
        (0, (0,), "width must be a positive int, got 0"),
        (4, (), r"index must be distinct ints, got \(\)"),
        (4, (1, 1), r"index must be distinct ints, got \(1, 1\)"),
        (4, (0, 4), r"index \[0, 4\] must lie in \[0, 4\)"),
        (4, (0.5,), r"index must be distinct ints, got \(0.5,\)"),
    ],
)
def test_bad_layouts_are_refused_quoting_the_value(width, index, match):
    with pytest.raises(ValueError, match=match):
        ActionLayout(width, index)


def test_a_malformed_json_layout_is_refused_quoting_it():
    with pytest.raises(ValueError, match=r"got \{'width': 7\}"):
        ActionLayout.from_json({"width": 7})
    with pytest.raises(ValueError, match="must be a list of ints, got '0126'"):
        ActionLayout.from_json({"width": 7, "index": "0126"})
    with pytest.raises(ValueError, match=r"action layout's width"):
        ActionLayout.from_json({"width": "7", "index": [0]})


def test_a_wrong_action_size_is_refused():
    with pytest.raises(ValueError, match="actions have 4 entries; this layout expects 7"):
        POS_IN_POSE.select(torch.zeros(4))
    with pytest.raises(ValueError, match="actions have 7 entries; this layout's task has 4"):
        POS_IN_POSE.embed(torch.zeros(7))


def test_shared_layouts_put_each_mode_by_its_entries_names():
    pos = ("pd_ee_delta_pos", 4)
    one = shared_action_layouts({"PickCube": pos, "PushCube": pos})
    assert one == {"PickCube": None, "PushCube": None}  # one mode: its own actions
    mixed = shared_action_layouts(
        {"PickCube": ("pd_ee_delta_pos", 4), "LiftPegUpright": ("pd_ee_delta_pose", 7)}
    )
    assert mixed == {"PickCube": POS_IN_POSE, "LiftPegUpright": None}
    # brute force from the names: entry k of the narrow mode is the wide entry of its name
    wide, narrow = MODE_ENTRIES["pd_ee_delta_pose"], MODE_ENTRIES["pd_ee_delta_pos"]
    assert [wide[i] for i in mixed["PickCube"].index] == list(narrow)


def test_modes_that_cannot_share_an_action_are_refused_naming_them():
    with pytest.raises(ValueError, match=r"not \{'A': 'pd_joint_delta_pos'\}"):
        shared_action_layouts({"A": ("pd_joint_delta_pos", 8), "B": ("pd_ee_delta_pos", 4)})
    with pytest.raises(ValueError, match=r"action sizes are not .*'B': \('pd_ee_delta_pos', 5\)"):
        shared_action_layouts({"A": ("pd_ee_delta_pose", 7), "B": ("pd_ee_delta_pos", 5)})


def test_modes_whose_entries_neither_holds_are_refused(monkeypatch):
    # no two of the table's modes are like this today; a table entry added for one (here a
    # made-up mode with a roll entry) must be refused, not laid out with a wrong index
    import vlafail_rl.envs.layout as layout

    table = {**layout.MODE_ENTRIES, "pd_ee_delta_pos_roll": ("x", "y", "z", "roll", "gripper")}
    monkeypatch.setattr(layout, "MODE_ENTRIES", table)
    modes = {"A": ("pd_ee_delta_pose", 7), "B": ("pd_ee_delta_pos_roll", 5)}
    with pytest.raises(
        ValueError, match=r"B's control mode 'pd_ee_delta_pos_roll' has entries \['roll'\]"
    ):
        layout.shared_action_layouts(modes)


@pytest.mark.slow
def test_an_env_with_a_layout_acts_exactly_as_the_modes_own_env():
    """PickCube in pd_ee_delta_pos, fed 7-entry actions through the layout, runs the same
    trajectory bit for bit as its own 4-entry env fed the selected entries; what the
    controller ignores (the rotation entries) changes nothing."""
    chunk = ChunkConfig(16, 8)
    own = ManiSkillEnv("PickCube", chunk=chunk, seed=3)
    wide = ManiSkillEnv("PickCube", chunk=chunk, seed=3, action_layout=POS_IN_POSE)
    assert wide.action_spec.shape == (16, 7) and own.action_spec.shape == (16, 4)
    gen = torch.Generator().manual_seed(0)
    a, b = own.reset(), wide.reset()
    for _ in range(4):
        actions = torch.rand(16, 4, generator=gen) * 2 - 1
        noise = torch.randn(16, 7, generator=gen)  # what the rotation entries say
        wide_actions = POS_IN_POSE.embed(actions) + noise * (1 - POS_IN_POSE.embed(torch.ones(4)))
        a = own.step(a.set("action", actions))["next"]
        b = wide.step(b.set("action", wide_actions))["next"]
        for key in ("observation", "ee_pos", "chunk_ee_pos", "reward", "success"):
            assert torch.equal(a[key], b[key]), key
    check_env_specs(wide)
    assert wide.env_config()["action_layout"] == {"width": 7, "index": [0, 1, 2, 6]}
    assert "action_layout" not in own.env_config()  # the record of layout-free envs is unchanged
    with pytest.raises(ValueError, match=r"PickCube in pd_ee_delta_pose takes 7 action entries"):
        ManiSkillEnv("PickCube", control_mode="pd_ee_delta_pose", action_layout=POS_IN_POSE)
    with pytest.raises(ValueError, match="action_layout must be an ActionLayout or None, got"):
        ManiSkillEnv("PickCube", action_layout={"width": 7, "index": [0, 1, 2, 6]})
    # the suites' perturbations see the policy's actions: action noise on the wide chunk
    noisy = make_env("PickCube", "action-noise", chunk=chunk, seed=3, action_layout=POS_IN_POSE)
    td = noisy.rollout(2)
    assert td["action"].shape == (2, 16, 7)
    for env in (own, wide, noisy):
        env.close()
