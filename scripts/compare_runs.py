"""Compare two pipeline run folders file by file: did a rerun (or a refactor) reproduce them?

    python scripts/compare_runs.py runs/pipeline/quick /tmp/quick-rerun

Every file of either folder is compared, except W&B's own folders, lock files and the
trainer's logs. Binary files (episodes, checkpoints, statistics, datasets, figures) must be
equal byte for byte, but for safetensors files, whose tensors and metadata are compared (the
order of a header's entries may differ between two writes of the same data). JSON files are
compared value by value, leaving out what records the run rather than its results: stage and
training times, cache keys and the inputs hashed into them (``--strict`` compares those too).
Text files (the report) are compared line by line after the two folders' paths are replaced
by a placeholder, leaving out lines and sections that report times (the report's stage wall
times, queries per second).
Prints a table per kind of file and every difference; exits 1 if any.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

SKIP_PARTS = {"wandb", "logs", "__pycache__"}
"""Folders whose files record the run, not its results."""
SKIP_NAMES = {".vlafail.lock", "wandb_group.txt", "wandb_sync.txt"}
RUN_KEYS = {
    "seconds",
    "train_seconds",
    "encoder_seconds",
    "wall_s",
    "elapsed",
    "started",
    "finished",
    "date",
    "timestamp",
}
"""JSON keys that record when or how long (left out unless ``--strict``)."""
CACHE_KEYS = {"key", "inputs", "preexisting", "files", "output_files", "outputs"}
"""A stage record's bookkeeping: its cache key, the inputs hashed into it, and the list and
digests of its output files (which are compared themselves); left out unless ``--strict``."""
TIMING_LINE = re.compile(r"(\d+(\.\d+)?\s*(s|ms|min)\b)|seconds|/s\b|\bstep/s\b", re.I)
HEADING = re.compile(r"^(#{1,6} |<h[1-6])")
TIMING_SECTION = re.compile(r"wall times?|timings?", re.I)
"""A report section about how long stages took (left out with its lines unless ``--strict``)."""
TEXT_SUFFIXES = {".md", ".html", ".txt", ".csv", ".log"}


@dataclass
class Comparison:
    """Per file kind, how many files are identical; and every difference found."""

    same: Counter = field(default_factory=Counter)
    differ: Counter = field(default_factory=Counter)
    differences: list[str] = field(default_factory=list)

    def add(self, kind: str, rel: str, problems: list[str]) -> None:
        if problems:
            self.differ[kind] += 1
            self.differences += [f"{rel}: {p}" for p in problems]
        else:
            self.same[kind] += 1

    def table(self) -> str:
        kinds = sorted(set(self.same) | set(self.differ))
        rows = ["| files | identical | differ |", "|---|---:|---:|"]
        rows += [f"| {k} | {self.same[k]} | {self.differ[k]} |" for k in kinds]
        return "\n".join(rows)


def _files(root: Path) -> set[str]:
    return {
        str(p.relative_to(root))
        for p in root.rglob("*")
        if p.is_file()
        and not SKIP_PARTS & set(p.relative_to(root).parts)
        and p.name not in SKIP_NAMES
    }


def _kind(rel: str) -> str:
    name = Path(rel).name
    if name == "stage.json":
        return "stage records (stage.json)"
    suffix = Path(rel).suffix or "(none)"
    return f"*{suffix}"


def _json_diff(a: Any, b: Any, where: str, ignore: set[str]) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            if k in ignore:
                continue
            if k not in a or k not in b:
                out.append(f"{where}.{k}: only in {'the second' if k in b else 'the first'}")
            else:
                out += _json_diff(a[k], b[k], f"{where}.{k}", ignore)
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where}: {len(a)} vs {len(b)} items"]
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in _json_diff(x, y, f"{where}[{i}]", ignore)
        ]
    same = a == b or (isinstance(a, float) and isinstance(b, float) and a != a and b != b)
    return [] if same else [f"{where}: {a!r} vs {b!r}"]


def _safetensors_diff(pa: Path, pb: Path, roots: tuple[Path, Path]) -> list[str]:
    import torch
    from safetensors import safe_open

    def meta(f: Any, root: Path) -> dict[str, str]:
        return {k: v.replace(str(root.resolve()), "<run>") for k, v in (f.metadata() or {}).items()}

    out = []
    with safe_open(str(pa), "pt") as fa, safe_open(str(pb), "pt") as fb:
        ma, mb = meta(fa, roots[0]), meta(fb, roots[1])
        if ma != mb:
            bad = sorted(k for k in set(ma) | set(mb) if ma.get(k) != mb.get(k))
            out.append(f"metadata differs: {', '.join(bad)}")
        names = set(fa.keys()) | set(fb.keys())
        for name in sorted(names):
            if name not in fa.keys() or name not in fb.keys():
                out.append(f"tensor {name!r} in one file only")
            elif not torch.equal(fa.get_tensor(name), fb.get_tensor(name)):
                out.append(f"tensor {name!r} differs")
    return out  # same tensors and metadata: only the header's layout (key order) differs


def _text(path: Path, root: Path, strict: bool) -> list[str]:
    """The lines compared: paths replaced; unless ``strict``, without lines that report times
    and without sections about times (a heading that names wall times, up to the next)."""
    text = path.read_text(errors="replace").replace(str(root.resolve()), "<run>")
    kept, skipping = [], False
    for line in text.splitlines():
        if HEADING.match(line.strip()):
            skipping = bool(TIMING_SECTION.search(line))
        if strict or not (skipping or TIMING_LINE.search(line)):
            kept.append(line)
    return kept


def compare_runs(a: Path, b: Path, strict: bool = False) -> Comparison:
    """Compares run folders ``a`` and ``b`` (see the module docstring)."""
    result = Comparison()
    fa, fb = _files(a), _files(b)
    for rel in sorted(fa ^ fb):
        result.add(_kind(rel), rel, [f"only in {a if rel in fa else b}"])
    ignore = set() if strict else RUN_KEYS | CACHE_KEYS
    for rel in sorted(fa & fb):
        pa, pb = a / rel, b / rel
        kind = _kind(rel)
        if pa.read_bytes() == pb.read_bytes():
            result.add(kind, rel, [])
        elif pa.suffix == ".json":
            ja = json.loads(pa.read_text().replace(str(a.resolve()), "<run>"))
            jb = json.loads(pb.read_text().replace(str(b.resolve()), "<run>"))
            result.add(kind, rel, _json_diff(ja, jb, "", ignore)[:5])
        elif pa.suffix == ".safetensors":
            result.add(kind, rel, _safetensors_diff(pa, pb, (a, b)))
        elif pa.suffix in TEXT_SUFFIXES:
            la, lb = _text(pa, a, strict), _text(pb, b, strict)
            if la != lb:
                bad = [
                    f"line {i}: {x!r} vs {y!r}"
                    for i, (x, y) in enumerate(zip(la, lb, strict=False))
                    if x != y
                ]
                if len(la) != len(lb):
                    bad.append(f"{len(la)} vs {len(lb)} lines")
                result.add(kind, rel, bad[:5] or ["differs"])
            else:
                result.add(kind, rel, [])
        else:
            result.add(kind, rel, ["bytes differ"])
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("first", type=Path)
    parser.add_argument("second", type=Path)
    parser.add_argument(
        "--strict", action="store_true", help="also compare stage times, cache keys and inputs"
    )
    args = parser.parse_args(argv)
    for folder in (args.first, args.second):
        if not folder.is_dir():
            parser.error(f"no run folder {str(folder)!r}")
    result = compare_runs(args.first, args.second, args.strict)
    print(result.table())
    for line in result.differences:
        print(f"- {line}")
    total = sum(result.same.values()) + sum(result.differ.values())
    print(f"{sum(result.same.values())} of {total} files identical")
    return 1 if result.differences else 0


if __name__ == "__main__":
    sys.exit(main())
