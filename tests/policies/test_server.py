"""The policy server and its client over real websockets on loopback: answers equal to
in-process calls bit for bit, batching across clients, and every refusal a clear error."""

from __future__ import annotations

import threading
import time

import pytest
import torch
from tensordict import TensorDict

from vlafail_rl.policies import (
    FlowPolicy,
    FlowPolicyConfig,
    Normalizer,
    load_chunked_policy,
    sample_chunks,
    save_policy,
)
from vlafail_rl.policies.remote import PolicyServerError, RemotePolicy
from vlafail_rl.policies.server import PolicyServer, write_address
from vlafail_rl.policies.wire import PROTOCOL, WireError, decode, encode


@pytest.fixture(scope="module")
def served_path(tmp_path_factory):
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(obs_dim=12, action_dim=4, width=32, depth=1, heads=2)
    policy = FlowPolicy(cfg, Normalizer.fit(torch.randn(64, 12), torch.randn(64, 4)))
    path = tmp_path_factory.mktemp("served") / "ckpt"
    save_policy(policy.eval(), path)
    return path


@pytest.fixture(scope="module")
def served(served_path):
    return load_chunked_policy(served_path)


def _batch(b, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": torch.randn(b, 12, generator=g)}, [b])


def test_every_method_answers_as_in_process_bit_for_bit(served, tmp_path):
    policy, meta = served
    b = _batch(3)
    noise = torch.randn(3, *policy.noise_shape)
    a0 = policy.prior_noise.expand(3, *policy.noise_shape)
    with PolicyServer(policy, meta, max_batch=1) as server:
        address = write_address(tmp_path / "addr", server.url, server.token, meta["fingerprint"])
        assert (address / "token").stat().st_mode & 0o077 == 0  # the user's alone
        remote, rmeta = load_chunked_policy(address)
        assert isinstance(remote, RemotePolicy) and rmeta["fingerprint"] == meta["fingerprint"]
        assert torch.equal(remote.prior_noise, policy.prior_noise)
        assert remote.noise_seed == policy.noise_seed and remote.in_keys == policy.in_keys
        assert set(remote.capabilities) == {"predict_with_features", "sample_chunks", "flow_loss"}
        assert torch.equal(
            remote.predict_action_chunk(b, noise), policy.predict_action_chunk(b, noise)
        )
        assert torch.equal(remote.llmd_features(b), policy.llmd_features(b))
        assert torch.equal(remote.llmd_features(b, noise), policy.llmd_features(b, noise))
        for mine, theirs in zip(
            remote.predict_with_features(b, a0), policy.predict_with_features(b, a0), strict=True
        ):
            assert torch.equal(mine, theirs)
        chunks, t = torch.randn(3, 16, 4), torch.rand(3, 2)
        n2 = torch.randn(3, 2, *policy.noise_shape)
        assert torch.equal(remote.flow_loss(b, chunks, t, n2), policy.flow_loss(b, chunks, t, n2))
        one = sample_chunks(remote, b, 4, torch.Generator().manual_seed(7))
        two = sample_chunks(remote, b, 4, torch.Generator().manual_seed(7))
        assert one.shape == (3, 4, 16, 4) and torch.equal(one, two)  # seeded by the generator
        torch.manual_seed(11)
        drawn = remote.predict_action_chunk(b)  # random noise drawn on the client's side
        torch.manual_seed(11)
        assert torch.equal(drawn, policy.predict_action_chunk(b, torch.randn(3, 16, 4)))
        remote.close()


def test_clients_that_ask_together_share_one_batch(served):
    policy, meta = served

    class Slow:  # a policy slow enough that the other clients' queries queue up
        def __getattr__(self, name):
            return getattr(policy, name)

        def predict_action_chunk(self, batch, noise=None):
            time.sleep(0.05)
            return policy.predict_action_chunk(batch, noise)

    with PolicyServer(Slow(), meta, max_batch=32) as server:
        clients = [RemotePolicy(server.url, server.token) for _ in range(4)]
        batches = [_batch(2, seed=i) for i in range(4)]
        noise = [torch.randn(2, *policy.noise_shape) for _ in range(4)]
        results: list = [None] * 4

        def ask(i):
            for _ in range(3):
                results[i] = clients[i].predict_action_chunk(batches[i], noise[i])

        threads = [threading.Thread(target=ask, args=(i,)) for i in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        assert server.calls == 12 and server.batches < server.calls
        for i in range(4):  # batched rows: equal up to the last bits of a float
            torch.testing.assert_close(
                results[i], policy.predict_action_chunk(batches[i], noise[i]), rtol=1e-5, atol=1e-6
            )
        for c in clients:
            c.close()


def test_a_wrong_token_another_version_and_bad_messages_are_refused(served):
    from websockets.sync.client import connect

    policy, meta = served
    with PolicyServer(policy, meta, token="secret") as server:
        with pytest.raises(PolicyServerError, match="refused the handshake: wrong token"):
            RemotePolicy(server.url, "guess")
        with connect(server.url, proxy=None) as ws:
            ws.send(encode({"op": "hello", "protocol": PROTOCOL + 1, "token": "secret"}))
            reply = decode(ws.recv(timeout=10))
            assert reply["kind"] == "version" and f"speaks protocol {PROTOCOL}" in reply["error"]
        with connect(server.url, proxy=None) as ws:
            ws.send(b"\xc1 not msgpack")
            assert "malformed hello" in decode(ws.recv(timeout=10))["error"]
        remote = RemotePolicy(server.url, "secret")
        with connect(server.url, proxy=None) as ws:  # after a good hello, bad calls
            ws.send(encode({"op": "hello", "protocol": PROTOCOL, "token": "secret"}))
            assert decode(ws.recv(timeout=10))["op"] == "welcome"
            bad_tensor = {"__tensor__": "float32", "shape": [2, 12], "data": b"short"}
            for message, expected in (
                ({"op": "call", "id": 1, "method": "steal", "batch": {}}, "unknown method"),
                (
                    {"op": "call", "id": 2, "method": "llmd_features", "batch": {}},
                    "the batch lacks ['observation']",
                ),
                (
                    {
                        "op": "call",
                        "id": 3,
                        "method": "llmd_features",
                        "batch": {"observation": bad_tensor},
                    },
                    "needs 96 bytes, got 5",
                ),
            ):
                ws.send(encode(message))
                reply = decode(ws.recv(timeout=10))
                assert reply["op"] == "error" and expected in reply["error"], reply
            ws.send("a text frame")
            assert "text frame" in decode(ws.recv(timeout=10))["error"]
        b = _batch(1)
        assert torch.equal(remote.llmd_features(b), policy.llmd_features(b))  # still serving
        remote.close()


def test_a_dead_slow_or_vanished_server_is_named(served):
    policy, meta = served
    with PolicyServer(policy, meta) as server:
        url = server.url
        remote = RemotePolicy(url, server.token)
    with pytest.raises(PolicyServerError, match="closed the connection during llmd_features"):
        remote.llmd_features(_batch(1))
    with pytest.raises(PolicyServerError, match=f"no policy server answers at {url}"):
        remote.llmd_features(_batch(1))  # reconnecting finds nobody
    with pytest.raises(PolicyServerError, match=f"no policy server answers at {url}"):
        RemotePolicy(url, "x")

    class Stuck:
        def __getattr__(self, name):
            return getattr(policy, name)

        def llmd_features(self, batch, noise=None):
            time.sleep(2.0)
            return policy.llmd_features(batch, noise)

    with PolicyServer(Stuck(), meta) as server:
        slow = RemotePolicy(server.url, server.token, timeout=0.5)
        with pytest.raises(PolicyServerError, match=r"did not answer llmd_features within 0\.5 s"):
            slow.llmd_features(_batch(1))


def test_an_instruction_conditioned_policy_is_served_with_its_conditioning(tmp_path):
    from vlafail_rl.policies.text import INSTRUCTION_BYTES, Conditioning

    cfg = FlowPolicyConfig(
        obs_dim=4 + INSTRUCTION_BYTES, action_dim=2, width=16, depth=1, heads=2,
        chunk_length=4, executed=2, vocabulary=("cube", "pick", "the"), max_words=5,
    )  # fmt: skip
    torch.manual_seed(0)
    policy = FlowPolicy(cfg, Normalizer.fit(torch.randn(20, 4), torch.randn(20, 2))).eval()
    save_policy(policy, tmp_path / "ckpt")
    local, meta = load_chunked_policy(tmp_path / "ckpt")
    assert local.conditioning == Conditioning(4)
    obs = Conditioning(4).observation(torch.randn(2, 4), "pick the cube")
    b = TensorDict({"observation": obs}, [2])
    with PolicyServer(local, meta) as server:
        remote = RemotePolicy(server.url, server.token)
        # the client's envs append the instruction the server's text encoder reads
        assert remote.conditioning == local.conditioning
        assert torch.equal(remote.llmd_features(b), local.llmd_features(b))
        remote.close()
    with PolicyServer(load_chunked_policy(_plain(tmp_path))[0], meta) as server:
        remote = RemotePolicy(server.url, server.token)
        assert remote.conditioning is None
        assert remote.check_instruction is None  # nothing to check: no text encoder
        # asked anyway (an older client, a hand-made message): a clear refusal, no crash
        reply = remote._exchange(
            {"op": "check_instruction", "id": 0, "text": "pick"}, "a check", returned=("request",)
        )
        assert reply["op"] == "error" and "checks no instruction" in reply["error"]
        remote.close()


def _plain(tmp_path):
    cfg = FlowPolicyConfig(obs_dim=12, action_dim=4, width=16, depth=1, heads=2)
    path = tmp_path / "plain"
    save_policy(FlowPolicy(cfg, Normalizer.fit(torch.randn(8, 12), torch.randn(8, 4))), path)
    return path


def test_a_restarted_server_with_another_checkpoint_is_refused(served, tmp_path):
    policy, meta = served
    with PolicyServer(policy, meta) as server:
        address = write_address(tmp_path / "a", server.url, server.token, "0123456789abcdef")
        with pytest.raises(PolicyServerError, match="written for checkpoint '0123456789abcdef'"):
            load_chunked_policy(address)
        remote = RemotePolicy(server.url, server.token)
        remote.close()
    with PolicyServer(policy, {"fingerprint": "ffffffffffffffff"}) as other:
        remote.url, remote._token = other.url, other.token
        with pytest.raises(PolicyServerError, match="now serves checkpoint 'ffffffffffffffff'"):
            remote.llmd_features(_batch(1))


def test_non_loopback_hosts_need_allow_remote(served):
    policy, meta = served
    with pytest.raises(ValueError, match="not a loopback address: serving a policy beyond"):
        PolicyServer(policy, meta, host="0.0.0.0")
    with pytest.raises(ValueError, match="max_batch must be >= 1"):
        PolicyServer(policy, meta, max_batch=0)


def test_the_wire_format_round_trips_and_refuses_what_it_cannot_read():
    tensors = {
        "f": torch.randn(2, 3),
        "h": torch.randn(4).to(torch.bfloat16),
        "u": torch.randint(0, 255, (2, 2, 3), dtype=torch.uint8),
        "e": torch.empty(0, 5),
        "b": torch.tensor([True, False]),
    }
    back = decode(encode({"op": "x", "t": tensors, "n": None, "s": "é"}))
    for k, v in tensors.items():
        assert back["t"][k].dtype == v.dtype and torch.equal(back["t"][k], v)
    assert back["n"] is None and back["s"] == "é"
    with pytest.raises(WireError, match="unknown dtype 'complex64'"):
        decode(
            encode({"op": "x", "t": {"__tensor__": "complex64", "shape": [1], "data": b"12345678"}})
        )
    with pytest.raises(WireError, match="a shape is a list of ints"):
        decode(encode({"op": "x", "t": {"__tensor__": "uint8", "shape": [-1], "data": b""}}))
    with pytest.raises(WireError, match="a map with an 'op' entry"):
        decode(encode({"no": "op"}))
    with pytest.raises(WireError, match="not a msgpack message"):
        decode(b"\xc1")
    with pytest.raises(TypeError, match=r"cannot send a torch\.complex64 tensor"):
        encode({"op": "x", "t": torch.zeros(2, dtype=torch.complex64)})


def test_serving_a_lerobot_folder_without_lerobot_says_where_to_serve_it(tmp_path, capsys):
    """In the main environment (no lerobot), a LeRobot checkpoint is one line pointing at
    .venv-lerobot."""
    import json

    from vlafail_rl.cli.main import main
    from vlafail_rl.policies.lerobot import write_sidecar

    folder = tmp_path / "smolvla"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"type": "smolvla", "chunk_size": 16}))
    write_sidecar(folder, "push the cube", 8)
    assert main(["serve", "--ckpt", str(folder), "--address", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ".venv-lerobot/bin/vlafail serve" in err[0], err
    assert not (tmp_path / "a").exists()


def test_ctrl_c_stops_vlafail_serve_with_exit_0(served_path, tmp_path):
    import signal
    import subprocess
    import sys

    address = tmp_path / "addr"
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "vlafail_rl.cli.main", "serve", "--ckpt", str(served_path)),
            *("--address", str(address), "--port", "0"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 60
    while not (address / "config.json").is_file() and time.time() < deadline:
        time.sleep(0.1)
    remote, _ = load_chunked_policy(address)
    assert torch.equal(
        remote.llmd_features(_batch(1)),
        load_chunked_policy(served_path)[0].llmd_features(_batch(1)),
    )
    remote.close()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "vlafail serve: stopped" in out and "Traceback" not in err
