"""The README's library example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

from beta_rl.distributions import ScaledBeta

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README has a Python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102
    assert isinstance(namespace["dist"], ScaledBeta)
    td = namespace["td"]
    low, high = namespace["env"].action_spec.space.low, namespace["env"].action_spec.space.high
    assert ((td["action"] >= low) & (td["action"] <= high)).all()
