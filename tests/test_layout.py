"""The package's import graph: no circle between modules, nothing imports the CLI, and the
pure-math layers import no environment, TorchRL or simulator code (checked on the source, so
lazy imports inside functions count too)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "vlafail_rl"
PURE = ("detectors", "calibration", "metrics")


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.ImportFrom) and node.module:
                base = node.module
                if node.level:  # relative import
                    pkg = name.split(".")[: -node.level or None]
                    base = ".".join([*pkg, node.module])
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            for t in targets:
                while t and t not in modules:
                    t = t.rpartition(".")[0]
                if t and t != name and t.startswith("vlafail_rl"):
                    graph[name].add(t)
    return graph


def _external_imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module.split(".")[0])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
    return out


def _is_package_init(module: str) -> bool:
    return (PACKAGE.parent / module.replace(".", "/") / "__init__.py").is_file()


def test_no_import_circle_between_modules():
    graph = _graph()
    # a package's __init__ re-exports its submodules (lazily): edges into and out of package
    # inits are not dependencies between modules
    edges = {
        m: {t for t in ts if not _is_package_init(t)}
        for m, ts in graph.items()
        if not _is_package_init(m)
    }
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in sorted(edges.get(m, ())):
            if state.get(t) == 1:
                cycle = [*stack[stack.index(t) :], t]
                raise AssertionError("import circle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m)


def test_no_package_module_imports_the_cli():
    offenders = [
        m for m, ts in _graph().items()
        if not m.startswith("vlafail_rl.cli") and any(t.startswith("vlafail_rl.cli") for t in ts)
    ]  # fmt: skip
    assert offenders == []


def test_pure_math_layers_import_no_env_torchrl_or_simulator():
    for layer in PURE:
        for path in (PACKAGE / layer).rglob("*.py"):
            external = _external_imports(path)
            assert not external & {"torchrl", "mani_skill", "sapien", "gymnasium"}, path
            internal = {
                t
                for t in _graph()[_module_name(path)]
                if t != "vlafail_rl"
                and not t.startswith(
                    (
                        "vlafail_rl.detectors",
                        "vlafail_rl.calibration",
                        "vlafail_rl.metrics",
                        "vlafail_rl._",
                    )
                )
            }  # fmt: skip (the root package: its __version__ only)
            # factories in the detector registry import the transforms lazily, at call time
            if path.name != "registry.py":
                assert internal == set(), (path, internal)


LAYERS = (
    ("", "_io", "_lazy", "_numerics", "_progress", "_seeds", "_validation"),
    ("detectors", "calibration", "metrics"),  # pure math: torch and numpy only
    ("envs", "policies"),
    ("transforms",),
    ("data",),
    ("report",),  # tables, figures and W&B logging: below the trainer that logs with it
    ("training",),
    ("pipeline",),
    ("cli",),
)
"""The package's layers, lowest first: a module imports only from its own layer or below."""


def _layer(module: str) -> int:
    parts = module.split(".")
    top = parts[1] if len(parts) > 1 else ""
    for rank, names in enumerate(LAYERS):
        if top in names:
            return rank
    raise AssertionError(f"{module} lies in no layer of tests/test_layout.py's LAYERS")


def test_no_import_runs_back_up_the_layers():
    upward = sorted((m, t) for m, ts in _graph().items() for t in ts if _layer(t) > _layer(m))
    assert not upward, "imports that run back up the layers: " + ", ".join(
        f"{a} -> {b}" for a, b in upward
    )


def test_test_files_have_unique_basenames():
    """pytest imports test files by basename (no packages under tests/): two files of one
    name stop the whole run at collection."""
    names = [p.name for p in (PACKAGE.parent / "tests").rglob("test_*.py")]
    assert sorted(n for n in set(names) if names.count(n) > 1) == []
