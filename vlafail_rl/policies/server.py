"""A policy server: any :class:`~vlafail_rl.policies.ChunkedPolicy` behind a websocket.

A LeRobot VLA needs Python >= 3.12 and numpy >= 2, the simulator's motion planner numpy < 2,
so the two cannot share one environment (an openpi policy never can). The policy then runs in
its own process and environment (``vlafail serve``), and collection, calibration, the LLMD fit
and replay reach it through :class:`~vlafail_rl.policies.remote.RemotePolicy`, which is a
``ChunkedPolicy`` like any other.

- Transport: websockets (binary frames), messages in msgpack (:mod:`vlafail_rl.policies.wire`).
- Access: loopback by default (another address needs ``allow_remote=True``); a shared token,
  compared in constant time; a protocol version checked at the handshake.
- Batching: one thread runs the policy; requests of several clients (the workers of one
  collection) that arrive together for the same method are concatenated into one batch of at
  most ``max_batch`` rows. Rows batched together can differ from a one-row query in the last
  bits of a float (matrix products block differently by batch size): ``max_batch=1`` gives
  every query exactly what an in-process call on that query gives.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import logging
import os
import queue
import secrets
import socket
import threading
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from vlafail_rl import __version__
from vlafail_rl.policies.interface import OPTIONAL_CAPABILITIES, ChunkedPolicy, has_capability
from vlafail_rl.policies.wire import PROTOCOL, WireError, decode, encode

__all__ = [
    "REMOTE_FORMAT",
    "PolicyServer",
    "policy_spec",
    "write_address",
]

logger = logging.getLogger(__name__)

REMOTE_FORMAT = "vlafail-remote"
"""The checkpoint format of an address folder: ``config.json`` names a server's URL."""

MAX_MESSAGE_BYTES = 256 * 2**20


def policy_spec(policy: ChunkedPolicy) -> dict[str, Any]:
    """What a client needs to stand in for ``policy``: its shape, noise and capabilities."""
    spec: dict[str, Any] = {
        "chunk_length": int(policy.chunk_length),
        "executed": int(policy.executed),
        "action_dim": int(policy.action_dim),
        "feature_dim": int(policy.feature_dim),
        "noise_shape": [int(s) for s in policy.noise_shape],
        "in_keys": list(policy.in_keys),
        "prior_noise": policy.prior_noise.detach().float().cpu(),
        "noise_seed": None if policy.noise_seed is None else int(policy.noise_seed),
        "capabilities": [c for c in OPTIONAL_CAPABILITIES if has_capability(policy, c)],
    }
    for extra in ("image_size", "obs_dim"):
        value = getattr(policy, extra, None)
        if isinstance(value, int) and not isinstance(value, bool):
            spec[extra] = value
    if isinstance(getattr(policy, "obs_mode", None), str):  # e.g. "rgb+state"
        spec["obs_mode"] = policy.obs_mode
    from vlafail_rl.policies.interface import conditioning_of

    cond = conditioning_of(policy)
    if cond is not None:  # an instruction-conditioned policy: the client's envs carry it
        spec["conditioning"] = asdict(cond)
        # its text encoder stays here: a client asks (op "check_instruction") before it
        # starts workers whether the encoder takes an instruction
        spec["checks_instructions"] = callable(getattr(policy, "check_instruction", None))
    return spec


@dataclass
class _Request:
    method: str
    batch: dict[str, torch.Tensor]
    args: dict[str, Any]
    rows: int
    future: Future = field(default_factory=Future)

    def key(self) -> tuple:
        """Requests with equal keys can share one batch."""
        shapes = tuple((k, tuple(v.shape[1:]), v.dtype) for k, v in sorted(self.batch.items()))
        args = tuple(
            (k, None if v is None else (tuple(v.shape[1:]), v.dtype))
            for k, v in sorted(self.args.items())
        )
        return (self.method, shapes, args)


