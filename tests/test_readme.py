"""The README's snippets do what their comments say."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def python_snippet() -> str:
    text = README.read_text()
    match = re.search(r"In Python:\s*```python\n(.*?)```", text, re.S)
    assert match, "the README's 'In Python:' snippet is gone"
    return match.group(1)


def test_the_python_snippet_returns_100_steps_for_64_deputies(capsys):
    namespace = {}
    exec(compile(python_snippet(), str(README), "exec"), namespace)
    rollout = namespace["rollout"]
    assert tuple(rollout.batch_size) == (64, 100)
    assert rollout["next", "done"].any()  # some deputy finished an episode on the way and started another
    printed = capsys.readouterr().out
    assert printed.strip().startswith("tensor(") and rollout["next", "num_inspected"].shape == (64, 100, 1)
