"""The LeRobot adapter against real lerobot code (0.7.x): tiny SmolVLA from a checkpoint
folder, tiny pi0 / pi05 built in-process; the tap at the first denoising call, noise
determinism, the refusals, and a server round trip equal to in-process bit for bit."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from lerobot_helpers import INSTRUCTIONS, batch, tiny_pi

from vlafail_rl.policies import load_chunked_policy, sample_chunks
from vlafail_rl.policies.interface import check_policy
from vlafail_rl.policies.lerobot import (
    LEROBOT_TESTED,
    LeRobotChunkedPolicy,
    lerobot_fingerprint,
    load_lerobot_policy,
)
from vlafail_rl.policies.remote import RemotePolicy
from vlafail_rl.policies.server import PolicyServer


def test_the_tested_lerobot_release_is_installed():
    import lerobot

    assert lerobot.__version__.split(".")[:2] == LEROBOT_TESTED.split(".")[:2]


def _first_call_input(policy, b, noise):
    """The input of every call of the expert's output projection, by a hook of its own."""
    calls = []
    proj = policy.module.model.action_out_proj
    handle = proj.register_forward_pre_hook(lambda m, a: calls.append(a[0].detach().clone()))
    try:
        policy.predict_action_chunk(b, noise)
    finally:
        handle.remove()
    return calls


def _check_adapter(policy, steps: int) -> None:
    check_policy(policy)
    b = batch(3)
    noise = torch.randn(3, *policy.noise_shape, generator=torch.Generator().manual_seed(1))
    chunk = policy.predict_action_chunk(b, noise)
    assert chunk.shape == (3, policy.chunk_length, policy.action_dim)
    assert torch.equal(chunk, policy.predict_action_chunk(b, noise))  # same noise, same chunk
    other = policy.predict_action_chunk(b, torch.randn(3, *policy.noise_shape))
    assert not torch.equal(chunk, other)
    feats = policy.llmd_features(b)
    assert feats.shape == (3, policy.chunk_length, policy.feature_dim)
    assert torch.equal(feats, policy.llmd_features(b))
    calls = _first_call_input(policy, b, policy.prior_noise.expand(3, *policy.noise_shape))
    assert len(calls) == steps  # one call per denoising step
    assert torch.equal(calls[0].float(), feats)  # the tap keeps the first, from a0*
    assert not torch.equal(calls[1].float(), feats)
    both = policy.predict_with_features(b, policy.prior_noise.expand(3, *policy.noise_shape))
    assert torch.equal(both[1], feats)
    assert torch.equal(
        both[0], policy.predict_action_chunk(b, policy.prior_noise.expand(3, *policy.noise_shape))
    )
    assert sample_chunks(policy, b, 2).shape == (3, 2, policy.chunk_length, policy.action_dim)


def test_smolvla_from_its_folder_through_the_protocol(smolvla_dir):
    policy, meta = load_chunked_policy(smolvla_dir)
    assert isinstance(policy, LeRobotChunkedPolicy) and policy.kind == "smolvla"
    assert meta["fingerprint"] == lerobot_fingerprint(smolvla_dir)
    assert policy.noise_shape == (8, 32) and policy.executed == 4
    _check_adapter(policy, steps=policy.module.config.num_steps)


@pytest.mark.parametrize("kind", ["pi0", "pi05"])
def test_pi0_and_pi05_through_the_protocol(kind, monkeypatch, tmp_path):
    policy, pre, post = tiny_pi(kind, monkeypatch, tok_dir=tmp_path / "tok")
    chunked = LeRobotChunkedPolicy(policy, pre, post, instruction=INSTRUCTIONS[0], executed=4)
    _check_adapter(chunked, steps=policy.config.num_inference_steps)


def test_pi05_memory_options_are_refused_by_name(monkeypatch, tmp_path):
    policy, pre, post = tiny_pi("pi05", monkeypatch, tok_dir=tmp_path / "tok")
    for option in ("use_visual_memory", "use_proprioceptive_memory"):
        patched = copy.copy(policy.config)
        setattr(patched, option, True)
        policy.config, saved = patched, policy.config
        try:
            with pytest.raises(ValueError, match=f"{option}=True: that memory keeps every"):
                LeRobotChunkedPolicy(policy, pre, post, instruction=INSTRUCTIONS[0], executed=4)
        finally:
            policy.config = saved


