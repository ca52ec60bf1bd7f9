"""Progress on long work: a tqdm bar on a terminal, log lines in a file, nothing when quiet.

Every long loop in the package goes through :func:`progress`. Its display follows one
process-wide mode (:func:`set_progress_mode`, set by the CLI's ``--progress`` / ``--quiet``):

- ``"auto"`` (the default): a bar when standard error is a terminal, else log lines;
- ``"bar"``: always a bar; ``"log"``: always log lines; ``"off"``: nothing.

Log lines (``INFO``, logger ``vlafail_rl.progress``) report every 10% of the work (at most
one line per 5 s) or every 30 s, and once at the end, so a log file or a W&B ``output.log``
reads line by line, without the carriage-return records a bar writes.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any, Literal

__all__ = ["ProgressMode", "progress", "progress_mode", "set_progress_mode"]

logger = logging.getLogger("vlafail_rl.progress")

ProgressMode = Literal["auto", "bar", "log", "off"]
_MODES = ("auto", "bar", "log", "off")
_mode: str = os.environ.get("VLAFAIL_PROGRESS", "auto")


def set_progress_mode(mode: ProgressMode) -> None:
    """Sets how :func:`progress` displays (see the module docstring)."""
    global _mode
    if mode not in _MODES:
        raise ValueError(f"progress mode must be one of {_MODES}, got {mode!r}")
    _mode = mode


def progress_mode() -> str:
    """The display :func:`progress` uses now: ``"bar"``, ``"log"`` or ``"off"``."""
    mode = _mode if _mode in _MODES else "auto"
    if mode == "auto":
        return "bar" if sys.stderr.isatty() else "log"
    return mode


class _LogProgress:
    """The log-line stand-in for a tqdm bar (the methods the package uses)."""

    def __init__(
        self,
        iterable: Iterable[Any] | None,
        total: int | None,
        desc: str,
        unit: str,
        initial: int = 0,
    ) -> None:
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.total = total
        self.desc = desc
        self.unit = unit
        self.n = self.initial = initial
        self.postfix = ""
        self._start = time.monotonic()
        self._last_time = self._start
        self._last_n = initial
        self._closed = False

    def __iter__(self) -> Iterator[Any]:
        assert self.iterable is not None
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> _LogProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _line(self) -> str:
        elapsed = time.monotonic() - self._start
        rate = (self.n - self.initial) / elapsed if elapsed > 0 else 0.0  # this run's
        of = f"/{self.total}" if self.total else ""
        extra = f", {self.postfix}" if self.postfix else ""
        speed = f"{rate:.3g} {self.unit}/s{extra}"
        return f"{self.desc}: {self.n}{of} {self.unit} in {elapsed:.0f} s ({speed})"

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        step = max(1, -(-(self.total or 0) // 10))
        since = now - self._last_time
        if (self.n - self._last_n >= step and since >= 5.0) or since >= 30.0:
            if self.total is None or self.n < self.total:
                logger.info(self._line())
            self._last_time, self._last_n = now, self.n

    def set_postfix(self, ordered_dict: Any = None, refresh: bool = True, **kwargs: Any) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                 for k, v in items.items())  # fmt: skip

    def set_description(self, desc: str) -> None:
        self.desc = desc

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            logger.info(self._line())


def progress(
    iterable: Iterable[Any] | None = None,
    *,
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    enabled: bool = True,
    leave: bool = True,
    initial: int = 0,
) -> Any:
    """A progress display over ``iterable`` (or updated by hand with ``total``).

    Args:
        iterable: what to iterate (None: call ``update`` yourself).
        total: the expected count, if ``iterable`` has no length.
        desc, unit: what is counted.
        enabled: False shows nothing whatever the mode (a caller's own ``progress=False``).
        leave: keep the bar on screen when done.
        initial: work already done (a resumed run).

    Example:
        >>> set_progress_mode("off")
        >>> sum(progress(range(4), desc="count"))
        6
        >>> set_progress_mode("auto")
    """
    from tqdm.auto import tqdm

    mode = progress_mode() if enabled else "off"
    if mode == "log":
        return _LogProgress(iterable, total, desc, unit, initial)
    return tqdm(
        iterable,
        total=total,
        desc=desc,
        unit=unit,
        leave=leave,
        disable=mode == "off",
        initial=initial,
    )
