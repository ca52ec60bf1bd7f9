"""Small helpers shared by the command-line entry points."""

from __future__ import annotations

import logging

from vlafail_rl._io import json_dumps

__all__ = ["json_dumps", "setup_logging"]


def setup_logging(verbose: bool = False, quiet: bool = False) -> None:
    """Log lines to standard error: INFO, DEBUG with ``verbose``, WARNING with ``quiet``."""
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(level)