def test_bad_policies_and_instructions_are_one_line_errors(smolvla_dir, tmp_path):
    policy, _ = load_lerobot_policy(smolvla_dir)
    lerobot_policy, pre, post = policy.module, policy.pre, policy.post
    with pytest.raises(ValueError, match=r"cannot encode \['grasp', 'banana'\]"):
        policy.set_instruction("grasp the banana")
    with pytest.raises(ValueError, match="ACC needs 1 <= executed < chunk_size = 8"):
        LeRobotChunkedPolicy(lerobot_policy, pre, post, instruction="push the cube", executed=8)
    # without a camera feature
    cfg = copy.copy(lerobot_policy.config)
    cfg.input_features = {
        k: v for k, v in cfg.input_features.items() if not k.startswith("observation.images")
    }
    lerobot_policy.config, saved = cfg, lerobot_policy.config
    try:
        with pytest.raises(ValueError, match="has no camera feature: pi0, pi05 and SmolVLA"):
            LeRobotChunkedPolicy(lerobot_policy, pre, post, instruction="push", executed=4)
    finally:
        lerobot_policy.config = saved
    # without the expert's output projection
    proj = lerobot_policy.model.action_out_proj
    del lerobot_policy.model.action_out_proj
    try:
        with pytest.raises(ValueError, match=r"has no 'model\.action_out_proj'"):
            LeRobotChunkedPolicy(lerobot_policy, pre, post, instruction="push", executed=4)
    finally:
        lerobot_policy.model.action_out_proj = proj
    # a folder without the sidecar
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "config.json").write_text((smolvla_dir / "config.json").read_text())
    with pytest.raises(ValueError, match=r"has no vlafail\.json with an 'instruction'"):
        load_lerobot_policy(bare)
    other = tmp_path / "act"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"type": "act"}))
    with pytest.raises(ValueError, match="registered formats"):
        load_chunked_policy(other)


def test_a_served_smolvla_answers_as_in_process_bit_for_bit(smolvla_dir):
    policy, meta = load_chunked_policy(smolvla_dir)
    b = batch(2, seed=5)
    noise = torch.randn(2, *policy.noise_shape, generator=torch.Generator().manual_seed(2))
    a0 = policy.prior_noise.expand(2, *policy.noise_shape)
    with PolicyServer(policy, meta, max_batch=1) as server:
        remote = RemotePolicy(server.url, server.token)
        assert remote.meta["fingerprint"] == meta["fingerprint"]
        assert torch.equal(remote.prior_noise, policy.prior_noise)
        assert (remote.feature_dim, remote.noise_shape) == (policy.feature_dim, policy.noise_shape)
        assert torch.equal(
            remote.predict_action_chunk(b, noise), policy.predict_action_chunk(b, noise)
        )
        assert torch.equal(remote.llmd_features(b), policy.llmd_features(b))
        for mine, theirs in zip(
            remote.predict_with_features(b, a0), policy.predict_with_features(b, a0), strict=True
        ):
            assert torch.equal(mine, theirs)
        remote.close()


def test_camera_images_and_smaller_states_are_brought_to_the_policy(smolvla_dir):
    """A 128 x 128 camera image gives what its resize_pixels to the policy's 64 gives (the
    demos' resize); a task's smaller state is zero-padded to the policy's state size."""
    from tensordict import TensorDict

    from vlafail_rl.policies.module import resize_pixels

    policy, _ = load_chunked_policy(smolvla_dir)
    g = torch.Generator().manual_seed(3)
    big = torch.randint(0, 256, (2, 128, 128, 3), generator=g, dtype=torch.uint8)
    state = torch.randn(2, 6, generator=g)
    noise = torch.randn(2, *policy.noise_shape, generator=g)
    camera = TensorDict({"observation": state, "pixels": big}, [2])
    stored = TensorDict(
        {
            "observation": torch.nn.functional.pad(state, (0, policy.obs_dim - 6)),
            "pixels": resize_pixels(big, policy.image_size),
        },
        [2],
    )
    assert torch.equal(
        policy.predict_action_chunk(camera, noise), policy.predict_action_chunk(stored, noise)
    )
    too_big = TensorDict({"observation": torch.randn(2, 40), "pixels": big}, [2])
    with pytest.raises(ValueError, match="observations of size 40"):
        policy.llmd_features(too_big)


