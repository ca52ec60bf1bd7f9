"""A served policy as a :class:`~vlafail_rl.policies.ChunkedPolicy`: :class:`RemotePolicy`.

The client of :class:`~vlafail_rl.policies.server.PolicyServer`. It carries the prior noise
(the server's ``a0*``, sent at the handshake) and draws random noise on the client side, so a
collection's randomness lives where its seeds do; the server only evaluates. Collection workers
each open their own connection (a pickled ``RemotePolicy`` reconnects on its first call).

Errors name the server: one that is not reachable, closes mid-call, is slower than
``timeout``, speaks another protocol version or refuses the token raises
:class:`PolicyServerError` with the URL and what to do.
"""

from __future__ import annotations

import inspect
import itertools
import logging
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from vlafail_rl import __version__
from vlafail_rl.policies.interface import OPTIONAL_CAPABILITIES
from vlafail_rl.policies.text import Conditioning
from vlafail_rl.policies.wire import PROTOCOL, WireError, decode, encode

__all__ = ["PolicyServerError", "RemotePolicy", "load_remote"]

logger = logging.getLogger(__name__)


class PolicyServerError(RuntimeError):
    """The policy server is unreachable, slow, gone, or refused the client."""


class RemotePolicy:
    """The policy served at ``url``, through the ``ChunkedPolicy`` protocol.

    Args:
        url: ``ws://host:port`` of a ``vlafail serve``.
        token: the server's shared token.
        timeout: seconds one call (or the connection) may take before it is an error.

    Raises:
        PolicyServerError: naming the URL, when the server cannot be reached or refuses.
    """

    def __init__(self, url: str, token: str, timeout: float = 60.0) -> None:
        if not isinstance(url, str) or not url.startswith(("ws://", "wss://")):
            raise ValueError(f"a policy server URL starts with ws:// or wss://, got {url!r}")
        self.url, self._token, self.timeout = url, token, float(timeout)
        self._conn: Any = None
        self._ids = itertools.count()
        welcome = self._connect()
        spec = welcome["spec"]
        self.server = str(welcome.get("server", "?"))
        self.meta: dict[str, Any] = dict(welcome.get("meta", {}))
        self.chunk_length = int(spec["chunk_length"])
        self.executed = int(spec["executed"])
        self.action_dim = int(spec["action_dim"])
        self.feature_dim = int(spec["feature_dim"])
        self.noise_shape = tuple(int(s) for s in spec["noise_shape"])
        self.in_keys = tuple(spec["in_keys"])
        self.prior_noise = spec["prior_noise"]
        self.noise_seed = spec["noise_seed"]
        self.capabilities = tuple(spec["capabilities"])
        for extra in ("image_size", "obs_dim"):
            if extra in spec:
                setattr(self, extra, int(spec[extra]))
        if isinstance(spec.get("obs_mode"), str):  # the env observations it was trained on
            self.obs_mode = spec["obs_mode"]
        # an instruction-conditioned policy's observation layout (the collection's envs then
        # append the instruction); its text encoder stays on the server, which answers
        # check_instruction (a collection asks before it starts workers)
        self.conditioning: Conditioning | None = None
        if spec.get("conditioning") is not None:
            self.conditioning = Conditioning(**spec["conditioning"])
        if not spec.get("checks_instructions"):
            self.check_instruction = None  # type: ignore[assignment]
        for name in OPTIONAL_CAPABILITIES:
            if name not in self.capabilities:
                setattr(self, name, None)  # has_capability(self, name) is then False

    # -- the connection --------------------------------------------------------------------
    def _connect(self) -> dict[str, Any]:
        from websockets.exceptions import InvalidHandshake, InvalidURI
        from websockets.sync.client import connect

        options: dict[str, Any] = {}
        if "legacy" in inspect.signature(connect).parameters:  # websockets >= 17: one plain
            options["legacy"] = True  # connection, not the reconnecting iterator
        try:
            self._conn = connect(
                self.url,
                compression=None,
                max_size=256 * 2**20,
                open_timeout=self.timeout,
                proxy=None,
                user_agent_header=f"vlafail-rl/{__version__}",
                **options,
            )
        except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as err:
            raise PolicyServerError(
                f"no policy server answers at {self.url} ({type(err).__name__}: {err}); start "
                "one with `vlafail serve --ckpt ...` (in the policy's own environment)"
            ) from None
        hello = {"op": "hello", "protocol": PROTOCOL, "token": self._token}
        hello["client"] = f"vlafail-rl {__version__}"
        reply = self._exchange(hello, "the handshake")
        if reply.get("op") != "welcome":
            raise PolicyServerError(f"the policy server at {self.url} sent {reply.get('op')!r}")
        return reply

    def _exchange(
        self, message: dict[str, Any], what: str, returned: tuple[str, ...] = ()
    ) -> dict[str, Any]:
        """The server's reply to ``message``; an error reply raises PolicyServerError,
        except one of a kind in ``returned``, which is returned."""
        from websockets.exceptions import ConnectionClosed

        try:
            self._conn.send(encode(message))
            reply = decode(self._conn.recv(timeout=self.timeout))
        except TimeoutError:
            self.close()
            raise PolicyServerError(
                f"the policy server at {self.url} did not answer {what} within "
                f"{self.timeout:g} s (a slow policy: raise the timeout)"
            ) from None
        except ConnectionClosed as err:
            self._conn = None
            reason = f" ({err.rcvd.reason})" if getattr(err, "rcvd", None) else ""
            raise PolicyServerError(
                f"the policy server at {self.url} closed the connection during {what}{reason}; "
                "once it is back, run the same command again (finished episodes are kept)"
            ) from None
        except WireError as err:
            raise PolicyServerError(f"the policy server at {self.url} sent {err}") from None
        if reply.get("op") == "error" and reply.get("kind") not in returned:
            kind = reply.get("kind")
            error = reply.get("error")
            if kind in ("auth", "version"):
                self.close()
            raise PolicyServerError(f"the policy server at {self.url} refused {what}: {error}")
        return reply

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            finally:
                self._conn = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_conn"], state["_ids"] = None, None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._ids = itertools.count()

    def _reconnect(self) -> None:
        """Connects again if unpickled in a worker or closed by an error, refusing a server
        that now serves another checkpoint."""
        if self._conn is not None:
            return
        welcome = self._connect()
        if welcome.get("meta", {}).get("fingerprint") != self.meta.get("fingerprint"):
            self.close()
            raise PolicyServerError(
                f"the policy server at {self.url} now serves checkpoint "
                f"{welcome.get('meta', {}).get('fingerprint')!r}, not "
                f"{self.meta.get('fingerprint')!r} it served before"
            )

    def _call(self, method: str, batch: TensorDictBase, **args: Any) -> list[torch.Tensor]:
        self._reconnect()
        entries = {k: batch.get(k) for k in self.in_keys}
        message = {"op": "call", "id": next(self._ids), "method": method}
        message.update(batch=entries, args=args)
        return self._exchange(message, method)["values"]

    def check_instruction(self, text: str) -> None:
        """Raises ValueError (one line, the server's text encoder's reason) if the served
        policy cannot take ``text``. Present only where the server checks instructions."""
        self._reconnect()
        message = {"op": "check_instruction", "id": next(self._ids), "text": text}
        reply = self._exchange(message, "the instruction check", returned=("instruction",))
        if reply.get("op") == "error":
            raise ValueError(f"{reply.get('error')} (the policy served at {self.url})")

    # -- the protocol ----------------------------------------------------------------------
    def _rows(self, batch: TensorDictBase) -> int:
        return int(batch.batch_size[0])

    def predict_action_chunk(
        self, batch: TensorDictBase, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        if noise is None:  # drawn here, where the caller's seeds are
            noise = torch.randn(self._rows(batch), *self.noise_shape)
        return self._call("predict_action_chunk", batch, noise=noise)[0]

    def llmd_features(
        self, batch: TensorDictBase, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self._call("llmd_features", batch, noise=noise)[0]

    def predict_with_features(
        self, batch: TensorDictBase, noise: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        chunk, features = self._call("predict_with_features", batch, noise=noise)
        return chunk, features

    def sample_chunks(
        self, batch: TensorDictBase, n: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """The served policy's own sampler, seeded by one draw from ``generator``."""
        seed = int(torch.randint(0, 2**62, (1,), generator=generator).item())
        return self._call("sample_chunks", batch, n=int(n), seed=seed)[0]

    def flow_loss(
        self, batch: TensorDictBase, chunks: torch.Tensor, t: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        return self._call("flow_loss", batch, chunks=chunks, t=t, noise=noise)[0]

    def __repr__(self) -> str:
        return f"RemotePolicy({self.url!r}, {self.meta.get('fingerprint')!r})"


def load_remote(path: Path, device: str = "cpu") -> tuple[RemotePolicy, dict[str, Any]]:
    """The loader of format ``vlafail-remote`` (an address folder, see
    :func:`vlafail_rl.policies.server.write_address`): connects and returns the server's
    meta, whose fingerprint is the served checkpoint's.

    Raises:
        ValueError: naming the file, for an address folder without URL or token.
        PolicyServerError: when the server does not answer, refuses, or serves another
            checkpoint than the folder names.
    """
    import os

    from vlafail_rl._io import read_json

    doc = read_json(path / "config.json", "policy server address")
    url = doc.get("url")
    token = os.environ.get("VLAFAIL_POLICY_TOKEN")
    if token is None:
        token_path = path / str(doc.get("token_file", "token"))
        if not token_path.is_file():
            raise ValueError(
                f"{path / 'config.json'} names no readable token file ({token_path}); set "
                "VLAFAIL_POLICY_TOKEN or write the server's token there"
            )
        token = token_path.read_text().strip()
    if not isinstance(url, str):
        raise ValueError(f"{path / 'config.json'} has no 'url' of a policy server")
    policy = RemotePolicy(url, token, timeout=float(doc.get("timeout", 60.0)))
    fingerprint = policy.meta.get("fingerprint")
    if doc.get("fingerprint") and doc["fingerprint"] != fingerprint:
        policy.close()
        raise PolicyServerError(
            f"{path / 'config.json'} was written for checkpoint {doc['fingerprint']!r}, but the "
            f"server at {url} serves {fingerprint!r}"
        )
    return policy, dict(policy.meta)
