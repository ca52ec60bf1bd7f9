"""docs/policies.md's LeRobot example runs as written, in the LeRobot environment."""

from __future__ import annotations

import re
from pathlib import Path


def test_the_lerobot_example_of_docs_policies_runs():
    doc = Path(__file__).resolve().parents[2] / "docs" / "policies.md"
    blocks = [
        b
        for b in re.findall(r"```python\n(.*?)```", doc.read_text(), flags=re.S)
        if b.startswith("# In .venv-lerobot")
    ]
    assert len(blocks) == 1
    namespace: dict = {}
    exec(compile(blocks[0], str(doc), "exec"), namespace)
    assert namespace["policy"].instruction == "push the cube to the goal"