class PolicyServer:
    """Serves ``policy`` on ``ws://host:port`` (port 0: a free one; see :attr:`url`).

    Args:
        policy: the policy, loaded in this process.
        meta: its loader's meta; ``meta["fingerprint"]`` is sent to clients, so statistics and
            thresholds bound to the checkpoint are bound to its server too.
        host: the address to listen on; loopback unless ``allow_remote``.
        token: the shared secret clients must present (None: a random one, see :attr:`token`).
        max_batch: the most rows one policy call batches across clients (1: no batching).

    Raises:
        ValueError: for a non-loopback host without ``allow_remote``, or ``max_batch < 1``.
    """

    def __init__(
        self,
        policy: ChunkedPolicy,
        meta: dict[str, Any],
        host: str = "127.0.0.1",
        port: int = 0,
        token: str | None = None,
        *,
        allow_remote: bool = False,
        max_batch: int = 32,
    ) -> None:
        if not _is_loopback(host) and not allow_remote:
            raise ValueError(
                f"--host {host!r} is not a loopback address: serving a policy beyond this "
                "machine needs --allow-remote (and a token only the clients know)"
            )
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if not meta.get("fingerprint"):
            raise ValueError("the served policy's meta needs a 'fingerprint'")
        self.policy = policy
        self.meta = {k: v for k, v in meta.items() if isinstance(v, str | int | float | bool)}
        self.token = token or secrets.token_urlsafe(24)
        self.max_batch = int(max_batch)
        self._spec = policy_spec(policy)
        self._queue: queue.Queue[_Request | None] = queue.Queue()
        self._host, self._port = host, int(port)
        self._server: Any = None
        self._worker: threading.Thread | None = None
        self.calls = 0
        self.batches = 0

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> PolicyServer:
        """Binds and starts serving in background threads; returns ``self``."""
        from websockets.sync.server import serve

        self._worker = threading.Thread(target=self._run_policy, name="policy", daemon=True)
        self._worker.start()
        self._server = serve(
            self._handle,
            self._host,
            self._port,
            compression=None,
            max_size=MAX_MESSAGE_BYTES,
            server_header=f"vlafail-rl/{__version__}",
            logger=logging.getLogger("websockets.vlafail"),
        )
        threading.Thread(target=self._server.serve_forever, name="serve", daemon=True).start()
        logger.info("serving %s on %s", self.meta["fingerprint"], self.url)
        return self

    @property
    def url(self) -> str:
        if self._server is None:
            raise RuntimeError("the server is not started")
        host, port = self._server.socket.getsockname()[:2]
        return f"ws://{_url_host(host)}:{port}"

    def stop(self) -> None:
        """Closes every connection and stops the policy thread."""
        if self._server is not None:
            self._server.shutdown()
            self._server = None
        self._queue.put(None)
        if self._worker is not None:
            self._worker.join(timeout=10)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def wait(self) -> None:
        """Blocks until the server stops (or the process is interrupted)."""
        while self._worker is not None and self._worker.is_alive():
            self._worker.join(timeout=0.5)

    # -- connections -----------------------------------------------------------------------
    def _handle(self, conn: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        peer = getattr(conn, "remote_address", "?")
        try:
            if not self._handshake(conn):
                return
            for frame in conn:
                reply = self._answer(frame)
                conn.send(encode(reply))
        except ConnectionClosed:
            pass
        except Exception:  # a bug here must not take the server down with it
            logger.exception("the connection from %s failed", peer)

    def _handshake(self, conn: Any) -> bool:
        try:
            hello = decode(conn.recv(timeout=30))
        except TimeoutError:
            conn.close(1008, "no hello within 30 s")
            return False
        except WireError as err:
            return _refuse(conn, "request", f"a malformed hello: {err}")
        if hello.get("op") != "hello":
            return _refuse(conn, "request", f"expected a hello, got op {hello.get('op')!r}")
        if hello.get("protocol") != PROTOCOL:
            return _refuse(
                conn,
                "version",
                f"the policy server speaks protocol {PROTOCOL} (vlafail-rl {__version__}), "
                f"the client {hello.get('protocol')!r} ({hello.get('client', '?')}): use the same "
                "vlafail-rl on both sides",
            )
        token = hello.get("token")
        if not isinstance(token, str) or not hmac.compare_digest(token, self.token):
            logger.warning("refused a client with a wrong token")
            return _refuse(conn, "auth", "wrong token for this policy server")
        conn.send(
            encode(
                {
                    "op": "welcome",
                    "protocol": PROTOCOL,
                    "server": f"vlafail-rl {__version__}",
                    "spec": self._spec,
                    "meta": self.meta,
                }
            )
        )
        return True

    def _answer(self, frame: Any) -> dict[str, Any]:
        try:
            message = decode(frame)
        except WireError as err:
            return {"op": "error", "kind": "request", "id": None, "error": str(err)}
        rid = message.get("id")
        if message.get("op") == "check_instruction":
            return self._check_instruction(rid, message.get("text"))
        try:
            request = self._request(message)
        except WireError as err:
            return {"op": "error", "kind": "request", "id": rid, "error": str(err)}
        self._queue.put(request)
        try:
            values = request.future.result()
        except Exception as err:
            return {
                "op": "error",
                "kind": "policy",
                "id": rid,
                "error": f"{type(err).__name__}: {err}",
            }
        return {"op": "result", "id": rid, "values": list(values)}

    def _check_instruction(self, rid: Any, text: Any) -> dict[str, Any]:
        """Whether the policy's text encoder takes ``text`` (a pure check: it runs here, in
        the connection's thread, not in the policy's queue)."""
        check = getattr(self.policy, "check_instruction", None)
        if not self._spec.get("checks_instructions") or check is None:
            error = "this policy checks no instruction (it reads none, or has no check)"
            return {"op": "error", "kind": "request", "id": rid, "error": error}
        if not isinstance(text, str):
            error = f"check_instruction needs a 'text' string, got {type(text).__name__}"
            return {"op": "error", "kind": "request", "id": rid, "error": error}
        try:
            check(text)
        except ValueError as err:
            return {"op": "error", "kind": "instruction", "id": rid, "error": str(err)}
        return {"op": "result", "id": rid, "values": []}

    def _request(self, message: dict[str, Any]) -> _Request:
        if message.get("op") != "call":
            raise WireError(f"expected a call, got op {message.get('op')!r}")
        method = message.get("method")
        allowed = ["predict_action_chunk", "llmd_features", *self._spec["capabilities"]]
        if method not in allowed:
            raise WireError(f"unknown method {method!r}; this policy serves {allowed}")
        batch, args = message.get("batch"), message.get("args", {})
        if not isinstance(batch, dict) or not isinstance(args, dict):
            raise WireError("a call needs a 'batch' map and an 'args' map")
        missing = [k for k in self._spec["in_keys"] if not isinstance(batch.get(k), torch.Tensor)]
        if missing:
            raise WireError(f"the batch lacks {missing}; the policy reads {self._spec['in_keys']}")
        rows = {int(v.shape[0]) if v.ndim else -1 for v in batch.values()}
        if len(rows) != 1 or -1 in rows:
            raise WireError(f"the batch's entries disagree on their first dimension: {rows}")
        batch = {k: batch[k] for k in self._spec["in_keys"]}
        return _Request(method, batch, args, rows.pop())

    # -- the policy thread -----------------------------------------------------------------
    def _run_policy(self) -> None:
        torch.set_grad_enabled(False)
        while True:
            first = self._queue.get()
            if first is None:
                return
            group, rest = [first], []
            batchable = first.method != "sample_chunks"
            while batchable and sum(r.rows for r in group) < self.max_batch:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    rest.append(nxt)
                    break
                if nxt.key() == first.key() and sum(r.rows for r in group) + nxt.rows <= (
                    self.max_batch
                ):
                    group.append(nxt)
                else:
                    rest.append(nxt)
            for r in rest:  # back in line, in order, for the next round
                self._queue.put(r)
            self._run_group(group)

    def _run_group(self, group: list[_Request]) -> None:
        first = group[0]
        try:
            if len(group) == 1:
                values = self._call(first.method, first.batch, first.args)
                first.future.set_result(values)
                self.calls, self.batches = self.calls + 1, self.batches + 1
                return
            batch = {k: torch.cat([r.batch[k] for r in group]) for k in first.batch}
            args = {
                k: None if v is None else torch.cat([r.args[k] for r in group])
                for k, v in first.args.items()
            }
            values = self._call(first.method, batch, args)
            offset = 0
            for r in group:
                r.future.set_result([v[offset : offset + r.rows] for v in values])
                offset += r.rows
            self.calls, self.batches = self.calls + len(group), self.batches + 1
        except Exception as err:
            for r in group:
                if not r.future.done():
                    r.future.set_exception(err)

    def _call(
        self, method: str, batch: dict[str, torch.Tensor], args: dict[str, Any]
    ) -> list[torch.Tensor]:
        td = TensorDict(batch, batch_size=[next(iter(batch.values())).shape[0]])
        p = self.policy
        if method == "predict_action_chunk":
            return [p.predict_action_chunk(td, args.get("noise"))]
        if method == "llmd_features":
            return [p.llmd_features(td, args.get("noise"))]
        if method == "predict_with_features":
            return list(p.predict_with_features(td, args.get("noise")))
        if method == "flow_loss":
            return [p.flow_loss(td, args["chunks"], args["t"], args["noise"])]
        seed = args.get("seed")
        if not isinstance(seed, int) or not isinstance(args.get("n"), int):
            raise WireError("sample_chunks needs int 'n' and 'seed' arguments")
        gen = torch.Generator().manual_seed(seed)
        return [p.sample_chunks(td, args["n"], gen)]


def _refuse(conn: Any, kind: str, error: str) -> bool:
    conn.send(encode({"op": "error", "kind": kind, "id": None, "error": error}))
    conn.close(1008, kind)
    return False


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:
            return all(
                ipaddress.ip_address(a[4][0]).is_loopback for a in socket.getaddrinfo(host, 0)
            )
        except OSError:
            return False


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def write_address(folder: str | Path, url: str, token: str, fingerprint: str) -> Path:
    """Writes an address folder: a "checkpoint" of format ``vlafail-remote`` that every
    file-based tool (``vlafail collect --ckpt``, ``fit-llmd``, the pipeline's
    ``--ckpt-root``) loads as a :class:`~vlafail_rl.policies.remote.RemotePolicy`.

    The token goes to ``token`` beside ``config.json``, readable by the user alone.
    """
    from vlafail_rl._io import atomic_write

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    token_path = folder / "token"
    fd = os.open(token_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(token)
    doc = {"format": REMOTE_FORMAT, "url": url, "token_file": "token", "fingerprint": fingerprint}
    atomic_write(folder / "config.json", lambda tmp: tmp.write_text(json.dumps(doc, indent=2)))
    return folder
