"""``vlafail serve``: a policy checkpoint behind a websocket, for tools in another process."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

logger = logging.getLogger(__name__)


@dataclass
class Serve:
    """Serve a policy to collection, calibration, the LLMD fit and replay in another process
    or environment (a LeRobot VLA from .venv-lerobot, say): clients load the address folder
    it writes as a checkpoint (--ckpt ADDRESS)."""

    ckpt: Path
    """The checkpoint: any registered format, or a LeRobot pi0 / pi05 / SmolVLA folder."""
    address: Path | None = None
    """The address folder clients load as their --ckpt (default: runs/served/<ckpt name>)."""
    host: str = "127.0.0.1"
    """The address to listen on (loopback; any other needs --allow-remote)."""
    port: int = 8765
    """The port (0: a free one, written to the address folder)."""
    allow_remote: bool = False
    """Listen on a non-loopback address (every client then needs the token)."""
    token_file: Path | None = None
    """A file holding the shared token (default: $VLAFAIL_POLICY_TOKEN, else a random one)."""
    max_batch: int = 32
    """The most rows one policy call batches across clients (1: every query alone, exactly as
    in-process)."""
    device: str = "cpu"
    """Where the policy runs (cpu, cuda)."""
    threads: int = 0
    """torch's CPU threads for the policy (0: torch's default, all cores). On a machine whose
    cores the collection also uses, fewer threads avoid the two spinning against each other
    (python -m benchmarks.bench_server measures both)."""

    def __post_init__(self) -> None:
        if not 0 <= self.port < 65536:
            raise ValueError(f"--port must be in [0, 65535], got {self.port}")
        if self.max_batch < 1:
            raise ValueError(f"--max-batch must be >= 1, got {self.max_batch}")
        if self.threads < 0:
            raise ValueError(f"--threads must be >= 0, got {self.threads}")


def main(cmd: Serve) -> None:
    import torch

    from vlafail_rl.policies import load_chunked_policy
    from vlafail_rl.policies.server import PolicyServer, write_address

    if cmd.threads:
        torch.set_num_threads(cmd.threads)
    token = os.environ.get("VLAFAIL_POLICY_TOKEN")
    if cmd.token_file is not None:
        if not cmd.token_file.is_file():
            raise FileNotFoundError(f"--token-file {cmd.token_file} does not exist")
        token = cmd.token_file.read_text().strip()
        if not token:
            raise ValueError(f"--token-file {cmd.token_file} is empty")
    policy, meta = load_chunked_policy(cmd.ckpt, cmd.device)
    server = PolicyServer(
        policy,
        meta,
        cmd.host,
        cmd.port,
        token,
        allow_remote=cmd.allow_remote,
        max_batch=cmd.max_batch,
    )
    address = cmd.address or Path("runs") / "served" / cmd.ckpt.name
    try:
        server.start()
    except OSError as err:
        raise OSError(f"cannot listen on {cmd.host}:{cmd.port}: {err.strerror or err}") from None
    try:
        write_address(address, server.url, server.token, meta["fingerprint"])
        print(
            f"Serving {cmd.ckpt} (fingerprint {meta['fingerprint']}) on {server.url}\n"
            f"Clients: --ckpt {address}   (Ctrl-C stops the server)",
            flush=True,
        )
        server.wait()
    except KeyboardInterrupt:  # how a server is meant to stop: not an interrupted job
        print("vlafail serve: stopped", flush=True)
    finally:
        server.stop()
