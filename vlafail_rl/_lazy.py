"""Lazy package exports: ``from vlafail_rl.detectors import LLMDStatistics`` imports the
submodule that defines it on first use, so that importing a light submodule (a config, the
detector registry) does not load torch or the simulator."""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(
    package: str,
    exports: dict[str, str],
    renamed: Mapping[str, tuple[str, str]] | None = None,
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for a package whose names live in submodules.

    Args:
        package: the package's ``__name__``.
        exports: public name -> submodule (relative to the package) that defines it.
        renamed: old name -> ``(new name, release that removes the old one)``: the old name
            still resolves, with a DeprecationWarning naming the new one (not bound, so that
            every use warns; not listed by ``dir``).
    """
    renamed = dict(renamed or {})

    def __getattr__(name: str) -> Any:
        if name in renamed:
            new, until = renamed[name]
            warnings.warn(
                f"{package}.{name} was renamed {new} and the old name will be removed in "
                f"{until}; use {package}.{new}",
                DeprecationWarning,
                stacklevel=2,
            )
            return __getattr__(new)
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        sub = exports[name]
        module = importlib.import_module(f"{package}.{sub}")
        namespace = importlib.import_module(package).__dict__
        # bind every export of that submodule (later lookups skip __getattr__, and a function
        # named like its submodule, e.g. training.fit_llmd, replaces the module attribute
        # that the submodule import just set)
        for other, where in exports.items():
            if where == sub:
                namespace[other] = getattr(module, other)
        return namespace[name]

    def __dir__() -> list[str]:
        return sorted(exports)

    return __getattr__, __dir__
