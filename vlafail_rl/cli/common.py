"""Small helpers shared by the command-line entry points."""

from __future__ import annotations

import logging

from vlafail_rl._io import json_dumps

__all__ = ["json_dumps", "setup_logging"]


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