def test_finer_patches_give_the_policy_more_image_tokens(tmp_path):
    from lerobot_helpers import ACTION, SIDE, tiny_smolvla

    tokens = {}
    for patch in (16, 8):
        policy, _ = load_chunked_policy(tiny_smolvla(tmp_path / str(patch), patch_size=patch))
        vlm = policy.module.model.vlm_with_expert
        tokens[patch] = vlm.embed_image(torch.zeros(1, 3, SIDE, SIDE)).shape[1]
        chunk = policy.predict_action_chunk(batch(2), policy.prior_noise.expand(2, 8, 32))
        assert chunk.shape == (2, 8, ACTION) and torch.isfinite(chunk).all()
    # (64 / patch)^2 patches, 2 x 2 of them merged into one token by SmolVLM's pixel shuffle
    assert tokens == {16: 4, 8: 16}
    with pytest.raises(ValueError, match="image_size=64, patch_size=12"):
        tiny_smolvla(tmp_path / "bad", patch_size=12)


def test_the_observation_mode_travels_from_the_sidecar_to_the_client(smolvla_dir, tmp_path):
    """A policy trained on rgb+state demos says so in its sidecar; the adapter, the served
    spec and the remote client carry it, so the client's envs observe the full state (a
    silently zero-padded robot-only state is what it would get otherwise)."""
    import shutil

    from vlafail_rl.policies import obs_mode_of
    from vlafail_rl.policies.interface import check_env_inputs
    from vlafail_rl.policies.lerobot import SIDECAR, write_sidecar

    plain, _ = load_chunked_policy(smolvla_dir)
    assert obs_mode_of(plain) == "rgb"  # a sidecar written before obs_mode: rgb
    folder = tmp_path / "privileged"
    shutil.copytree(smolvla_dir, folder)
    side = json.loads((folder / SIDECAR).read_text())
    write_sidecar(folder, side["instruction"], side["executed"], obs_mode="rgb+state")
    policy, meta = load_chunked_policy(folder)
    assert policy.obs_mode == "rgb+state" and obs_mode_of(policy) == "rgb+state"
    with PolicyServer(policy, meta, max_batch=1) as server:
        remote = RemotePolicy(server.url, server.token)
        assert obs_mode_of(remote) == "rgb+state"
        assert check_env_inputs(remote, None, None) == ("rgb+state", 64)
        with pytest.raises(ValueError, match=r"is a 'rgb\+state' policy .* obs_mode='rgb'"):
            check_env_inputs(remote, "rgb", None, "the served policy")
        remote.close()
    lerobot_policy, pre, post = policy.module, policy.pre, policy.post
    with pytest.raises(ValueError, match=r"obs_mode='state' for .*: a LeRobot VLA reads camera"):
        LeRobotChunkedPolicy(
            lerobot_policy, pre, post, instruction="push", executed=4, obs_mode="state"
        )


def test_a_state_larger_than_smolvlas_default_32_entries_is_taken(tmp_path):
    """PickCube's full state vector (rgb+state) has 42 entries; SmolVLA pads the state to
    max_state_dim, 32 by default, so the builder raises it to the state's size."""
    from lerobot_helpers import ACTION, INSTRUCTIONS, SIDE

    from vlafail_rl.policies.lerobot_tiny import build_tiny_smolvla

    folder = build_tiny_smolvla(
        tmp_path / "wide", state_dim=42, action_dim=ACTION, instructions=INSTRUCTIONS,
        image_size=SIDE, chunk_size=8, executed=4,
    )  # fmt: skip
    policy, _ = load_chunked_policy(folder)
    assert policy.obs_dim == 42 and policy.module.config.max_state_dim == 42
    g = torch.Generator().manual_seed(0)
    from tensordict import TensorDict

    frames = TensorDict(
        {
            "observation": torch.randn(2, 42, generator=g),
            "pixels": torch.randint(0, 256, (2, SIDE, SIDE, 3), generator=g, dtype=torch.uint8),
        },
        [2],
    )
    chunk = policy.predict_action_chunk(frames, policy.prior_noise.expand(2, 8, 32))
    assert chunk.shape == (2, 8, ACTION) and torch.isfinite(chunk).all()
    changed = frames.clone()
    changed["observation"][:, 40] += 1.0  # an entry past the default 32 reaches the policy
    assert not torch.equal(policy.llmd_features(changed), policy.llmd_features(frames))
