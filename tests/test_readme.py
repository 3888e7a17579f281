"""The README's usage example runs as written and says what it claims."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_usage_example_runs_and_matches_its_comments():
    ns: dict = {}
    exec(compile(python_blocks()[0], "README.md", "exec"), ns)
    assert ns["info"]["constraint_violation"] == 1.0
    assert ns["info"]["violating_steps"] == 1
    assert ns["x"].shape == (1000, 5) and ns["cost"].shape == (1000,)
    assert ns["env"].action_space.low[0] == -5
