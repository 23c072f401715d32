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


def test_readme_commands_compose_and_validate():
    """Every single-run `beta-rl ...` line of the README's shell blocks is a valid config."""
    import shlex

    from beta_rl.train import validate
    from tests.conftest import compose_config

    blocks = re.findall(r"```bash\n(.*?)```", README.read_text(), flags=re.S)
    commands = [
        shlex.split(line.split("#")[0])[1:]
        for block in blocks
        for line in block.splitlines()
        if line.startswith("beta-rl ") and not line.rstrip().endswith("\\")
    ]
    single = [
        args
        for args in commands
        if not any(a.startswith(("-", "resume=", "hydra")) for a in args)  # [] is the default job
    ]
    assert len(single) >= 10
    for args in single:
        validate(compose_config(*args))
