"""Tests that run inside the LeRobot environment (``.venv-lerobot``: Python 3.12, lerobot
0.7.x, numpy 2). In the main environment lerobot is absent and they are skipped here; there
``tests/policies/test_lerobot_env.py`` runs this folder with the LeRobot environment's
interpreter, and fails when that environment is missing on CI."""

from __future__ import annotations

import pytest

pytest.importorskip(
    "lerobot", reason="runs in .venv-lerobot (see tests/policies/test_lerobot_env.py)"
)

from lerobot_helpers import tiny_smolvla


@pytest.fixture(scope="session")
def smolvla_dir(tmp_path_factory):
    """A tiny SmolVLA checkpoint folder, built offline by the package's own builder."""
    folder = tmp_path_factory.mktemp("smolvla") / "checkpoint"
    return tiny_smolvla(folder)
