"""The policy server's messages: msgpack maps with tensors as typed byte strings.

One message is one websocket binary frame holding a msgpack map with an ``"op"`` entry. A
tensor travels as ``{"__tensor__": dtype, "shape": [...], "data": bytes}`` (C order,
little-endian); decoding checks the dtype against a fixed list and the byte count against
the shape, and never runs code from the message (no pickle).

The exchange (protocol :data:`PROTOCOL`):

- client: ``{"op": "hello", "protocol": 1, "token": ..., "client": "vlafail-rl X"}``;
- server: ``{"op": "welcome", "protocol": 1, "server": ..., "spec": {...}, "meta": {...}}``,
  or ``{"op": "error", "kind": "auth" | "version" | "request", "error": ...}`` and closes;
- client: ``{"op": "call", "id": n, "method": ..., "batch": {key: tensor}, "args": {...}}``;
- server: ``{"op": "result", "id": n, "values": [tensor, ...]}`` or an error with that ``id``.
"""

from __future__ import annotations

import sys
from typing import Any

import torch

__all__ = ["PROTOCOL", "WireError", "decode", "encode"]

PROTOCOL = 1
"""Bumped whenever a message changes meaning; client and server must agree exactly."""

_DTYPES = {
    "float32": torch.float32,
    "float64": torch.float64,
    "float16": torch.float16,
    "bfloat16": torch.bfloat16,
    "int64": torch.int64,
    "int32": torch.int32,
    "uint8": torch.uint8,
    "bool": torch.bool,
}
_NAMES = {v: k for k, v in _DTYPES.items()}
_TAG = "__tensor__"


class WireError(ValueError):
    """A message that is not one of the policy server's (bad bytes, dtype or shape)."""


def _default(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        if t.dtype not in _NAMES:
            raise TypeError(f"cannot send a {t.dtype} tensor; send one of {sorted(_DTYPES)}")
        raw = t.reshape(-1).view(torch.uint8) if t.numel() else t.new_empty(0, dtype=torch.uint8)
        if sys.byteorder != "little":  # pragma: no cover - every supported machine is LE
            raise RuntimeError("the policy server's wire format is little-endian only")
        return {_TAG: _NAMES[t.dtype], "shape": list(t.shape), "data": raw.numpy().tobytes()}
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _tensor(doc: dict) -> torch.Tensor:
    dtype, shape, data = doc.get(_TAG), doc.get("shape"), doc.get("data")
    if dtype not in _DTYPES:
        raise WireError(f"a tensor of unknown dtype {dtype!r}; known: {sorted(_DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise WireError(f"a tensor with shape {shape!r}; a shape is a list of ints >= 0")
    if not isinstance(data, bytes):
        raise WireError("a tensor without its bytes")
    dt = _DTYPES[dtype]
    n = 1
    for s in shape:
        n *= s
    need = n * torch.empty(0, dtype=dt).element_size()
    if len(data) != need:
        raise WireError(f"a {dtype} tensor of shape {shape} needs {need} bytes, got {len(data)}")
    if n == 0:
        return torch.empty(shape, dtype=dt)
    return torch.frombuffer(bytearray(data), dtype=dt).reshape(shape)


def _hook(doc: dict) -> Any:
    return _tensor(doc) if _TAG in doc else doc


def encode(message: dict[str, Any]) -> bytes:
    """One message as msgpack bytes (tensors included)."""
    import msgpack

    return msgpack.packb(message, default=_default, use_bin_type=True)


def decode(data: bytes | str) -> dict[str, Any]:
    """A message from msgpack bytes.

    Raises:
        WireError: for text frames, bytes that are not msgpack, a message that is not a map
            with an ``"op"``, or a malformed tensor.
    """
    import msgpack

    if not isinstance(data, bytes | bytearray):
        raise WireError("a text frame; the policy server speaks msgpack in binary frames")
    try:
        message = msgpack.unpackb(data, object_hook=_hook, raw=False, strict_map_key=True)
    except WireError:
        raise
    except Exception as err:
        raise WireError(f"not a msgpack message ({type(err).__name__}: {err})") from None
    if not isinstance(message, dict) or not isinstance(message.get("op"), str):
        raise WireError("a message must be a map with an 'op' entry")
    return message
