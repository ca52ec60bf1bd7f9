"""Reading TensorDict memory-mapped folders as untrusted files: no pickle, never writable.

TensorDict's own ``load_memmap`` unpickles non-tensor fields (running whatever code a crafted
file holds) and maps the data files writable (a truncated file is silently zero-extended back
to its size on disk). :func:`load_memmap_readonly` reads the same layout (``meta.json`` plus
one ``<key>.memmap`` file per tensor) itself:

- only plain tensor leaves of known dtypes are read; a pickled or otherwise non-tensor entry
  is an error naming it, and nothing of it is loaded;
- each file's size must equal what its recorded shape and dtype need, so a truncated or padded
  file is an error naming the file;
- data are mapped copy-on-write (``torch.from_file(..., shared=False)``): memory stays lazy,
  and nothing a reader does reaches the file.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path

import torch
from tensordict import TensorDict

from vlafail_rl._io import read_json

__all__ = ["load_memmap_readonly"]

_DTYPES = {
    f"torch.{name}": getattr(torch, name)
    for name in (
        "float16",
        "bfloat16",
        "float32",
        "float64",
        "uint8",
        "int8",
        "int16",
        "int32",
        "int64",
        "bool",
    )
}
_LAYOUT_KEYS = {"shape", "device", "_type", "_format_version", "_class"}


def _leaf(folder: Path, key: str, entry: object) -> torch.Tensor:
    meta = folder / "meta.json"
    if not isinstance(entry, dict) or "dtype" not in entry or "shape" not in entry:
        kind = entry.get("type") if isinstance(entry, dict) else type(entry).__name__
        raise ValueError(
            f"{meta}: entry {key!r} is not a tensor (it is {kind!r}); datasets hold tensors "
            "only, and pickled or other non-tensor fields are refused"
        )
    if entry.get("is_nested"):
        raise ValueError(f"{meta}: entry {key!r} is a nested tensor; expected a plain tensor")
    dtype = _DTYPES.get(entry["dtype"])
    shape = entry["shape"]
    if dtype is None:
        raise ValueError(f"{meta}: entry {key!r} has unsupported dtype {entry['dtype']!r}")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise ValueError(f"{meta}: entry {key!r} has an invalid shape {shape!r}")
    path = folder / f"{key}.memmap"
    if not path.is_file():
        raise ValueError(f"{path} is missing (listed in {meta})")
    numel = math.prod(shape)
    expected = numel * torch.empty((), dtype=dtype).element_size()
    size = path.stat().st_size
    if size != expected:
        raise ValueError(
            f"{path} holds {size} bytes, but its shape {shape} and dtype {entry['dtype']} in "
            f"{meta} need {expected}: the file is truncated or does not belong to this dataset"
        )
    if numel == 0:
        return torch.empty(shape, dtype=dtype)
    return torch.from_file(str(path), shared=False, size=numel, dtype=dtype).view(shape)


def load_memmap_readonly(folder: str | Path, keys: Iterable[str] | None = None) -> TensorDict:
    """Loads a flat TensorDict memmap folder without unpickling and without write access.

    Args:
        folder: a folder written by ``TensorDict.memmap`` whose leaves are plain tensors.
        keys: if given, the entries that must be present (others are refused).

    Raises:
        FileNotFoundError: without ``meta.json``.
        ValueError: naming the file, for a non-tensor (e.g. pickled) entry, a nested
            TensorDict, an unexpected or missing key, or a data file whose size does not
            match its recorded shape.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp()) / "data"
        >>> _ = TensorDict({"x": torch.arange(6.0).view(3, 2)}, batch_size=[3]).memmap(d)
        >>> td = load_memmap_readonly(d, keys=["x"])
        >>> td["x"].sum().item(), td.batch_size
        (15.0, torch.Size([3]))
    """
    folder = Path(folder)
    meta_path = folder / "meta.json"
    meta = read_json(meta_path, "TensorDict metadata")
    entries = {k: v for k, v in meta.items() if k not in _LAYOUT_KEYS}
    tensors = {key: _leaf(folder, key, entry) for key, entry in entries.items()}
    if keys is not None:
        want = set(keys)
        missing, extra = sorted(want - set(entries)), sorted(set(entries) - want)
        if missing or extra:
            raise ValueError(
                f"{meta_path}: expected the entries {sorted(want)}; missing {missing}, "
                f"unexpected {extra}"
            )
    batch = meta.get("shape")
    if not isinstance(batch, list) or not all(isinstance(s, int) and s >= 0 for s in batch):
        raise ValueError(f"{meta_path}: invalid batch shape {batch!r}")
    for key, t in tensors.items():
        if list(t.shape[: len(batch)]) != batch:
            raise ValueError(
                f"{meta_path}: entry {key!r} has shape {list(t.shape)}, which does not start "
                f"with the batch shape {batch}"
            )
    return TensorDict(tensors, batch_size=batch)
